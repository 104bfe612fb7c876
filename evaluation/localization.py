"""Does the policy find where the expert goes? ``python -m t2mem_evaluation.localization``.

    python -m t2mem_evaluation.localization --ckpt CKPT --task ButtonUnmask \\
        --difficulty easy-continuous --seeds 0:50 --seeds 100000:50 [--server HOST:PORT]

For each environment seed: the episode's first chunk, planned by the served policy after the
prefix (written through the SDK's default schedule, as ``t2mem-eval``'s ``normal``), against the
scripted expert's actions over the same control steps from the same reset. Reported per seed
group (the groups are labelled trained / not trained from the checkpoint's training records):

* ``policy_cm``: mean over the executed steps of the xy distance between the chunk's TCP target
  and the expert's (cm);
* ``end_cm``: the same at the last executed step (where the expert has reached its first goal:
  ButtonUnmask's button, VideoUnmask's cup);
* ``mean_cm`` / ``mean_end_cm``: a predictor that ignores the image, the group's mean expert
  trajectory: the error of knowing the task but not where things are;
* ``end_follow``: how far the chunk's last executed xy follows the expert's from seed to seed,
  the least-squares slope of one on the other about their group means (x and y pooled): 1 when
  the chunk moves with the goal, 0 when it goes to the same place (or a random one) wherever the
  goal is.

A policy that localizes has ``end_cm`` well below ``mean_end_cm``; one that regresses to the
average layout is near it, on trained and untrained seeds alike. The sampling noise is fixed
(``--noise-seed``), so a rerun gives the same figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_client.tasks import TASKS, make, make_expert


def seed_range(text: str) -> range:
    """``FIRST:COUNT`` -> range(FIRST, FIRST + COUNT)."""
    try:
        first, count = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FIRST:COUNT (two integers), got {text!r}") from None
    if first < 0 or count < 1:
        raise argparse.ArgumentTypeError(f"expected FIRST >= 0 and COUNT >= 1, got {text!r}")
    return range(first, first + count)


def expert_actions(env: Any, seed: int, difficulty: str, steps: int) -> np.ndarray:
    """The expert's first ``steps`` actions from ``reset(seed)``: float32 [steps, action_dim]
    (padded with the last action if the episode ends sooner)."""
    obs, info = env.reset(seed=seed, difficulty=difficulty)
    expert = make_expert(env)
    out = []
    for _ in range(steps):
        action = expert.act(obs, info)
        out.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    while len(out) < steps:
        out.append(out[-1])
    return np.asarray(out, dtype=np.float32)  # [steps, A]


def first_chunk(env: Any, client: T2MemClient, seed: int, difficulty: str, noise_seed: int) -> np.ndarray:
    """The policy's first chunk after the prefix: float32 [prediction_horizon, action_dim]."""
    obs, info = env.reset(seed=seed, difficulty=difficulty)
    client.reset(prompt=obs["prompt"], noise_seed=noise_seed)
    try:
        if info["demo"]:
            client.observe_demo(info["demo"])
        return client.infer(obs, noise_seed=noise_seed)  # the noise ``act`` would use at step 0
    finally:
        client.end()


def xy_errors(chunks: np.ndarray, experts: np.ndarray) -> dict[str, float]:
    """``chunks``, ``experts``: [seeds, steps, A] over the executed steps; errors in cm."""
    policy = np.linalg.norm(chunks[:, :, :2] - experts[:, :, :2], axis=2)  # [seeds, steps]
    mean_plan = experts.mean(axis=0, keepdims=True)  # [1, steps, A]
    mean = np.linalg.norm(mean_plan[:, :, :2] - experts[:, :, :2], axis=2)  # [seeds, steps]
    return {
        "policy_cm": float(policy.mean() * 100),
        "end_cm": float(policy[:, -1].mean() * 100),
        "mean_cm": float(mean.mean() * 100),
        "mean_end_cm": float(mean[:, -1].mean() * 100),
        "end_follow": follow(chunks[:, -1, :2], experts[:, -1, :2]),
    }


def follow(policy: np.ndarray, expert: np.ndarray) -> float:
    """Slope of ``policy`` on ``expert`` ([seeds, 2] xy each) about their means, x and y pooled:
    sum((p - mean p) . (e - mean e)) / sum(|e - mean e|^2). 0 when every expert xy is the same."""
    e = expert - expert.mean(axis=0)  # [seeds, 2]
    p = policy - policy.mean(axis=0)  # [seeds, 2]
    spread = float((e * e).sum())
    return float((p * e).sum() / spread) if spread > 0 else 0.0


def measure(
    client: T2MemClient, task: str, difficulty: str, seeds: Sequence[int], noise_seed: int
) -> dict[str, Any]:
    steps = client.horizons.execution
    env = make(task, image_size=client.metadata.cameras[0].height)
    try:
        chunks, experts = [], []
        for s in seeds:
            chunks.append(first_chunk(env, client, s, difficulty, noise_seed)[:steps])  # [steps, A]
            experts.append(expert_actions(env, s, difficulty, steps))  # [steps, A]
    finally:
        env.close()
    return {"seeds": [seeds[0], seeds[-1], len(seeds)], **xy_errors(np.stack(chunks), np.stack(experts))}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_evaluation.localization", description=__doc__.split("\n")[0]
    )
    p.add_argument("--ckpt", type=Path, required=True)
    p.add_argument("--task", default="ButtonUnmask", choices=sorted(TASKS))
    p.add_argument("--difficulty", default="easy-continuous")
    p.add_argument("--seeds", type=seed_range, action="append", required=True, help="FIRST:COUNT, repeatable")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--server", help="host:port of a running server with this checkpoint")
    p.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = p.parse_args(argv)
    if args.difficulty not in TASKS[args.task].difficulties:
        p.error(
            f"--difficulty: {args.task} has {', '.join(TASKS[args.task].difficulties)}, "
            f"got {args.difficulty!r}"
        )
    return args


def main(argv: Sequence[str] | None = None) -> int:
    from t2mem_evaluation.cli import held_out

    args = parse_args(argv)
    rows = []
    server = None if args.server else LocalServer.start(args.ckpt, ["--threads", "1"])
    try:
        address = args.server or server.address("grpc")
        with T2MemClient(address, "grpc") as client:
            for seeds in args.seeds:
                held = held_out(args.ckpt, args.task, args.difficulty, list(seeds))
                trained = len(held["trained_on"])
                row = measure(client, args.task, args.difficulty, list(seeds), args.noise_seed)
                row["trained_on"] = trained
                rows.append(row)
                label = f"{trained}/{len(seeds)} trained on"
                print(
                    f"{args.task} {args.difficulty} seeds {seeds.start}..{seeds.stop - 1} ({label}): "
                    f"first chunk xy error {row['policy_cm']:.1f} cm mean, {row['end_cm']:.1f} cm at its "
                    f"last executed step; image-blind mean plan {row['mean_cm']:.1f} / "
                    f"{row['mean_end_cm']:.1f} cm; follows the expert's end point by {row['end_follow']:.2f} "
                    f"(1: moves with it, 0: ignores it)"
                )
    finally:
        if server is not None:
            server.stop()
    if args.out is not None:
        args.out.write_text(
            json.dumps(
                {"ckpt": str(args.ckpt), "task": args.task, "difficulty": args.difficulty, "groups": rows},
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
