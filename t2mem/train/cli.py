"""``t2mem-train``: train a T2Mem policy on collected episodes (``t2mem-collect``, native or LeRobot).

    t2mem-train --config tiny --data DIR[:WEIGHT] [--data DIR2[:WEIGHT] ...] --out CKPT
                [--recipe tiny] [--set FIELD=VALUE ...] [--resume] [--init CKPT] [--threads N]
                [--device auto|cpu|cuda]

    torchrun --nproc_per_node 2 -m t2mem.train.cli --config tiny --data DIR --out CKPT ...

The recipe defaults to the config's name when it names one (``tiny``), else ``paper``;
``--set`` overrides recipe fields (``--set cycles=1 --set demo_offset=none``), ``--model-set``
top-level config fields (``--model-set horizon=16``). ``--resume`` continues the run saved in
``CKPT/training`` bit-exactly (same recipe and data); ``--init`` starts a fresh run from another
checkpoint's weights, config and tokenizer (``--config`` may then be left out; given, it must be
the checkpoint's: an imported pi0.5 is trained this way); with both, ``--init`` applies only
while there is nothing to resume. ``CKPT`` is a loadable checkpoint after every save.

``--data`` takes the native format or a LeRobotDataset v3.0 directory (``t2mem.train.lerobot``);
``--lerobot-map`` says which of a LeRobot dataset's features are what (JSON, inline or a file; it
applies to every LeRobot dataset given).

Several tasks, one checkpoint: ``--data`` may be repeated (``t2mem.train.mixture``). Each batch
row draws its dataset with probability weight / sum of weights, then its frame or sequence within
that dataset; ``DIR:WEIGHT`` gives a relative weight (a number > 0 after the last ``:``), for every
``--data`` or for none; without weights each dataset weighs its number of usable episodes (Stage-2
sequences uniform over all episodes). Every episode keeps its own prompt; the norm stats are those
of the union of the datasets' execution states and actions (what the checkpoint's
``norm_stats.json`` then holds and the server normalizes with). The datasets must share image
size, cameras, state and action dims (else exit 2 naming the dataset and the field).
``CKPT/training.json`` lists every dataset (``datasets``: root, task, difficulty, episodes, exact
seeds as inclusive runs, weight, share) and, after ``--init``, the initializing checkpoint's
(``init``; ``mixture.trained_seeds`` reads both); ``--resume`` refuses another list, order or
weights.

    t2mem-train --config tiny --data out/data/vu-easyc-64 --data out/data/bu-easyc-64 --out CKPT
    t2mem-train --config tiny --data out/data/vu-easyc-64:1 --data out/data/bu-easyc-64:1 --out CKPT
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from t2mem import checkpoint
from t2mem.config import PolicyConfig, get_config, names, with_overrides
from t2mem.policy import T2MemPolicy
from t2mem.train import batches, data, mixture, recipe, state
from t2mem.train.trainer import Trainer, init_distributed


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="t2mem-train", description="Train T2Mem (Stage 1, alternating 2A/2B).")
    p.add_argument(
        "--config", choices=names(), help="model config (required without --init; default: --init's)"
    )
    p.add_argument(
        "--data",
        action="append",
        required=True,
        metavar="DIR[:WEIGHT]",
        help="a dataset directory: t2mem-collect's native format or a LeRobotDataset v3.0 (meta/info.json); "
        "repeat for several tasks, each optionally with a relative sampling weight (all or none; "
        "default: each dataset's episode count)",
    )
    p.add_argument(
        "--lerobot-map",
        metavar="JSON|FILE",
        help="LeRobot datasets: which features are the cameras, state, action, prefix flag and prompt "
        '(e.g. \'{"cameras": {"front": "observation.images.image"}, "demonstration": null}\'); '
        "default: observation.images.*, observation.state, action, demonstration if present, the task",
    )
    p.add_argument("--out", type=Path, required=True, help="checkpoint directory (created)")
    p.add_argument(
        "--recipe", choices=recipe.names(), help="default: the config's name if a recipe, else paper"
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--model-set", dest="model_overrides", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--resume", action="store_true", help="continue the run saved under --out")
    p.add_argument("--init", type=Path, help="start from this checkpoint's weights")
    p.add_argument("--threads", type=int, help="torch intra-op threads per process")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--save-every", type=int, default=200, help="updates between saves")
    p.add_argument("--log-every", type=int, default=10, help="updates between metrics lines")
    p.add_argument("--probe-every", type=int, default=0, help="updates between memory probes (0: none)")
    p.add_argument(
        "--privileged-prompt", action="store_true", help="sanity check: prompts name the target cup"
    )
    p.add_argument(
        "--skip-bad", action="store_true", help="leave out bad episode files (listed) instead of failing"
    )
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def _model_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep:
            raise SystemExit(f"t2mem-train: --model-set {item!r}: expected FIELD=VALUE")
        out[key] = json.loads(text)
    return out


def overridden(cfg: PolicyConfig, items: list[str]) -> PolicyConfig:
    """``cfg`` with ``--model-set`` values: ``FIELD=VALUE`` (top level) or ``SUB.FIELD=VALUE``
    (a field of a sub-config, e.g. ``vision.patch_size=8``); VALUE is JSON."""
    try:
        return with_overrides(cfg, _model_overrides(items))
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"t2mem-train: --model-set: {exc}") from None


def data_misfit(cfg: PolicyConfig, manifest: data.Manifest) -> str:
    """Why the dataset's state, action or cameras do not fit the config ("" when they do)."""
    problems = []
    if manifest.proprio_dim != cfg.proprio_dim:
        problems.append(f"state dim {manifest.proprio_dim} (the config's proprio_dim is {cfg.proprio_dim})")
    if manifest.action_dim != cfg.action_dim:
        problems.append(f"action dim {manifest.action_dim} (the config's action_dim is {cfg.action_dim})")
    unknown = [c for c in manifest.cameras if c not in cfg.cameras]
    if unknown:
        problems.append(f"camera(s) {unknown} not among the config's {list(cfg.cameras)}")
    if not problems:
        return ""
    return (
        "does not fit config " + cfg.name + ": " + "; ".join(problems)
        + " (--model-set proprio_dim=N / action_dim=N, or --lerobot-map to name the cameras)"
    )  # fmt: skip


def describe(mix: mixture.Mixture) -> str:
    """ "120 episodes of VideoUnmask easy" (one dataset) or each dataset with its share."""

    def one(p: data.Dataset) -> str:
        return f"{len(p.episodes)} episodes of {p.manifest.task} {p.manifest.difficulty}"

    if len(mix.parts) == 1:
        return one(mix.parts[0])
    return " + ".join(f"{one(p)} (share {s:.2f})" for p, s in zip(mix.parts, mix.probabilities))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    dist_info, device = init_distributed(args.device)
    try:
        overrides = recipe.parse_overrides(args.overrides)
        feature_map = None
        if args.lerobot_map is not None:
            from t2mem.train.lerobot import FeatureMap

            feature_map = FeatureMap.from_json(args.lerobot_map)
        parts, weights = mixture.load_sources(args.data, skip_bad=args.skip_bad, feature_map=feature_map)
    except (ValueError, KeyError) as err:
        print(f"t2mem-train: {err}", file=sys.stderr)
        return 2
    for part in parts:
        for problem in part.skipped:
            print(f"t2mem-train: skipped {problem}", file=sys.stderr)
    source = None
    if args.init is not None:  # its config and tokenizer (an imported pi0.5 has its own)
        try:
            source = checkpoint.load(args.init, device=device)
        except checkpoint.CheckpointError as err:
            print(f"t2mem-train: --init {args.init}: {err}", file=sys.stderr)
            return 2
    if args.config is None and source is None:
        print(
            "t2mem-train: --config: expected a config name (or --init CKPT to take its config)",
            file=sys.stderr,
        )
        return 2
    if args.config is None:
        cfg = overridden(source.cfg, args.model_overrides)
    else:
        cfg = overridden(get_config(args.config), args.model_overrides)
    if source is not None and source.cfg != cfg:
        print(
            f"t2mem-train: --init {args.init}: another config ({source.cfg.name}); leave --config and "
            "--model-set out to train with the checkpoint's",
            file=sys.stderr,
        )
        return 2
    try:  # the config's own recipe (``--init``'s when it gives the config)
        r = recipe.get_recipe(
            args.recipe or (cfg.name if cfg.name in recipe.names() else "paper"), **overrides
        )
    except (ValueError, KeyError) as err:
        print(f"t2mem-train: {err}", file=sys.stderr)
        return 2
    for part in parts:
        misfit = data_misfit(cfg, part.manifest)
        if misfit:
            print(f"t2mem-train: --data {part.root}: {misfit}", file=sys.stderr)
            return 2
    try:
        dataset = mixture.combine(parts, weights)
    except data.DataError as err:
        print(f"t2mem-train: --data {err}", file=sys.stderr)
        return 2
    tokenizer = source.tokenizer if source is not None else None
    policy = T2MemPolicy(cfg, device=device, norm_stats=dataset.norm_stats, seed=r.seed, tokenizer=tokenizer)
    if source is not None and not (args.resume and state.latest(args.out) is not None):
        policy.load_state_dict(source.state_dict())
    policy.train()
    try:
        trainer = Trainer(
            policy,
            dataset,
            r,
            args.out,
            resume=args.resume,
            save_every=args.save_every,
            log_every=args.log_every,
            probe_every=args.probe_every,
            progress=not args.no_progress,
            prompt_fn=batches.privileged_prompt if args.privileged_prompt else batches.task_prompt,
            dist_info=dist_info,
            init=mixture.init_record(args.init) if args.init is not None else None,
        )
    except ValueError as err:  # resume with another recipe or data, batch sizes vs world size
        print(f"t2mem-train: {err}", file=sys.stderr)
        return 2
    if dist_info.main:
        n = sum(p.numel() for p in policy.parameters())
        print(
            f"t2mem-train: {cfg.name} ({n:,} parameters) on {describe(dataset)}; recipe {r.name} ({r.mode}): "
            + ", ".join(f"{p} {k}" for p, k in r.schedule())
            + f"; {dist_info.world} process(es) on {device}, from update {trainer.update}",
            flush=True,
        )
    trainer.run()
    if dist_info.main:
        print(f"t2mem-train: wrote {args.out} after {trainer.update} updates", flush=True)
    if dist_info.world > 1:
        torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
