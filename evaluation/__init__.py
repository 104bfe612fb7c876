"""Data collection and evaluation on the MuJoCo memory tasks (the simulator side of training).

This package may import the simulator (``t2mem_client.tasks``), the SDK and ``t2mem``; ``t2mem`` never
imports it. Modules:

    collect        ``t2mem-collect``: expert episodes in the ``t2mem.train.data`` format
    conditions     the paper's memory interventions as episode protocols over the SDK
    runner         episodes of many conditions against one ``t2mem-serve`` (worker threads)
    retention      the adaptive-writing diagnostic (NMSE of early bindings, beta vs beta = 1)
    report         tables (markdown, JSON) and the figure; ``python -m t2mem_evaluation.report --run
                   RUN`` draws a training run's curves (``RUN/training.png``)
    cli            ``t2mem-eval``
"""
