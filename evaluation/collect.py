"""``t2mem-collect``: scripted-expert episodes of a memory task in the ``t2mem.train.data`` format,
or as a LeRobotDataset v3.0 (``t2mem.train.lerobot``).

    t2mem-collect --task VideoUnmask --difficulty easy --episodes 120 --out data/vu-easy
                  [--image-size 64] [--seed-start 0] [--tail-steps 32]
                  [--format native|lerobot] [--native DIR] [--crf 0]
    t2mem-collect --convert NATIVE_DIR --format lerobot --out DIR [--crf 0]

``--format lerobot`` collects into the native format first (``--native``, default ``OUT-native``:
the resumable record) and then writes its usable episodes to ``--out`` as a LeRobot dataset: the
demonstration prefix and the execution steps as frames (the prefix flagged ``demonstration``),
the cameras as H.264 MP4 (``--crf``: 0, the default, keeps every pixel within 2 of 255; higher
values trade edges for size), the expert's tail per episode. ``--convert`` does the second step
for an existing native dataset.

Episode i uses seed ``seed-start + i``. Images are rendered at ``--image-size`` directly (the
tiny model's 64 x 64 by default). The manifest is rewritten after every episode, so an
interrupted run resumes where it stopped: entries whose files verify are kept, bad or missing
ones are reported and collected again. Episodes the expert fails are recorded (and reported)
but never used for training. Norm stats are computed over all good episodes at the end.

A task ends the step its success predicate first holds; ``--tail-steps`` more actions of the
expert's plan (finishing the motion, then holding) are recorded after a success as chunk targets
without observations (``tail_actions``, see ``t2mem.train.data``). Kept entries recorded with
another tail length are collected again.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from t2mem.train import data, lerobot

STATE_NAMES = ("x", "y", "z", "yaw", "finger_opening")  # MemoryTaskEnv.gripper_state()


def run_expert(env: Any, expert: Any, seed: int, difficulty: str, tail_steps: int = 0) -> dict[str, Any]:
    """One expert episode: prefix frames, execution observations and actions, outcome, and after
    a success ``tail_steps`` further actions of the expert's plan (the env is not stepped)."""
    obs, info = env.reset(seed=seed, difficulty=difficulty)
    demo = info["demo"]
    frames, actions = [], []
    while True:
        action = expert.act(obs, info)
        frames.append(obs)
        actions.append(np.asarray(action, np.float32))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    extra = tail_steps if info["success"] else 0
    tail = [np.asarray(expert.act(obs, info), np.float32) for _ in range(extra)]
    return {
        "demo": demo,
        "frames": frames,
        "actions": actions,
        "tail": tail,
        "success": info["success"],
        "reason": info["reason"],
    }


def task_meta(env: Any) -> dict[str, Any]:
    """Privileged task facts worth keeping with an episode (for pairing and sanity checks)."""
    meta: dict[str, Any] = {}
    for key in ("colors", "target_cup", "method", "required_swings", "required_pass", "highlighted"):
        value = getattr(env, key, None)
        if value is not None:
            meta[key] = value.tolist() if isinstance(value, np.ndarray) else value
    if getattr(env, "episode_layout", None):
        meta["layout"] = env.episode_layout  # t2mem_client.tasks: the episode's layout parameters
    return meta


def collect(
    task: str,
    difficulty: str,
    episodes: int,
    out: Path,
    image_size: int = 64,
    seed_start: int = 0,
    tail_steps: int = 32,
    expert: dict[str, Any] | None = None,
) -> data.Manifest:
    """Collect (or complete) a dataset; returns its manifest. Prints what it reuses and redoes.
    ``expert``: options of the task's scripted expert (``make_expert``), recorded in each episode's
    ``meta["expert"]``; an episode made with other options is collected again."""
    options = dict(expert or {})
    from t2mem_client.tasks import ACTION_FIELDS, CAMERAS, make, make_expert  # the simulator: only here

    out.mkdir(parents=True, exist_ok=True)
    env = make(task, image_size=image_size)
    proprio_dim = len(env.reset(seed=seed_start, difficulty=difficulty)[0]["state"])
    fresh = data.Manifest(task, difficulty, image_size, tuple(CAMERAS), proprio_dim, len(ACTION_FIELDS))
    manifest = fresh
    kept: dict[int, data.EpisodeInfo] = {}
    if (out / data.MANIFEST).exists():
        manifest, good, problems = data.verify(out)
        if not manifest.same_kind(fresh):
            raise SystemExit(f"t2mem-collect: {out} holds another kind of dataset ({manifest.task})")
        kept = {
            e.seed: e
            for e in good
            if e.tail_steps == (tail_steps if e.success else 0) and e.meta.get("expert", {}) == options
        }
        if len(kept) < len(good):
            redo = len(good) - len(kept)
            print(f"t2mem-collect: {redo} episode(s) with another tail length or expert, collecting again")
        for p in problems:
            print(f"t2mem-collect: bad episode, collecting it again: {p}", file=sys.stderr)
    seeds = range(seed_start, seed_start + episodes)
    todo = [s for s in seeds if s not in kept]
    print(
        f"t2mem-collect: {task} {difficulty} at {image_size}px -> {out}: "
        f"{len(seeds) - len(todo)} kept, {len(todo)} to collect"
    )
    scripted = make_expert(env, **options)
    try:
        for seed in tqdm(todo, desc="episodes", unit="ep"):
            ep = run_expert(env, scripted, seed, difficulty, tail_steps)
            info = data.write_episode(
                out,
                seed,
                ep["demo"],
                ep["frames"],
                ep["actions"],
                cameras=CAMERAS,
                success=ep["success"],
                reason=ep["reason"],
                meta={**task_meta(env), **({"expert": options} if options else {})},
                tail_actions=ep["tail"],
            )
            if not info.success:
                tqdm.write(f"t2mem-collect: seed {seed}: the expert failed ({info.reason}); never used")
            kept[seed] = info
            manifest.episodes = sorted(kept.values(), key=lambda e: e.seed)
            data.write_manifest(out, manifest)
    finally:
        env.close()
    manifest.episodes = sorted(kept.values(), key=lambda e: e.seed)
    data.write_manifest(out, manifest)
    usable = [data.read_episode(out, e, manifest) for e in manifest.episodes if e.success]
    stats = data.compute_norm_stats([e.state for e in usable], [e.actions for e in usable])
    data.write_norm_stats(out, stats)
    steps = sum(e.steps for e in usable)
    print(
        f"t2mem-collect: {len(usable)} usable episodes, {steps} execution steps; "
        f"norm stats in {out / data.NORM_FILE}"
    )
    return manifest


def to_lerobot(native: Path, out: Path, crf: int = lerobot.VideoSettings.crf) -> dict[str, Any]:
    """Write the usable episodes of the native dataset ``native`` as a LeRobot dataset at ``out``,
    at the tasks' control rate, with the tasks' state and action names; returns info.json."""
    from t2mem_client.tasks import ACTION_FIELDS
    from t2mem_client.tasks.scene import CONTROL_HZ

    manifest = data.read_manifest(native)
    info = lerobot.convert(
        native,
        out,
        fps=CONTROL_HZ,
        video=lerobot.VideoSettings(crf=crf),
        state_names=STATE_NAMES if manifest.proprio_dim == len(STATE_NAMES) else None,
        action_names=ACTION_FIELDS if manifest.action_dim == len(ACTION_FIELDS) else None,
    )
    print(
        f"t2mem-collect: LeRobotDataset {info['codebase_version']} in {out}: {info['total_episodes']} "
        f"episodes, {info['total_frames']} frames at {info['fps']} fps"
    )
    return info


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2mem-collect", description=__doc__.split("\n\n")[0])
    from t2mem_client.tasks import TASKS

    p.add_argument("--task", default="VideoUnmask", choices=sorted(TASKS))
    difficulties = list(dict.fromkeys(d for t in TASKS.values() for d in t.difficulties))
    p.add_argument("--difficulty", default="easy", choices=difficulties)
    p.add_argument("--episodes", type=int, help="episodes to collect (required unless --convert)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--format", choices=("native", "lerobot"), default="native")
    p.add_argument("--native", type=Path, help="--format lerobot: the native record (default: OUT-native)")
    p.add_argument("--convert", type=Path, metavar="NATIVE_DIR", help="convert this native dataset instead")
    p.add_argument(
        "--crf", type=int, default=lerobot.VideoSettings.crf, help="LeRobot videos: H.264 quality (0: best)"
    )
    p.add_argument("--image-size", type=int, default=64, help="render size (the model's; tiny: 64)")
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument(
        "--tail-steps", type=int, default=32, help="plan actions recorded past a success (chunk targets)"
    )
    p.add_argument(
        "--press-dwell",
        type=int,
        help="ButtonUnmask: control steps the expert holds the button down (default: the expert's, 3); "
        "recorded in each episode's meta",
    )
    p.add_argument(
        "--wait-over-cup",
        action="store_true",
        help="ButtonUnmask: the expert waits above the chosen cup (fingers open) once the cups cover "
        "the cubes, instead of above the button; recorded in each episode's meta",
    )
    args = p.parse_args(argv)
    if not 0 <= args.crf <= 51:
        p.error("--crf: expected 0..51")
    if args.convert is not None:
        if args.format != "lerobot":
            p.error("--convert: expected --format lerobot")
        if not (args.convert / data.MANIFEST).is_file():
            p.error(f"--convert: expected a native dataset ({args.convert / data.MANIFEST} missing)")
        try:
            to_lerobot(args.convert, args.out, args.crf)
        except data.DataError as err:
            print(f"t2mem-collect: {err}", file=sys.stderr)
            return 2
        return 0
    if args.episodes is None or args.episodes < 1:
        p.error("--episodes: expected >= 1")
    if args.difficulty not in TASKS[args.task].difficulties:
        p.error(f"--difficulty {args.difficulty}: {args.task} has {', '.join(TASKS[args.task].difficulties)}")
    if args.tail_steps < 0:
        p.error("--tail-steps: expected >= 0")
    if args.native is not None and args.format != "lerobot":
        p.error("--native: applies to --format lerobot only")
    expert: dict[str, Any] = {}
    if args.press_dwell is not None:
        if args.task != "ButtonUnmask":
            p.error(f"--press-dwell: applies to ButtonUnmask only, got --task {args.task}")
        if args.press_dwell < 1:
            p.error(f"--press-dwell: expected an integer >= 1, got {args.press_dwell}")
        expert["press_dwell"] = args.press_dwell
    if args.wait_over_cup:
        if args.task != "ButtonUnmask":
            p.error(f"--wait-over-cup: applies to ButtonUnmask only, got --task {args.task}")
        expert["wait_over_cup"] = True
    native = args.out
    if args.format == "lerobot":
        native = args.native or args.out.with_name(args.out.name + "-native")
        if native.resolve() == args.out.resolve():
            p.error("--native: expected another directory than --out")
    collect(
        args.task,
        args.difficulty,
        args.episodes,
        native,
        args.image_size,
        args.seed_start,
        args.tail_steps,
        expert,
    )
    if args.format == "lerobot":
        try:
            to_lerobot(native, args.out, args.crf)
        except data.DataError as err:
            print(f"t2mem-collect: {err}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
