"""``python loadtest/profile.py`` (or ``python -m t2mem_loadtest.profile``): the paper's latency comparison.

The implementation and its options are in ``t2mem_loadtest.latency``. Run as a script, this folder
heads ``sys.path``, where this file would stand in for the standard library's ``profile``
(which ``cProfile``, imported by torch, needs): the folder is dropped from the path first.
"""

import sys
from pathlib import Path

if __name__ == "__main__":
    _here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]
    from t2mem_loadtest.latency import main

    sys.exit(main())
