"""Training recipes: stage budgets, learning rates, batch sizes, write schedules (named variants).

    paper   Table "Released training recipe" (Appendix B): Stage 1 20,000 updates at 2e-5 on
            64-frame batches; then alternating 2A / 2B, 500 updates each per cycle, memory 7.5e-5
            (gates 5e-4), policy 3e-5, 32 sequences per update; 2 cycles = the step-2,000
            checkpoint (1,000 updates per group). Joint baseline: 2,000 updates of everything,
            memory 6e-5, gates 5e-4, policy 3e-5. 25-update warm-up. Every execution frame is
            supervised; demo writes at stride 16 from frame 8 (the SDK's default schedule).
            Trainable groups per stage as the table's "Updated group" row (t2mem.train.groups):
            Stage 1 VLM LoRA + complete AE + action/time projections, 2A the memory side, 2B
            VLM LoRA + AE + action/time + proprioceptive projections; vision encoder and base
            VLM frozen throughout. The paper gives no rank for its VLM LoRA: rank 16, alpha 16
            on every linear map of each VLM layer (attention q/k/v/o, GeGLU gate+up and down),
            the rank and alpha of openpi's ``gemma_2b_lora`` that pi0.5 fine-tuning uses.
    tiny    the same structure scaled to the tiny model on a 2-core CPU (67 minutes measured, 2
            gloo processes): nothing is pretrained, so Stage 1 also trains the vision encoder
            and VLM, half of its frames are demo-view frames, and the learning rates are those
            of a small model trained from scratch; 7 cycles of 300 + 300 updates on 16
            sequences, each supervised at its replanning frame(s) only (``loss_frames = 0``);
            the demo write offset is drawn per sequence in [0, 16) so the checkpoint does not
            depend on one phase of the stride-16 schedule (the SDK's offset 8 is one of them);
            a task without a prefix has its first-chunk views at its step-0 frame (ButtonUnmask's
            first chunk goes to the button: localization, no memory).
    test    a handful of updates for the test suite.

``get_recipe(name, **overrides)``; ``parse_overrides(["cycles=1", ...])`` types CLI overrides
after the fields.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any

from t2mem.config import LORA_TARGETS, LoRAConfig

STAGE1, MEMORY_PHASE, POLICY_PHASE, JOINT = "stage1", "memory", "policy", "joint"
PHASES = (STAGE1, MEMORY_PHASE, POLICY_PHASE, JOINT)
MODES = ("alternating", "joint")


@dataclass(frozen=True)
class Recipe:
    name: str = "paper"
    mode: str = "alternating"  # or "joint": the non-alternating baseline
    train_vlm: bool = False  # vision encoder + prompt embedding + base VLM in the policy group
    stage1_proprio: bool = True  # Stage 1 also trains the proprio projection (the paper's: no)
    vlm_lora_rank: int = 0  # LoRA on the VLM, attached before training if the model has none
    vlm_lora_alpha: float = 16.0
    vlm_lora_targets: tuple[str, ...] = LORA_TARGETS
    # Stage 1: memory-free, single execution frames
    stage1_updates: int = 20_000
    stage1_lr: float = 2e-5
    stage1_batch: int = 64  # frames per update
    stage1_demo_view: float = 0.0  # fraction of Stage-1 frames that are demo-view frames (batches.py)
    demo_view_frames: int = 24  # demo-view frames come from prefix frames 0..this (binding visible)
    stage1_first_without_prefix: bool = False  # a demo-view draw of a prefix-less episode: its step 0
    # Stage 2: sequences
    cycles: int = 2
    memory_updates: int = 500  # 2A updates per cycle
    policy_updates: int = 500  # 2B updates per cycle
    memory_lr: float = 7.5e-5
    gate_lr: float = 5e-4
    policy_lr: float = 3e-5
    joint_updates: int = 2_000
    joint_memory_lr: float = 6e-5
    joint_gate_lr: float = 5e-4
    joint_policy_lr: float = 3e-5
    sequence_batch: int = 32  # sequences per update
    warmup: int = 25  # linear warm-up of each optimizer, in its own updates
    stage1_cosine: bool = True  # Stage 1 lr decays (cosine) to 10% by its end
    grad_clip: float = 1.0
    weight_decay: float = 0.0
    # write / supervision schedule of a sequence (environment steps, prefix frames)
    demo_stride: int = 16
    demo_offset: int | None = 8  # None: drawn per sequence in [0, demo_stride)
    write_stride: int = 16
    execution_horizon: int = 32
    loss_frames: int | None = None  # None: every valid execution frame
    first_chunk_weight: float = 1.0  # Stage 2 loss weight of execution frame 0 (the first chunk)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: expected one of {list(MODES)}, got {self.mode!r}")
        for f in ("stage1_batch", "sequence_batch", "demo_stride", "write_stride", "execution_horizon"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f}: expected >= 1, got {getattr(self, f)}")
        if not (self.first_chunk_weight > 0 and math.isfinite(self.first_chunk_weight)):
            raise ValueError(
                f"first_chunk_weight: expected a finite number > 0, got {self.first_chunk_weight}"
            )
        if self.demo_offset is not None and not 0 <= self.demo_offset:
            raise ValueError(f"demo_offset: expected >= 0 or None, got {self.demo_offset}")
        self.lora()  # validates rank and targets

    def lora(self) -> LoRAConfig:
        """The VLM LoRA this recipe trains (rank 0: none)."""
        return LoRAConfig(self.vlm_lora_rank, self.vlm_lora_alpha, tuple(self.vlm_lora_targets))

    def schedule(self) -> list[tuple[str, int]]:
        """The phases in order with their update counts (zero-length phases dropped)."""
        phases = [(STAGE1, self.stage1_updates)]
        if self.mode == "joint":
            phases.append((JOINT, self.joint_updates))
        else:
            for _ in range(self.cycles):
                phases += [(MEMORY_PHASE, self.memory_updates), (POLICY_PHASE, self.policy_updates)]
        return [(p, n) for p, n in phases if n > 0]

    @property
    def total_updates(self) -> int:
        return sum(n for _, n in self.schedule())

    def phase_at(self, update: int) -> tuple[str, int, int]:
        """(phase, index of the update within its phase, phase length) of global ``update``."""
        start = 0
        for phase, n in self.schedule():
            if update < start + n:
                return phase, update - start, n
            start += n
        raise IndexError(f"update {update}: past the recipe's {self.total_updates} updates")

    def extends(self, other: Recipe) -> bool:
        """Whether this recipe is ``other`` with more cycles (or joint updates) appended: a run of
        ``other`` can be resumed under it and continues as a run of this recipe from the start."""
        grown = ("cycles", "joint_updates")
        mine = {k: v for k, v in self.to_dict().items() if k not in grown}
        theirs = {k: v for k, v in other.to_dict().items() if k not in grown}
        return mine == theirs and self.cycles >= other.cycles and self.joint_updates >= other.joint_updates

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Recipe:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"recipe: unknown field(s) {unknown}")
        if "vlm_lora_targets" in d:  # a JSON list
            d = {**d, "vlm_lora_targets": tuple(d["vlm_lora_targets"])}
        return cls(**d)


def _paper() -> Recipe:
    return Recipe(name="paper", stage1_proprio=False, vlm_lora_rank=16, vlm_lora_alpha=16.0)


def _tiny() -> Recipe:
    return Recipe(
        name="tiny",
        train_vlm=True,
        stage1_updates=1_600,
        stage1_lr=3e-4,
        stage1_batch=32,
        stage1_demo_view=0.5,
        cycles=7,
        memory_updates=300,
        policy_updates=300,
        memory_lr=3e-4,
        gate_lr=1e-2,
        policy_lr=5e-5,
        joint_updates=2_400,
        joint_memory_lr=3e-4,
        joint_gate_lr=1e-2,
        joint_policy_lr=5e-5,
        sequence_batch=16,
        demo_offset=None,
        loss_frames=0,
    )


def _test() -> Recipe:
    return dataclasses.replace(
        _tiny(),
        name="test",
        stage1_updates=2,
        stage1_batch=4,
        cycles=1,
        memory_updates=1,
        policy_updates=1,
        joint_updates=2,
        sequence_batch=2,
        loss_frames=1,
        warmup=1,
    )


_VARIANTS = {"paper": _paper, "tiny": _tiny, "test": _test}


def names() -> tuple[str, ...]:
    return tuple(_VARIANTS)


def get_recipe(name: str, **overrides: Any) -> Recipe:
    try:
        recipe = _VARIANTS[name]()
    except KeyError:
        raise KeyError(f"unknown recipe {name!r}; expected one of {sorted(_VARIANTS)}") from None
    return dataclasses.replace(recipe, **overrides) if overrides else recipe


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["cycles=1", "demo_offset=none", "train_vlm=true"]`` -> typed field values."""
    hints = typing.get_type_hints(Recipe)
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in hints:
            raise ValueError(f"override {item!r}: expected FIELD=VALUE with FIELD one of {sorted(hints)}")
        hint = hints[key]
        optional = type(None) in typing.get_args(hint)
        base = next((a for a in typing.get_args(hint) if a is not type(None)), hint)
        if optional and text.lower() == "none":
            out[key] = None
        elif typing.get_origin(hint) is tuple:
            out[key] = tuple(t for t in text.split(",") if t)
        elif base is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"override {item!r}: expected true or false")
            out[key] = text.lower() in ("true", "1")
        else:
            try:
                out[key] = base(text)
            except ValueError:
                raise ValueError(f"override {item!r}: expected a {base.__name__}") from None
    return out
