"""Time one training update of each stage (1, 2A, 2B) at the ``small`` scale on this CPU.

``python -m t2mem_loadtest.bench_train [--repeats N] [--frames B1] [--sequences B2]`` (``make bench-train``)

The real ``t2mem.train.Trainer`` runs the ``paper`` recipe's groups (VLM LoRA rank 16 in Stages
1 and 2B, base VLM and vision frozen, proprio projection from 2B) on a synthetic dataset written
to a temporary folder (episodes of 9 demonstration frames and 6 execution steps, two 64 x 64
cameras); only the batch sizes are scaled down for a CPU (``--frames`` single frames per Stage-1
update, ``--sequences`` sequences per Stage-2 update; the paper's are 64 and 32). Each stage
runs ``repeats + 1`` updates; the first (optimizer creation, allocator warm-up) is dropped and
the median of the rest is printed with its trainable parameter count, in milliseconds per
update. Each stage has its own trainer and the stages are timed in alternation (one update of
each per round), so a change of load on a shared machine hits all three alike and the ratios
to Stage 1 hold; absolute figures depend on the machine (the CPU is printed).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from t2mem.config import get_config
from t2mem.policy import T2MemPolicy
from t2mem.train import data, groups
from t2mem.train.recipe import MEMORY_PHASE, POLICY_PHASE, STAGE1, get_recipe
from t2mem.train.trainer import Trainer

STAGE_NAMES = {STAGE1: "1 (memory-free frames)", MEMORY_PHASE: "2A (memory)", POLICY_PHASE: "2B (policy)"}
CAMERAS = ("front", "wrist")


def cpu_name() -> str:
    """Model name, family/model, logical CPUs and the widest x86 vector extension."""
    try:
        info: dict[str, str] = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
        flags = set(info.get("flags", "").split())
        vec = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
        name, family, model = (info.get(k, "?") for k in ("model name", "cpu family", "model"))
        return f"{name} (family {family} model {model}), {os.cpu_count()} logical CPUs, {vec}"
    except OSError:
        return platform.processor() or "unknown CPU"


def write_dataset(root: Path, episodes: int = 4, demo: int = 9, steps: int = 6) -> data.Dataset:
    """A synthetic dataset in the on-disk format (random images, linear state/action paths)."""
    manifest = data.Manifest("Synthetic", "easy", 64, CAMERAS, 5, 5)
    for seed in range(episodes):
        rng = np.random.default_rng(seed)

        def obs(state: np.ndarray, rng=rng) -> dict:
            return {
                "images": {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in CAMERAS},
                "state": state.astype(np.float32),
                "prompt": "put the cube in the cup that hid it",
            }

        path = rng.normal(size=(steps + 1, 5)).cumsum(0).astype(np.float32) * 0.05
        info = data.write_episode(
            root,
            seed,
            [obs(path[0]) for _ in range(demo)],
            [obs(path[t]) for t in range(steps)],
            [path[t + 1] for t in range(steps)],
            cameras=CAMERAS,
            success=True,
            reason="ok",
            meta={},
        )
        manifest.episodes.append(info)
    data.write_manifest(root, manifest)
    eps = [data.read_episode(root, e, manifest) for e in manifest.episodes]
    data.write_norm_stats(root, data.compute_norm_stats([e.state for e in eps], [e.actions for e in eps]))
    return data.load(root)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.bench_train", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--config", default="small")
    parser.add_argument("--repeats", type=int, default=3, help="timed updates per stage (after one warm-up)")
    parser.add_argument("--frames", type=int, default=4, help="frames per Stage-1 update")
    parser.add_argument("--sequences", type=int, default=2, help="sequences per Stage-2 update")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    n = args.repeats + 1
    base = dict(stage1_batch=args.frames, sequence_batch=args.sequences, warmup=1, cycles=1)
    recipes = {  # one single-stage recipe per stage, so the stages can be timed in alternation
        STAGE1: get_recipe("paper", **base, stage1_updates=n, memory_updates=0, policy_updates=0),
        MEMORY_PHASE: get_recipe("paper", **base, stage1_updates=0, memory_updates=n, policy_updates=0),
        POLICY_PHASE: get_recipe("paper", **base, stage1_updates=0, memory_updates=0, policy_updates=n),
    }
    cfg = get_config(args.config)
    times: dict[str, list[float]] = {phase: [] for phase in recipes}
    with tempfile.TemporaryDirectory(prefix="t2mem-bench-train-") as tmp:
        ds = write_dataset(Path(tmp) / "data")
        trainers = {
            phase: Trainer(
                T2MemPolicy(cfg, norm_stats=ds.norm_stats, seed=0).train(),
                ds,
                r,
                Path(tmp) / phase,
                progress=False,
                save_every=10**9,
            )
            for phase, r in recipes.items()
        }
        steps = {phase: len(t.batch(0)) for phase, t in trainers.items()}  # time steps per update
        for k in range(n):  # round k: one update of each stage, back to back
            for phase, trainer in trainers.items():
                t0 = time.perf_counter()
                trainer.train_step()
                times[phase].append(time.perf_counter() - t0)
                print(f"  round {k} stage {STAGE_NAMES[phase].split()[0]}: {times[phase][-1] * 1e3:.0f} ms",
                      file=sys.stderr, flush=True)  # fmt: skip
        trainable = {
            phase: sum(p.numel() for _, p in groups.named(t.policy, groups.phase_groups(t.recipe, phase)))
            for phase, t in trainers.items()
        }
    recipe = recipes[STAGE1]
    print(f"bench-train: config {cfg.name!r}, recipe 'paper' groups (VLM LoRA rank {recipe.vlm_lora_rank})")
    print(f"CPU: {cpu_name()}, torch {torch.__version__}, {torch.get_num_threads()} intra-op thread(s)")
    print(
        f"batch: {args.frames} frames (Stage 1), {args.sequences} sequences of {steps[MEMORY_PHASE]} steps "
        f"(Stage 2); median of {args.repeats} updates after 1 warm-up"
    )
    print()
    print(f"  {'stage':<24}{'trainable':>14}{'ms / update':>14}{'min':>10}{'max':>10}")
    for phase, ts in times.items():
        kept = ts[1:] or ts
        med = statistics.median(kept) * 1e3
        print(
            f"  {STAGE_NAMES[phase]:<24}{trainable[phase]:>14,}{med:>14.0f}"
            f"{min(kept) * 1e3:>10.0f}{max(kept) * 1e3:>10.0f}"
        )
    base = statistics.median(times[STAGE1][1:] or times[STAGE1])
    for phase in (MEMORY_PHASE, POLICY_PHASE):
        ratio = statistics.median(times[phase][1:] or times[phase]) / base
        print(f"  ratio {STAGE_NAMES[phase].split()[0]} / 1: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
