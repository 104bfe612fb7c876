"""Policy configurations: frozen dataclasses with named variants.

Three variants share one structure (SigLIP-shaped ViT -> Gemma-shaped VLM, Gemma-shaped action
expert with joint attention at every layer, 16 interface tokens, one fast-weight memory per
layer) and differ only in sizes:

    reference  the paper's sizes (VLM 18 x 2048, expert 18 x 1024, So400m/14 at 224^2);
               for a GPU and for parameter accounting (build it on the meta device).
    small      the same structure scaled so one end-to-end act runs well under a second on
               2 CPU cores; for latency profiling on a CPU.
    tiny       tests, demos and CPU training on the MuJoCo memory tasks (2 cameras at 64^2 with
               16-pixel patches, proprio dim 5, action dim 5 = end-effector xyz, yaw, gripper).

``get_config(name, **overrides)`` returns a variant, optionally with top-level fields replaced.
``python -m t2mem.config NAME [--stage S] [--recipe R]`` prints the parameter table of a
variant and the trainable groups of each training stage (``t2mem.plan``; built on the meta
device, so the reference size allocates nothing). This module imports nothing from the model.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class VisionConfig:
    """SigLIP-shaped ViT: conv patch embedding, learned positions, pre-LN blocks, linear head."""

    image_size: int = 224
    patch_size: int = 14
    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass(frozen=True)
class TransformerConfig:
    """Gemma-shaped decoder stack (used bidirectionally): RMSNorm, MQA with RoPE, GeGLU."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256


@dataclass(frozen=True)
class MemoryConfig:
    """Observation-grounded interface and the per-layer fast-weight memory.

    The memory width ``heads * head_dim`` equals the action expert's width: the interface
    attention output U (expert width) is projected by biased width->width Q/K/V maps and split
    into ``heads`` heads of ``head_dim``; each head is an MLP head_dim -> hidden -> head_dim.
    """

    num_tokens: int = 16  # interface tokens
    heads: int = 16
    head_dim: int = 64
    hidden: int = 256
    adapter_rank: int = 16  # low-rank adapters on the expert's q/k/v for interface tokens
    gate_init: float = 0.01  # tanh(alpha) at init, per channel
    rho_init: float = math.log(math.e - 1.0)  # softplus(rho) = 1 at init; eta = 0.5 softplus(rho) ell
    init_std: float = 0.02  # W0 matrices; biases zero
    embed_std: float = 0.02  # interface token embeddings
    proj_std: float = 0.02  # Q/K/V projection matrices; biases zero
    rope_base: float = 1e4  # interleaved RoPE over interface token positions
    norm_eps: float = 1e-6  # parameter-free per-head RMSNorm on Q/K/V
    adaptive: bool = True  # False: the paper's beta = 1 control

    @property
    def width(self) -> int:
        return self.heads * self.head_dim


LORA_TARGETS = ("q", "k", "v", "o", "gate_up", "down")  # the VLM layer's linear maps
TIME_EMBEDDING_DTYPES = ("float32", "float64")
EULER_TAUS = ("exact", "float32_sum")  # t2mem.flow.EULER_TAUS (this module imports nothing of the model)


@dataclass(frozen=True)
class LoRAConfig:
    """Low-rank adapters on the VLM's linear maps: W x + (alpha / rank) B A x, B zero at init.

    ``rank`` 0 means no adapters. ``targets`` name linear maps of a VLM layer: attention
    ``q``, ``k``, ``v``, ``o`` and the GeGLU's fused ``gate_up`` and ``down``.
    """

    rank: int = 0
    alpha: float = 16.0
    targets: tuple[str, ...] = LORA_TARGETS

    def __post_init__(self) -> None:
        if self.rank < 0:
            raise ValueError(f"vlm_lora.rank: expected >= 0, got {self.rank}")
        unknown = sorted(set(self.targets) - set(LORA_TARGETS))
        if unknown or len(set(self.targets)) != len(self.targets):
            raise ValueError(
                f"vlm_lora.targets: expected distinct names from {list(LORA_TARGETS)}, got "
                f"{list(self.targets)}"
            )
        if self.rank and not self.targets:
            raise ValueError("vlm_lora.targets: expected at least one target when rank > 0")

    @property
    def enabled(self) -> bool:
        return self.rank > 0

    @property
    def scale(self) -> float:
        """alpha / rank (the factor on B A)."""
        return self.alpha / self.rank if self.rank else 0.0


@dataclass(frozen=True)
class PolicyConfig:
    name: str
    vision: VisionConfig
    vlm: TransformerConfig
    expert: TransformerConfig
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    cameras: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
    tokenizer: str = "bytes"  # "bytes" (built in) or "gemma" (the checkpoint's tokenizer.model)
    vocab_size: int = 257_152
    max_prompt_tokens: int = 48  # prompts are padded / truncated to this many tokens
    proprio_dim: int = 32  # the robot's state dim (<= state_pad_dim)
    action_dim: int = 32  # the robot's action dim (<= action_pad_dim); only these are supervised
    state_pad_dim: int = 32
    action_pad_dim: int = 32
    proprio_tokens: int = 1
    horizon: int = 64
    num_steps: int = 10  # Euler steps at inference, tau = 1 -> 0
    time_beta_alpha: float = 1.5  # training tau ~ Beta(alpha, 1) * 0.999 + 0.001
    time_min_period: float = 4e-3  # sincos flow-time embedding
    time_max_period: float = 4.0
    # Precision of the flow-time sin/cos (``t2mem.flow.time_embedding``): "float32", or "float64"
    # as openpi computes it (what a checkpoint imported from openpi was trained with).
    time_embedding_dtype: str = "float32"
    # The Euler steps' flow times (``t2mem.flow.euler_taus``): "exact" 1 - k / num_steps, or
    # "float32_sum" as openpi's sampler accumulates them.
    euler_taus: str = "exact"
    # openpi's discrete state input (pi0.5's ``discrete_state_input``): the normalized state,
    # discretized into 256 bins over [-1, 1], is written into the prompt
    # ("Task: ..., State: ...;\nAction: "); the proprio token still carries it to the expert.
    state_in_prompt: bool = False
    rope_base: float = 1e4  # RoPE of the joint attention (half-split, Gemma convention)
    norm_eps: float = 1e-6
    vlm_lora: LoRAConfig = field(default_factory=LoRAConfig)  # rank 0: none (merged or never added)

    def __post_init__(self) -> None:
        v, e, m = self.vlm, self.expert, self.memory

        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"PolicyConfig {self.name!r}: {what}")

        need(v.depth == e.depth, f"vlm.depth ({v.depth}) must equal expert.depth ({e.depth})")
        for f in ("num_heads", "num_kv_heads", "head_dim"):
            need(getattr(v, f) == getattr(e, f), f"vlm.{f} must equal expert.{f} (joint attention)")
        need(v.num_heads % v.num_kv_heads == 0, "num_heads must be a multiple of num_kv_heads")
        need(v.head_dim % 2 == 0, "head_dim must be even (RoPE)")
        need(m.width == e.width, f"memory.heads*head_dim ({m.width}) must equal expert.width ({e.width})")
        need(m.head_dim % 2 == 0, "memory.head_dim must be even (interleaved RoPE)")
        need(self.vision.image_size % self.vision.patch_size == 0, "image_size must be a multiple of patch")
        need(self.vision.width % self.vision.num_heads == 0, "vision.width must divide into heads")
        need(len(self.cameras) >= 1 and len(set(self.cameras)) == len(self.cameras), "cameras: unique names")
        need(0 < self.proprio_dim <= self.state_pad_dim, "need 0 < proprio_dim <= state_pad_dim")
        need(0 < self.action_dim <= self.action_pad_dim, "need 0 < action_dim <= action_pad_dim")
        need(self.max_prompt_tokens >= 1 and self.horizon >= 1 and self.num_steps >= 1, "sizes >= 1")
        need(self.proprio_tokens >= 1, "proprio_tokens >= 1")
        need(
            self.euler_taus in EULER_TAUS,
            f"euler_taus: expected one of {list(EULER_TAUS)}, got {self.euler_taus!r}",
        )
        need(
            self.time_embedding_dtype in TIME_EMBEDDING_DTYPES,
            f"time_embedding_dtype: expected one of {list(TIME_EMBEDDING_DTYPES)}, "
            f"got {self.time_embedding_dtype!r}",
        )

    # -- derived sizes

    @property
    def depth(self) -> int:
        return self.vlm.depth

    @property
    def image_tokens(self) -> int:
        """Prefix tokens from images: tokens per camera x cameras."""
        return self.vision.tokens_per_image * len(self.cameras)

    @property
    def prefix_len(self) -> int:
        return self.image_tokens + self.max_prompt_tokens

    @property
    def stream_len(self) -> int:
        """Suffix tokens that pass through each denoising step: proprio + actions."""
        return self.proprio_tokens + self.horizon

    # -- (de)serialization

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Strict inverse of ``to_dict``: unknown keys raise, missing keys take defaults."""
        return _from_dict(cls, data, "config")


def _from_dict(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; expected a subset of {sorted(names)}")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, hint = data[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint):
            value = _from_dict(hint, value, f"{where}.{f.name}")
        elif typing.get_origin(hint) is tuple:
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"{where}.{f.name}: expected a list, got {type(value).__name__}")
            value = tuple(value)
        elif hint is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        elif hint in (int, float, str, bool) and not isinstance(value, hint):
            raise ValueError(f"{where}.{f.name}: expected {hint.__name__}, got {value!r}")
        kwargs[f.name] = value
    return cls(**kwargs)


# ---------------------------------------------------------------------------------------------
# Named variants


def _reference() -> PolicyConfig:
    return PolicyConfig(
        name="reference",
        vision=VisionConfig(image_size=224, patch_size=14, width=1152, depth=27, mlp_dim=4304, num_heads=16),
        vlm=TransformerConfig(width=2048, depth=18, mlp_dim=16_384),
        expert=TransformerConfig(width=1024, depth=18, mlp_dim=4096),
        memory=MemoryConfig(num_tokens=16, heads=16, head_dim=64, hidden=256, adapter_rank=16),
        cameras=("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"),
        vocab_size=257_152,
        max_prompt_tokens=48,
        proprio_dim=32,
        action_dim=32,
    )


def _small() -> PolicyConfig:
    return PolicyConfig(
        name="small",
        vision=VisionConfig(image_size=112, patch_size=14, width=384, depth=6, mlp_dim=1536, num_heads=6),
        vlm=TransformerConfig(width=512, depth=8, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=64),
        expert=TransformerConfig(width=256, depth=8, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=64),
        memory=MemoryConfig(num_tokens=16, heads=4, head_dim=64, hidden=256, adapter_rank=16),
        cameras=("front", "wrist"),
        vocab_size=259,
        max_prompt_tokens=48,
        proprio_dim=5,
        action_dim=5,
    )


def _tiny() -> PolicyConfig:
    return PolicyConfig(
        name="tiny",
        vision=VisionConfig(image_size=64, patch_size=16, width=128, depth=2, mlp_dim=256, num_heads=4),
        vlm=TransformerConfig(width=128, depth=4, mlp_dim=512, num_heads=4, num_kv_heads=1, head_dim=32),
        expert=TransformerConfig(width=128, depth=4, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32),
        memory=MemoryConfig(num_tokens=16, heads=4, head_dim=32, hidden=128, adapter_rank=4),
        cameras=("front", "wrist"),
        vocab_size=259,
        max_prompt_tokens=48,
        proprio_dim=5,
        action_dim=5,
    )


_VARIANTS = {"reference": _reference, "small": _small, "tiny": _tiny}


def names() -> tuple[str, ...]:
    return tuple(_VARIANTS)


def with_overrides(cfg: PolicyConfig, overrides: dict[str, Any]) -> PolicyConfig:
    """``cfg`` with fields replaced: ``{"horizon": 32}`` (top level) or ``{"vision.patch_size": 8}``
    (a field of a sub-config); each value is checked as ``from_dict`` checks it."""
    data = cfg.to_dict()
    for key, value in overrides.items():
        *path, name = key.split(".")
        node = data
        for part in path:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"{key}: {part!r} is not a sub-config of the model config")
            node = node[part]
        if name not in node:
            raise ValueError(f"{key}: unknown field; expected one of {sorted(node)}")
        node[name] = value
    return PolicyConfig.from_dict(data)


def get_config(name: str, **overrides: Any) -> PolicyConfig:
    """A named variant; ``overrides`` replace top-level fields (``get_config("tiny", horizon=32)``)."""
    try:
        cfg = _VARIANTS[name]()
    except KeyError:
        raise KeyError(f"unknown config {name!r}; expected one of {sorted(_VARIANTS)}") from None
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
