"""What a second torch thread buys one Act batch on this machine, now, with the eager and the
traced denoise loop: ``python -m t2mem_loadtest.thread_scaling`` (``make bench-threads``).

    python -m t2mem_loadtest.thread_scaling [--ckpt DIR] [--rows 8] [--rounds 8] [--iters 12]

The server's Act-threads chooser (``t2mem_server.act_threads``) measures this while it serves;
this command measures it alone, in one process, as the server's engine thread runs a batch:
``policy.act`` on ``--rows`` rows (the bundled checkpoint, writes off), in rounds that cycle
through the eager loop on 1 and 2 torch threads and the traced loop (``t2mem.traced``) on 1 and 2
(``torch.set_num_threads`` around each round, as the server switches; on 2 the traced loop splits
the rows over 2 worker threads of 1 thread each), and beside each round a 512 x 512 FP32 matmul
on the same thread count. A round's figure is the median of its ``--iters`` calls after one
untimed call. It prints every round, then per loop and thread count the median over its rounds,
the ratio 2 threads / 1 thread of each loop and of the matmul, and traced / eager on 2 threads.

Why a matmul beside it: an Act of the tiny model is many small operators, each split across
the threads with a fork and a join, where the matmul is one large one; the matmul shows whether the
second CPU is there at all, the Act what the fork and join cost. On one 2-core AMD EPYC VM (family
25 model 17), three runs of the eager-only version of this command within 3 minutes, nothing else
running in the VM: the Act's 2 / 1 ratio 0.99, 0.60 and 0.61, with the 1-thread Act at 192, 393
and 397 ms and the matmul's ratio 0.86, 0.49 and 0.52: the host behind the VM changes what a
second thread buys, and how fast each one is, from minute to minute. ``make bench-peers``'s
8-robot throughput follows it, since its batches of 8 rows run on 2 threads.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from t2mem.checkpoint import load
from t2mem.runtime import tune_allocator
from t2mem.testing import random_observation
from t2mem.traced import TracedDenoiser
from t2mem_loadtest.bench_train import cpu_name
from t2mem_loadtest.openpi_peer import DEFAULT_CKPT
from t2mem_loadtest.stats import median_ms

THREADS = (1, 2)
LOOPS = ("eager", "traced")
CONFIGS = tuple((loop, t) for loop in LOOPS for t in THREADS)  # the rounds' cycle
MATMUL = 512  # the side of the square FP32 matmul timed beside the Act


def measure(ckpt: Path, rows: int, rounds: int, iters: int) -> list[dict[str, Any]]:
    """``rounds`` rounds cycling through ``CONFIGS``: each round's loop and threads, the Act's and
    the matmul's median ms."""
    tune_allocator()  # as the server does
    policy = load(ckpt)
    traced = TracedDenoiser(policy, workers=max(THREADS))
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
                loop, threads = CONFIGS[r % len(CONFIGS)]
                policy.denoiser = traced if loop == "traced" else None
                torch.set_num_threads(threads)
                act = median_ms(lambda: policy.act(obs, states, noise=noise, write=False), iters)
                matmul = median_ms(lambda: a @ b, iters * 10)
                out.append({"loop": loop, "threads": threads, "act_ms": act, "matmul_ms": matmul})
    finally:
        torch.set_num_threads(before)
        policy.denoiser = None
        traced.close()
    return out


def summary(rounds: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Per loop and thread count the Act's median over its rounds (``act_ms_<loop>_<threads>``),
    the matmul's per thread count, and the ratios: 2 threads / 1 thread per loop and for the
    matmul, traced / eager on 2 threads (a configuration without rounds is left out)."""

    def med(key: str, **where: Any) -> float | None:
        values = [r[key] for r in rounds if all(r[k] == v for k, v in where.items())]
        return statistics.median(values) if values else None

    out: dict[str, float] = {}
    for loop, t in CONFIGS:
        if (ms := med("act_ms", loop=loop, threads=t)) is not None:
            out[f"act_ms_{loop}_{t}"] = ms
    for t in THREADS:
        if (ms := med("matmul_ms", threads=t)) is not None:
            out[f"matmul_ms_{t}"] = ms
    for loop in LOOPS:
        if f"act_ms_{loop}_1" in out and f"act_ms_{loop}_2" in out:
            out[f"act_ratio_{loop}"] = out[f"act_ms_{loop}_2"] / out[f"act_ms_{loop}_1"]
    if "matmul_ms_1" in out and "matmul_ms_2" in out:
        out["matmul_ratio"] = out["matmul_ms_2"] / out["matmul_ms_1"]
    if "act_ms_traced_2" in out and "act_ms_eager_2" in out:
        out["traced_over_eager_2"] = out["act_ms_traced_2"] / out["act_ms_eager_2"]
    return out


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.thread_scaling", description=__doc__.split("\n")[0]
    )
    p.add_argument("--ckpt", type=Path, default=DEFAULT_CKPT)
    p.add_argument("--rows", type=int, default=8, help="rows of the Act batch")
    p.add_argument("--rounds", type=int, default=8, help="rounds, cycling eager 1, 2, traced 1, 2 threads")
    p.add_argument("--iters", type=int, default=12, help="timed Acts per round")
    args = p.parse_args(argv)
    for name, low in (("rows", 1), ("rounds", len(CONFIGS)), ("iters", 1)):
        if getattr(args, name) < low:
            p.error(f"--{name}: expected >= {low}, got {getattr(args, name)}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    print(f"CPU: {cpu_name()}; torch {torch.__version__}; {args.ckpt}, Act of {args.rows} rows, writes off")
    rounds = measure(args.ckpt, args.rows, args.rounds, args.iters)
    for i, r in enumerate(rounds):
        print(
            f"round {i + 1}: {r['loop']} loop, {r['threads']} thread(s): Act {r['act_ms']:.1f} ms, "
            f"matmul {MATMUL} {r['matmul_ms']:.3f} ms"
        )
    s = summary(rounds)
    for loop in LOOPS:
        print(
            f"median over rounds, {loop} loop: Act {s[f'act_ms_{loop}_1']:.1f} ms on 1 thread, "
            f"{s[f'act_ms_{loop}_2']:.1f} ms on 2 (2 / 1: {s[f'act_ratio_{loop}']:.2f})"
        )
    print(
        f"matmul {s['matmul_ms_1']:.3f} / {s['matmul_ms_2']:.3f} ms (2 / 1: {s['matmul_ratio']:.2f}); "
        f"on 2 threads traced / eager: {s['traced_over_eager_2']:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
