"""Training T2Mem: episode data, parameter groups, the alternating memory-policy recipe.

Modules (each one job; numpy, safetensors and torch only, never the simulator or the server):

    data       the on-disk episode format (manifest, npz episodes, norm stats): write, verify, load
    lerobot    LeRobotDataset v3.0 in and out (pyarrow and PyAV, imported only when used)
    mixture    several datasets (tasks) in one run: sampling by weight, union norm stats, the record
    batches    frames and sequences drawn from episodes -> model inputs (observations, chunks)
    groups     which parameters each stage trains (memory phi, policy theta, gates)
    recipe     stage budgets, learning rates, batch sizes, write schedules (named variants)
    objective  the action objective of one batch: single frames (Stage 1) or episode sequences
               traversed in order with reads, scheduled writes and backpropagation through time
    state      resumable training state (optimizer moments, counters) in safetensors + JSON
    trainer    the loop: phases, optimizers per group, logging, checkpoints, DistributedDataParallel
    cli        ``t2mem-train``

Episodes are collected from the MuJoCo tasks by ``t2mem-collect`` (``t2mem_evaluation.collect``, which
may import the simulator); this package only reads what it wrote.
"""
