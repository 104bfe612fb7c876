"""What checking a checkpoint costs: ``t2mem.checkpoint.load`` with and without the per-weight
finite check (``t2mem.checkpoint_check.check_finite``), timed alternately in one loop.

    python -m t2mem_loadtest.bench_checkpoint [--config small] [--repeats 7] [--bf16]

Writes a randomly initialized checkpoint of ``--config`` to a temporary directory, then loads it
``--repeats`` times each way (the check switched off by replacing it with a no-op for the
"without" loads) and prints both medians and their ratio. The page cache holds the file for every
load after the first, so the figures are the check's cost over a load that reads from memory.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from t2mem import checkpoint, checkpoint_check
from t2mem.config import get_config, names
from t2mem.policy import T2MemPolicy
from t2mem_loadtest.bench_train import cpu_name


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_checkpoint", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", choices=names(), default="small")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--bf16", action="store_true", help="store the weights in bfloat16")
    args = p.parse_args(argv)
    cfg = get_config(args.config)
    dtype = torch.bfloat16 if args.bf16 else torch.float32
    print(f"CPU: {cpu_name()}, torch {torch.__version__}, {torch.get_num_threads()} intra-op thread(s)")
    with tempfile.TemporaryDirectory() as tmp:
        path = checkpoint.save(T2MemPolicy(cfg, seed=0), Path(tmp) / cfg.name, weights_dtype=dtype)
        n = sum(p.numel() for p in checkpoint.load(path).parameters())
        check = checkpoint_check.check_finite
        times: dict[str, list[float]] = {"with": [], "without": []}
        try:
            for _ in range(args.repeats):
                for mode in times:
                    checkpoint_check.check_finite = check if mode == "with" else (lambda *a: None)
                    start = time.perf_counter()
                    checkpoint.load(path)
                    times[mode].append(time.perf_counter() - start)
        finally:
            checkpoint_check.check_finite = check
    with_ms, without_ms = (statistics.median(times[m]) * 1e3 for m in ("with", "without"))
    print(
        f"load {cfg.name} ({n:,} parameters, {str(dtype).removeprefix('torch.')}), median of {args.repeats}: "
        f"with the finite check {with_ms:.0f} ms, without {without_ms:.0f} ms, "
        f"ratio {with_ms / without_ms:.2f} ({with_ms - without_ms:.0f} ms for the check)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
