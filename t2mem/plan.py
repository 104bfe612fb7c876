"""Training plans: what each stage of a recipe trains, counted on the meta device.

``python -m t2mem.config NAME [--recipe R] [--stage S]`` prints the parameter table of config
NAME (``t2mem.params``) and, for each stage S of recipe R (``1``, ``2A``, ``2B``, ``joint``;
all by default), the trainable groups with their parameter counts, the frozen rest, and the
memory the trainable slow parameters add in training: FP32 gradients plus AdamW's two FP32
moments, 12 bytes per trainable parameter (activations and the fast state not included).
The recipe's VLM LoRA (if any) is attached to the meta model first, as the trainer does.
"""

from __future__ import annotations

import argparse
from collections import OrderedDict
from dataclasses import dataclass

from t2mem import lora, params
from t2mem.config import PolicyConfig, get_config, names
from t2mem.policy import T2MemPolicy
from t2mem.train import groups
from t2mem.train.recipe import JOINT, MEMORY_PHASE, POLICY_PHASE, STAGE1, Recipe, get_recipe
from t2mem.train.recipe import names as recipe_names

STAGES = OrderedDict((("1", STAGE1), ("2A", MEMORY_PHASE), ("2B", POLICY_PHASE), ("joint", JOINT)))
OPTIMIZER_BYTES = 12  # per trainable parameter: FP32 gradient + AdamW exp_avg + exp_avg_sq


@dataclass(frozen=True)
class StagePlan:
    stage: str  # "1", "2A", "2B", "joint"
    trainable: OrderedDict[str, int]  # group -> parameters, in ``groups.GROUPS`` order
    frozen: int

    @property
    def trainable_total(self) -> int:
        return sum(self.trainable.values())

    @property
    def optimizer_bytes(self) -> int:
        return OPTIMIZER_BYTES * self.trainable_total


def group_counts(policy: T2MemPolicy) -> OrderedDict[str, int]:
    """Parameters per training group (``t2mem.train.groups``), every group listed."""
    out: OrderedDict[str, int] = OrderedDict((g, 0) for g in groups.GROUPS)
    for n, p in policy.named_parameters():
        out[groups.group_of(n)] += p.numel()
    return out


def training_model(cfg: PolicyConfig, recipe: Recipe) -> T2MemPolicy:
    """The meta-device model the recipe trains (its VLM LoRA attached)."""
    return lora.attach(T2MemPolicy(cfg, device="meta"), recipe.lora())


def plan(cfg: PolicyConfig, recipe: Recipe, stages: tuple[str, ...] = tuple(STAGES)) -> list[StagePlan]:
    """Trainable groups and counts of each stage (names as ``STAGES``); nothing allocated."""
    counts = group_counts(training_model(cfg, recipe))
    total = sum(counts.values())
    out = []
    for s in stages:
        if s not in STAGES:
            raise KeyError(f"stage {s!r}: expected one of {list(STAGES)}")
        chosen = set(groups.phase_groups(recipe, STAGES[s]))
        trainable = OrderedDict((g, counts[g]) for g in groups.GROUPS if g in chosen and counts[g])
        out.append(StagePlan(s, trainable, total - sum(trainable.values())))
    return out


def format_plan(cfg: PolicyConfig, recipe: Recipe, stages: tuple[str, ...] = tuple(STAGES)) -> str:
    lines = [f"Trainable parameters per stage: config {cfg.name!r}, recipe {recipe.name!r} (meta device)"]
    r = recipe.lora()
    lines.append(
        f"  VLM LoRA: rank {r.rank}, alpha {r.alpha:g} on {', '.join(r.targets)}"
        if r.enabled
        else "  VLM LoRA: none"
    )
    width = max(len(v) for v in groups.LABELS.values()) + 2
    for p in plan(cfg, recipe, stages):
        lines.append("")
        lines.append(f"  Stage {p.stage}")
        for g, n in p.trainable.items():
            lines.append(f"    {groups.LABELS[g]:<{width}}{n:>16,}")
        lines.append(
            f"    {'trainable total':<{width}}{p.trainable_total:>16,}   ({p.trainable_total / 1e6:.2f}M)"
        )
        lines.append(f"    {'frozen':<{width}}{p.frozen:>16,}")
        lines.append(f"    {'grads + AdamW moments (FP32)':<{width}}{p.optimizer_bytes / 2**30:>16.2f} GiB")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m t2mem.config NAME``: the parameter table and the per-stage training plan."""
    parser = argparse.ArgumentParser(prog="python -m t2mem.config", description=main.__doc__)
    parser.add_argument("name", choices=names())
    parser.add_argument(
        "--recipe", default="paper", choices=recipe_names(), help="training recipe (default paper)"
    )
    parser.add_argument("--stage", choices=list(STAGES), help="one stage (default: every stage)")
    args = parser.parse_args(argv)
    cfg = get_config(args.name)
    print(params.format_table(cfg))
    print()
    print(format_plan(cfg, get_recipe(args.recipe), (args.stage,) if args.stage else tuple(STAGES)))
    return 0
