"""Success during training: evaluate each new save of a ``t2mem-train`` run as it appears.

    python -m t2mem_evaluation.watch --run CKPT [--episodes 18] [--conditions normal no_writes]

Polls ``CKPT/training/latest.json``; for every new update it copies that save's checkpoint (the
trainer may delete it later), plays the episodes through a local ``t2mem-serve`` and the SDK
(one sampling seed, environment seeds from 100000), and appends one line to
``CKPT/success.jsonl``: ``{"update", "<condition>": rate, ..., "outcomes": {...}, "seconds"}``.
It stops after evaluating the run's last update (or on Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from t2mem.train.recipe import Recipe
from t2mem_client.local_server import LocalServer
from t2mem_evaluation.conditions import CONDITIONS, SANITY
from t2mem_evaluation.report import summarize
from t2mem_evaluation.runner import Job, run_jobs

SUCCESS_FILE = "success.jsonl"


def evaluate_save(step_dir: Path, conditions: Sequence[str], episodes: int, first_seed: int) -> dict:
    """Success per condition of one saved checkpoint (copied first), through a local server."""
    from t2mem_client.tasks import make

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "ckpt"
        shutil.copytree(step_dir, ckpt, ignore=shutil.ignore_patterns("optimizer.safetensors", "state.json"))
        jobs = [Job(c, s, 0) for c in conditions for s in range(first_seed, first_seed + episodes)]
        started = time.perf_counter()
        with LocalServer.start(ckpt, ["--threads", "1"]) as server:
            outcomes = run_jobs(
                jobs, server.address("grpc"), lambda: make("VideoUnmask", image_size=64), workers=1
            )
    summary = summarize(outcomes)
    row: dict = {c: summary[c]["rate"] for c in summary}
    row["outcomes"] = {c: summary[c]["outcomes"] for c in summary}
    row["seconds"] = round(time.perf_counter() - started, 1)
    return row


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m t2mem_evaluation.watch", description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="the --out directory of t2mem-train")
    p.add_argument("--episodes", type=int, default=18)
    p.add_argument("--first-seed", type=int, default=100_000)
    p.add_argument(
        "--conditions",
        nargs="+",
        default=["normal", "no_writes"],
        choices=[c for c in CONDITIONS + SANITY if c != "conflict"],
    )
    p.add_argument("--poll-s", type=float, default=20.0)
    p.add_argument("--min-gap", type=int, default=0, help="skip saves fewer updates after the last evaluated")
    args = p.parse_args(argv)
    pointer = args.run / "training" / "latest.json"
    out = args.run / SUCCESS_FILE
    done = (
        {json.loads(line)["update"] for line in out.read_text().splitlines() if line}
        if out.exists()
        else set()
    )
    while True:
        latest = json.loads(pointer.read_text()) if pointer.exists() else None
        if latest and latest["update"] not in done:
            step_dir = pointer.parent / latest["dir"]
            try:
                recipe = Recipe.from_dict(json.loads((step_dir / "state.json").read_text())["recipe"])
                final = latest["update"] >= recipe.total_updates
                if final or not done or latest["update"] - max(done) >= args.min_gap:
                    row = evaluate_save(step_dir, args.conditions, args.episodes, args.first_seed)
                    done.add(latest["update"])
                    with open(out, "a") as f:
                        f.write(json.dumps({"update": latest["update"], **row}) + "\n")
                    print(json.dumps({"update": latest["update"], **row}), flush=True)
                    if final:
                        return 0
            except FileNotFoundError:  # the trainer replaced that save while it was being read
                continue
        time.sleep(args.poll_s)


if __name__ == "__main__":
    sys.exit(main())
