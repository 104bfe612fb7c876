"""Environment throughput: control steps per second with both cameras rendered, and physics-only.

    python -m t2mem_loadtest.bench_tasks [--image-size 224] [--steps 150] [--repeats 3] [--difficulty easy]

Each figure is the median over ``--repeats`` runs of ``--steps`` expert-driven ``env.step`` calls
(resets, including any video prefix, are not timed).
"""

from __future__ import annotations

import argparse
import statistics
import time

from t2mem_client.tasks import DIFFICULTIES, TASKS, make, make_expert


def steps_per_second(task: str, render: bool, image_size: int, steps: int, difficulty: str) -> float:
    """Rate of ``env.step`` over ``steps`` calls driven by the task's expert."""
    env = make(task, image_size=image_size, render=render)
    timed, elapsed, seed = 0, 0.0, 0
    while timed < steps:
        obs, info = env.reset(seed, difficulty)
        expert = make_expert(env)
        seed += 1
        finished = False
        while not finished and timed < steps:
            action = expert.act(obs, info)
            start = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(action)
            elapsed += time.perf_counter() - start
            timed += 1
            finished = terminated or truncated
    env.close()
    return timed / elapsed


def median_rate(task: str, render: bool, args: argparse.Namespace) -> float:
    def one_run() -> float:
        return steps_per_second(task, render, args.image_size, args.steps, args.difficulty)

    return statistics.median(one_run() for _ in range(args.repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--difficulty", choices=DIFFICULTIES, default="easy")
    args = parser.parse_args()
    size = args.image_size
    print(f"env steps/s, median of {args.repeats} x {args.steps} steps, difficulty {args.difficulty}")
    print(f"{'task':<15}{f'front+wrist {size}x{size}':>24}{'physics only':>16}")
    for task in TASKS:
        rendered, physics = median_rate(task, True, args), median_rate(task, False, args)
        print(f"{task:<15}{rendered:>24.1f}{physics:>16.1f}")


if __name__ == "__main__":
    main()
