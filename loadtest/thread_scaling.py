"""What a second torch thread buys one Act batch on this machine, now:
``python -m t2mem_loadtest.thread_scaling`` (``make bench-threads``).

    python -m t2mem_loadtest.thread_scaling [--ckpt DIR] [--rows 8] [--rounds 6] [--iters 12]

The server's Act-threads chooser (``t2mem_server.act_threads``) measures this while it serves;
this command measures it alone, in one process, as the server's engine thread runs a batch:
``policy.act`` on ``--rows`` rows (the bundled checkpoint, writes off), rounds alternating 1 and
2 torch threads (``torch.set_num_threads`` around each round, as the server switches), and beside
each round a 512 x 512 FP32 matmul on the same thread count. A round's figure is the median of
its ``--iters`` calls after one untimed call. It prints every round, then per thread count the
median over rounds, and the ratio 2 threads / 1 thread of the Act and of the matmul.

Why a matmul beside it: an Act of the tiny model is many small operators, each split across
the threads with a fork and a join, where the matmul is one large one; the matmul shows whether the
second CPU is there at all, the Act what the fork and join cost. On one 2-core AMD EPYC VM (family
25 model 17), three runs of this command within 3 minutes, nothing else running in the VM: the
Act's 2 / 1 ratio 0.99, 0.60 and 0.61, with the 1-thread Act at 192, 393 and 397 ms and the
matmul's ratio 0.86, 0.49 and 0.52: the host behind the VM changes what a second thread buys,
and how fast each one is, from minute to minute. ``make bench-peers``'s 8-robot throughput
follows it, since its batches of 8 rows run on 2 threads.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from t2mem.checkpoint import load
from t2mem.runtime import tune_allocator
from t2mem.testing import random_observation
from t2mem_loadtest.bench_train import cpu_name
from t2mem_loadtest.openpi_peer import DEFAULT_CKPT
from t2mem_loadtest.stats import median_ms

THREADS = (1, 2)
MATMUL = 512  # the side of the square FP32 matmul timed beside the Act


def measure(ckpt: Path, rows: int, rounds: int, iters: int) -> list[dict[str, float]]:
    """``rounds`` rounds, thread counts alternating from 1: each round's threads, the Act's and the
    matmul's median ms."""
    tune_allocator()  # as the server does
    policy = load(ckpt)
    rng = np.random.default_rng(0)
    prompt = "press the button, then uncover the red cube"
    obs = policy.prepare([random_observation(policy.cfg, rng, prompt) for _ in range(rows)])
    states = policy.new_state(rows)
    noise = policy.make_noise(rows, torch.Generator().manual_seed(0))
    a, b = torch.randn(MATMUL, MATMUL), torch.randn(MATMUL, MATMUL)
    before = torch.get_num_threads()
    out = []
    try:
        with torch.inference_mode():
            for r in range(rounds):
                threads = THREADS[r % len(THREADS)]
                torch.set_num_threads(threads)
                act = median_ms(lambda: policy.act(obs, states, noise=noise, write=False), iters)
                matmul = median_ms(lambda: a @ b, iters * 10)
                out.append({"threads": threads, "act_ms": act, "matmul_ms": matmul})
    finally:
        torch.set_num_threads(before)
    return out


def summary(rounds: Sequence[dict[str, float]]) -> dict[str, float]:
    """Per thread count the median over its rounds, and the ratios 2 threads / 1 thread."""
    med = {
        (t, key): statistics.median(r[key] for r in rounds if r["threads"] == t)
        for t in THREADS
        for key in ("act_ms", "matmul_ms")
    }
    return {
        "act_ms_1": med[1, "act_ms"],
        "act_ms_2": med[2, "act_ms"],
        "matmul_ms_1": med[1, "matmul_ms"],
        "matmul_ms_2": med[2, "matmul_ms"],
        "act_ratio": med[2, "act_ms"] / med[1, "act_ms"],
        "matmul_ratio": med[2, "matmul_ms"] / med[1, "matmul_ms"],
    }


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.thread_scaling", description=__doc__.split("\n")[0]
    )
    p.add_argument("--ckpt", type=Path, default=DEFAULT_CKPT)
    p.add_argument("--rows", type=int, default=8, help="rows of the Act batch")
    p.add_argument("--rounds", type=int, default=6, help="rounds, alternating 1 and 2 threads")
    p.add_argument("--iters", type=int, default=12, help="timed Acts per round")
    args = p.parse_args(argv)
    for name, low in (("rows", 1), ("rounds", 2), ("iters", 1)):
        if getattr(args, name) < low:
            p.error(f"--{name}: expected >= {low}, got {getattr(args, name)}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    print(f"CPU: {cpu_name()}; torch {torch.__version__}; {args.ckpt}, Act of {args.rows} rows, writes off")
    rounds = measure(args.ckpt, args.rows, args.rounds, args.iters)
    for i, r in enumerate(rounds):
        print(
            f"round {i + 1}: {r['threads']} thread(s): Act {r['act_ms']:.1f} ms, "
            f"matmul {MATMUL} {r['matmul_ms']:.3f} ms"
        )
    s = summary(rounds)
    print(
        f"median over rounds: Act {s['act_ms_1']:.1f} ms on 1 thread, {s['act_ms_2']:.1f} ms on 2 "
        f"(2 / 1: {s['act_ratio']:.2f}); matmul {s['matmul_ms_1']:.3f} / {s['matmul_ms_2']:.3f} ms "
        f"(2 / 1: {s['matmul_ratio']:.2f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
