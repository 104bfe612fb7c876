"""``t2mem-eval``: success under the memory interventions, through a real server and the SDK.

    t2mem-eval --ckpt CKPT --task VideoUnmask --episodes 50 --seeds 3 [--out DIR]
               [--difficulty easy] [--conditions normal no_writes ...] [--first-seed 100000]
               [--workers 2] [--server HOST:PORT] [--retention-episodes 20] [--data DIR]

Every shipped task is accepted (``--task``, any difficulty the task has, e.g. ``easy-continuous``);
``--conditions`` defaults to the task's (``t2mem_evaluation.conditions.default_conditions``: VideoUnmask's
seven, the others every condition defined for them) and must be among those defined for it.
Without ``--server`` a local ``t2mem-serve --ckpt CKPT`` runs for the evaluation, and for the
``pi05`` condition ("pi0.5 (no memory)") a second one with ``--memory off`` (with ``--server``:
``--pi05-server HOST:PORT``, a running ``t2mem-serve --memory off`` of the same checkpoint). Environment
seeds ``first-seed ..`` (held out: training data starts at seed 0) are the target episodes of
every condition; ``--seeds`` sampling seeds per episode. Writes ``eval.md``, ``eval.json`` and
``eval.png`` to ``--out`` (default ``out/eval/<checkpoint name>``). ``--data`` reports how many
target episodes share their (colour order, target) configuration with a training episode, and,
where the training data records layouts, how many share a layout (every parameter within
``LAYOUT_MATCH_M``). The adaptive-writing diagnostic runs for VideoUnmask (it needs the prefix
frames that show the binding). ``--privileged-prompt`` (sanity check of a model trained with
``t2mem-train --privileged-prompt``; the cup tasks) replaces every prompt by one naming the
target cup.

Before anything runs, the target seeds (and, with ``conflict``, the donor pool) are checked
against the seeds the checkpoint was trained on for this task and difficulty (every
``training*.json`` of ``--ckpt``, the checkpoints it started from included:
``t2mem.train.mixture.trained_seeds``); an evaluation that would replay a training episode is
refused (exit 2) unless ``--allow-trained-seeds``. ``eval.json``'s ``meta.held_out`` records the
check.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from t2mem_client.local_server import LocalServer, LocalServerError
from t2mem_evaluation import report
from t2mem_evaluation.conditions import (
    CONDITIONS,
    CUP_PREFIX_TASKS,
    MEMORY_OFF,
    SANITY,
    Outcome,
    conflicting_donors,
    default_conditions,
    task_conditions,
)
from t2mem_evaluation.runner import Job, run_jobs
from t2mem_protos.errors import InvalidArgument

FIRST_EVAL_SEED = 100_000  # held-out target episodes start here (t2mem-collect starts at 0)
DONOR_POOL = 60  # seeds after the targets searched for conflicting donors
LAYOUT_MATCH_M = 1e-3  # two layouts are the same when every position differs by less (m)


class PrivilegedPrompt:
    """A task env whose observations (prefix included) carry a prompt naming the target cup."""

    def __init__(self, env: Any):
        self.env = env

    def _text(self) -> str:
        from t2mem.train.batches import privileged_text

        return privileged_text(int(self.env.target_cup))

    def reset(self, seed: int, difficulty: str = "easy") -> tuple[dict, dict]:
        obs, info = self.env.reset(seed=seed, difficulty=difficulty)
        text = self._text()
        return {**obs, "prompt": text}, {**info, "demo": [{**f, "prompt": text} for f in info["demo"]]}

    def step(self, action: Any) -> tuple:
        obs, *rest = self.env.step(action)
        return ({**obs, "prompt": self._text()}, *rest)

    def close(self) -> None:
        self.env.close()


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="t2mem-eval", description="Evaluate a checkpoint under memory interventions."
    )
    p.add_argument("--ckpt", type=Path, required=True)
    from t2mem_client.tasks import TASKS

    difficulties = list(dict.fromkeys(d for t in TASKS.values() for d in t.difficulties))
    p.add_argument("--task", default="VideoUnmask", choices=sorted(TASKS))
    p.add_argument("--difficulty", default="easy", choices=difficulties)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seeds", type=int, default=3, help="sampling seeds per episode")
    p.add_argument("--first-seed", type=int, default=FIRST_EVAL_SEED)
    p.add_argument(
        "--conditions",
        nargs="+",
        choices=CONDITIONS + SANITY,
        help="default: the task's (VideoUnmask: the seven of the paper's protocol)",
    )
    p.add_argument("--workers", type=int, default=2, help="concurrent episodes (worker threads)")
    p.add_argument("--server", help="host:port of a running server with this checkpoint")
    p.add_argument("--pi05-server", help="host:port of a running --memory off server of it (condition pi05)")
    p.add_argument("--transport", choices=("grpc", "http"), default="grpc")
    p.add_argument("--server-threads", type=int, default=1, help="torch threads of the local server")
    p.add_argument(
        "--retention-episodes", type=int, default=20, help="0: skip the adaptive-writing diagnostic"
    )
    p.add_argument("--data", type=Path, help="training data, to report configuration overlap")
    p.add_argument(
        "--allow-trained-seeds",
        action="store_true",
        help="evaluate even where target seeds were trained on (meta.held_out says so)",
    )
    p.add_argument("--privileged-prompt", action="store_true")
    p.add_argument("--out", type=Path)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.seeds < 1:
        p.error("--episodes and --seeds: expected >= 1")
    if not args.server and not (args.ckpt / "config.json").is_file():
        p.error(f"--ckpt {args.ckpt}: expected a checkpoint directory (with config.json)")
    task = TASKS[args.task]
    if args.difficulty not in task.difficulties:
        p.error(f"--difficulty {args.difficulty}: {args.task} has {', '.join(task.difficulties)}")
    if args.server and not args.pi05_server and MEMORY_OFF[0] in (args.conditions or ()):
        p.error("--conditions pi05 with --server: pass --pi05-server HOST:PORT (t2mem-serve --memory off)")
    allowed = task_conditions(args.task)
    if args.conditions is None:
        args.conditions = list(default_conditions(args.task))
    wrong = [c for c in args.conditions if c not in allowed]
    if wrong:
        p.error(
            f"--conditions {' '.join(wrong)}: not defined for {args.task}; expected among {' '.join(allowed)}"
        )
    if args.privileged_prompt and not hasattr(task, "draw_cups"):
        p.error(
            f"--privileged-prompt: names a target cup; {args.task} has none (VideoUnmask, ButtonUnmask do)"
        )
    return args


def task_facts(task: str, difficulty: str, seeds: Sequence[int]) -> dict[int, dict[str, Any]]:
    """Each seed's layout parameters (``info["layout"]``) and prompt; for the cup tasks also the
    prompt colour, target cup and colour order. Physics only, no rendering."""
    from t2mem_client.tasks import make

    env = make(task, render=False)
    try:
        out = {}
        for s in seeds:
            obs, info = env.reset(seed=s, difficulty=difficulty)
            facts: dict[str, Any] = {"layout": info["layout"], "prompt": obs["prompt"]}
            if hasattr(env, "target_cup"):
                facts |= {"colour": env.prompt_color, "cup": int(env.target_cup), "colors": list(env.colors)}
            out[s] = facts
        return out
    finally:
        env.close()


def layout_vector(layout: dict[str, Any]) -> tuple[tuple[Any, ...], list[float]]:
    """A layout's discrete facts (colours, target, swaps, counts: a hashable key) and its positions
    (every number under a position key, flattened; metres)."""
    positions: list[float] = []
    key: list[Any] = []
    for name in sorted(layout):
        value = layout[name]
        if name in ("slots", "cubes", "cups", "buttons", "targets", "button"):
            flat = list(_flatten(value))
            positions += flat
            key.append((name, len(flat)))
        else:
            key.append((name, json.dumps(value, sort_keys=True)))
    return tuple(key), positions


def _flatten(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from _flatten(v)
    else:
        yield float(value)


def shared_layouts(
    targets: dict[int, dict[str, Any]], train: Sequence[dict[str, Any]], tol: float = LAYOUT_MATCH_M
) -> list[int]:
    """The target seeds whose layout equals a training layout: same discrete facts and every
    position within ``tol`` (m). ``targets``: seed -> layout; O(targets x train x positions)."""
    import numpy as np

    groups: dict[tuple[Any, ...], list[list[float]]] = {}
    for layout in train:
        key, pos = layout_vector(layout)
        groups.setdefault(key, []).append(pos)
    shared = []
    for seed, layout in targets.items():
        key, pos = layout_vector(layout)
        if key not in groups:
            continue
        dist = (
            np.abs(np.asarray(groups[key]) - np.asarray(pos)).max(axis=1) if pos else np.zeros(1)
        )  # [train]
        if float(dist.min()) < tol:
            shared.append(seed)
    return shared


def held_out(ckpt: Path, task: str, difficulty: str, seeds: Sequence[int]) -> dict[str, Any]:
    """Which of ``seeds`` the checkpoint at ``ckpt`` was trained on for ``task`` / ``difficulty``,
    from its training records (``training*.json``; none: ``records`` is empty and nothing is
    known). ``trained`` lists the seeds trained on (all difficulties of the task, for the record)."""
    from t2mem.train.mixture import checkpoint_trained_seeds

    records, trained = checkpoint_trained_seeds(Path(ckpt))
    same = trained.get((task, difficulty), set())
    return {
        "records": [path.name for path in records],
        "checked_seeds": [min(seeds), max(seeds)] if seeds else [],
        "trained_on": sorted(set(seeds) & same),
        "trained": {d: [min(v), max(v), len(v)] for (t, d), v in sorted(trained.items()) if t == task and v},
    }


def checked_seeds(args: argparse.Namespace) -> list[int]:
    """The environment seeds an evaluation plays: its targets, and the donor pool with ``conflict``."""
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    if "conflict" in args.conditions:
        seeds += donor_pool(seeds)
    return seeds


def donor_pool(seeds: list[int]) -> list[int]:
    return list(range(seeds[-1] + 1, seeds[-1] + 1 + DONOR_POOL))


def build_jobs(args: argparse.Namespace, seeds: list[int]) -> tuple[list[Job], dict[int, int]]:
    donors: dict[int, int] = {}
    if "conflict" in args.conditions:
        pool = donor_pool(seeds)
        facts = task_facts(args.task, args.difficulty, seeds + pool)
        donors = conflicting_donors(seeds, lambda s: (facts[s]["colour"], facts[s]["cup"]), pool)
    jobs = [
        Job(c, s, k, donors.get(s) if c == "conflict" else None)
        for c in args.conditions
        for k in range(args.seeds)
        for s in seeds
    ]
    return jobs, donors


def overlap(data_dir: Path, facts: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """How many targets repeat a training episode: its (colour order, target cup) configuration
    (cup tasks) and, where the training episodes record ``layout``, its whole layout."""
    from t2mem.train.data import read_manifest

    episodes = read_manifest(data_dir).episodes
    out: dict[str, Any] = {"targets": len(facts)}
    if all("cup" in f for f in facts.values()) and all("colors" in e.meta for e in episodes):
        train = {(tuple(e.meta["colors"]), e.meta["target_cup"]) for e in episodes}
        out["targets_with_seen_configuration"] = sum(
            (tuple(f["colors"]), f["cup"]) in train for f in facts.values()
        )
        out["distinct_configurations"] = len({(tuple(f["colors"]), f["cup"]) for f in facts.values()})
    layouts = [e.meta["layout"] for e in episodes if "layout" in e.meta]
    if layouts:
        shared = shared_layouts({s: f["layout"] for s, f in facts.items()}, layouts)
        out["targets_with_seen_layout"] = len(shared)
        out["training_layouts"] = len(layouts)
    return out


def evaluate(
    args: argparse.Namespace, address: str, pi05_address: str | None = None
) -> tuple[list[Outcome], dict[int, int], int]:
    """Every job against the server at ``address`` (``pi05``'s against the memory-off server at
    ``pi05_address``): (outcomes, donors, the server's write stride)."""
    from t2mem_client.sdk import T2MemClient
    from t2mem_client.tasks import make

    with T2MemClient(address, args.transport) as probe:
        size, stride = probe.metadata.cameras[0].height, probe.horizons.write_stride
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    jobs, donors = build_jobs(args, seeds)

    def make_env() -> Any:
        env = make(args.task, image_size=size)
        return PrivilegedPrompt(env) if args.privileged_prompt else env

    bar = tqdm(total=len(jobs), unit="ep", disable=args.no_progress, dynamic_ncols=True)
    done: dict[str, list[bool]] = {}

    def on_done(o: Outcome) -> None:
        done.setdefault(o.condition, []).append(o.success)
        bar.update(1)
        bar.set_postfix_str(" ".join(f"{c} {100 * sum(v) / len(v):.0f}%" for c, v in done.items()))

    groups = [(address, [j for j in jobs if j.condition not in MEMORY_OFF])]
    groups.append((pi05_address, [j for j in jobs if j.condition in MEMORY_OFF]))
    outcomes: list[Outcome] = []
    try:
        for where, part in groups:
            if not part:
                continue
            if where is None:
                raise ValueError("condition pi05: expected a --memory off server, got none")
            outcomes += run_jobs(
                part,
                where,
                make_env,
                difficulty=args.difficulty,
                workers=args.workers,
                transport=args.transport,
                on_done=on_done,
            )
    finally:
        bar.close()
    return outcomes, donors, stride


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    holdout = held_out(args.ckpt, args.task, args.difficulty, checked_seeds(args))
    if holdout["trained_on"] and not args.allow_trained_seeds:
        got = holdout["trained_on"]
        print(
            f"t2mem-eval: --first-seed {args.first_seed}: {len(got)} of the evaluation's seeds "
            f"({got[0]}..{got[-1]}) were trained on ({args.task} {args.difficulty}, "
            f"{', '.join(holdout['records'])} of {args.ckpt}); expected held-out seeds: pass a "
            f"--first-seed after {max(got)}, or --allow-trained-seeds to evaluate on them anyway",
            file=sys.stderr,
        )
        return 2
    out = args.out or Path("out/eval") / args.ckpt.resolve().name
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    try:
        if args.server:
            outcomes, donors, write_stride = evaluate(args, args.server, args.pi05_server)
        else:
            threads = ["--threads", str(args.server_threads)]
            with contextlib.ExitStack() as stack:
                server = stack.enter_context(LocalServer.start(args.ckpt, threads))
                pi05 = None
                if any(c in MEMORY_OFF for c in args.conditions):
                    pi05 = stack.enter_context(LocalServer.start(args.ckpt, [*threads, "--memory", "off"]))
                outcomes, donors, write_stride = evaluate(
                    args, server.address(args.transport), pi05.address(args.transport) if pi05 else None
                )
    except LocalServerError as err:
        print(f"t2mem-eval: {err}", file=sys.stderr)
        return 2
    except InvalidArgument as err:  # e.g. the task's prompts are longer than the checkpoint takes
        print(f"t2mem-eval: --task {args.task}: the server refused an episode: {err}", file=sys.stderr)
        return 2
    retention = None
    if args.retention_episodes > 0 and args.task in CUP_PREFIX_TASKS:
        retention = run_retention(args)
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    meta: dict[str, Any] = {
        "ckpt": str(args.ckpt),
        "task": args.task,
        "difficulty": args.difficulty,
        "episodes": args.episodes,
        "seeds": seeds,
        "sample_seeds": args.seeds,
        "transport": args.transport,
        "write_stride": write_stride,
        "wall_s": round(time.perf_counter() - started, 1),
        "privileged_prompt": args.privileged_prompt,
        "conditions": list(args.conditions),
        "held_out": holdout,
    }
    if args.retention_episodes > 0 and retention is None:
        meta["retention"] = (
            f"not run: defined for {', '.join(CUP_PREFIX_TASKS)} (prefix frames 2..30 show the binding)"
        )
    if args.data:
        meta["training_overlap"] = overlap(args.data, task_facts(args.task, args.difficulty, seeds))
    summary = report.summarize(outcomes)
    doc = {
        "meta": meta,
        "summary": summary,
        "retention": retention,
        "donors": {str(k): v for k, v in donors.items()},
        "outcomes": [o.to_dict() for o in outcomes],
    }
    (out / "eval.json").write_text(json.dumps(doc, indent=1) + "\n")
    table = report.markdown(summary, retention, meta)
    (out / "eval.md").write_text(table)
    report.figure(summary, retention, out / "eval.png", f"{args.task} {args.difficulty}: {args.ckpt.name}")
    print(table)
    print(f"t2mem-eval: wrote {out}/eval.md, eval.json, eval.png in {meta['wall_s']:.0f} s")
    return 0


def run_retention(args: argparse.Namespace) -> dict[str, Any]:
    from t2mem.checkpoint import load
    from t2mem_client.tasks import make
    from t2mem_evaluation.retention import retention

    policy = load(args.ckpt)
    env = make(args.task, image_size=policy.cfg.vision.image_size)
    try:
        seeds = list(range(args.first_seed, args.first_seed + args.retention_episodes))
        return retention(policy, env, seeds, args.difficulty).to_dict()
    finally:
        env.close()


if __name__ == "__main__":
    sys.exit(main())
