"""Shapes of the two baselines of the latency comparison, at the policy's scale.

At ``reference`` the baselines have the paper's sizes (Appendix E):

    FrameSamp+Modul  the pi0.5 backbone + a 512-token memory (32 uniformly sampled frames x 16
                     tokens) read by a cross-attention in every action-expert layer (4 heads,
                     1 KV head, head dim 256, width 1024 = the expert's width) whose output gives
                     the scale and shift of the RMSNorm before the FFN.
    MemER            a Qwen3-VL-4B-shaped high-level model (vision encoder: 24 blocks, width 1024,
                     MLP 4096, 16 heads, patch 16, 2x2 merge into the decoder width; decoder: 36
                     layers, width 2560, 32 heads, 8 KV heads, head dim 128, SwiGLU 9728, tied
                     vocabulary 151,936; rank-16 LoRA) over 8 recent images + 8 keyframes,
                     generating 64 tokens greedily; then the pi0.5 low-level policy.

``scaled_baselines(cfg)`` scales both the way the policy's variant scales pi0.5: every size of a
baseline is multiplied by the ratio (variant / reference) of its counterpart in the policy,
rounded to an integer (at least 1):

    counterpart in the policy         baseline sizes it scales
    VLM width                         MemER decoder width, its vocabulary (so the LM head keeps
                                      its cost relative to a decoder layer)
    VLM depth / MLP / heads /         MemER decoder depth / MLP / query heads / KV heads /
      KV heads / head dim               head dim
    ViT width / depth / MLP / heads   MemER vision width (rounded to a multiple of its heads) /
                                      depth / MLP / heads
    expert heads                      Modul cross-attention heads (width = expert width,
                                      head dim = width / heads, 1 KV head, as at reference)
    interface adapter rank            MemER LoRA rank

Counts that are not widths stay as in the paper at every scale: 32 frames x 16 tokens, 8 + 8
images, 64 generated tokens, the prompt budget of the policy. MemER's images are the policy's
camera images resized to the nearest multiple of patch x merge (32), as Qwen's image processor
rounds sizes: 224 -> 224 (49 tokens per image), 112 -> 128 (16), 64 -> 64 (4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from t2mem.config import PolicyConfig, get_config


@dataclass(frozen=True)
class ModulConfig:
    """FrameSamp memory + Modul integration (one cross-attention per action-expert layer)."""

    frames: int = 32  # uniformly sampled earlier frames
    tokens_per_frame: int = 16  # a 4 x 4 pooled grid of one camera's image tokens
    heads: int = 4
    kv_heads: int = 1
    head_dim: int = 256
    width: int = 1024  # the action expert's width (queries and the modulated norm)
    memory_width: int = 2048  # the memory tokens' width (the VLM's: image tokens after the ViT head)
    depth: int = 18  # one cross-attention per expert layer

    @property
    def memory_tokens(self) -> int:
        return self.frames * self.tokens_per_frame

    @property
    def pool_grid(self) -> int:
        """Side of the pooled token grid of a frame (4 for 16 tokens)."""
        side = math.isqrt(self.tokens_per_frame)
        if side * side != self.tokens_per_frame:
            raise ValueError(f"tokens_per_frame: expected a square, got {self.tokens_per_frame}")
        return side


@dataclass(frozen=True)
class QwenVisionConfig:
    """Qwen3-VL-shaped vision encoder: patch embedding of 2 x p x p x 3 (a still image repeated in
    time), pre-LN blocks, then a 2 x 2 patch merger (LayerNorm, 4W -> 4W, GELU, 4W -> out)."""

    image_size: int = 224
    patch_size: int = 16
    temporal_patch: int = 2
    merge: int = 2
    width: int = 1024
    depth: int = 24
    mlp_dim: int = 4096
    num_heads: int = 16

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def patches_per_image(self) -> int:
        return self.grid**2

    @property
    def tokens_per_image(self) -> int:
        """Decoder tokens per image after the merge."""
        return (self.grid // self.merge) ** 2


@dataclass(frozen=True)
class QwenDecoderConfig:
    """Qwen3-shaped causal decoder: RMSNorm, GQA with per-head q/k RMSNorm and RoPE, SwiGLU."""

    width: int = 2560
    depth: int = 36
    num_heads: int = 32
    num_kv_heads: int = 8
    head_dim: int = 128
    mlp_dim: int = 9728
    vocab_size: int = 151_936
    rope_base: float = 5e6


@dataclass(frozen=True)
class MemERConfig:
    vision: QwenVisionConfig
    decoder: QwenDecoderConfig
    recent_images: int = 8
    keyframes: int = 8
    new_tokens: int = 64  # generated greedily (no early stop: the paper's generation budget)
    prompt_tokens: int = 48  # instruction tokens after the images
    lora_rank: int = 16

    @property
    def images(self) -> int:
        return self.recent_images + self.keyframes

    @property
    def prompt_len(self) -> int:
        """Prefill length: image tokens then instruction tokens."""
        return self.images * self.vision.tokens_per_image + self.prompt_tokens

    @property
    def max_len(self) -> int:
        """KV-cache length: the prefill and every generated token but the last."""
        return self.prompt_len + self.new_tokens - 1


def _scale(value: int, ratio: float, multiple: int = 1) -> int:
    """round(value * ratio) to a multiple of ``multiple``, at least ``multiple``."""
    return max(multiple, round(value * ratio / multiple) * multiple)


def qwen_image_size(size: int, factor: int) -> int:
    """``size`` rounded to the nearest multiple of ``factor`` (halves round up), at least ``factor``."""
    return max(factor, math.floor(size / factor + 0.5) * factor)


def scaled_baselines(cfg: PolicyConfig) -> tuple[ModulConfig, MemERConfig]:
    """The baselines' shapes at the scale of ``cfg`` (the paper's at ``reference``; module docstring)."""
    ref = get_config("reference")
    v, rv = cfg.vlm, ref.vlm
    vis, rvis = cfg.vision, ref.vision
    e, er = cfg.expert, ref.expert

    heads = _scale(4, e.num_heads / er.num_heads)
    if e.width % heads:
        raise ValueError(f"expert.width ({e.width}) must divide into {heads} cross-attention heads")
    modul = ModulConfig(
        heads=heads,
        kv_heads=1,
        head_dim=e.width // heads,
        width=e.width,
        memory_width=v.width,
        depth=e.depth,
    )

    q_vis = QwenVisionConfig()
    vis_heads = _scale(q_vis.num_heads, vis.num_heads / rvis.num_heads)
    factor = q_vis.patch_size * q_vis.merge
    vision = QwenVisionConfig(
        image_size=qwen_image_size(vis.image_size, factor),
        width=_scale(q_vis.width, vis.width / rvis.width, vis_heads),
        depth=_scale(q_vis.depth, vis.depth / rvis.depth),
        mlp_dim=_scale(q_vis.mlp_dim, vis.mlp_dim / rvis.mlp_dim),
        num_heads=vis_heads,
    )
    q_dec = QwenDecoderConfig()
    q_heads = _scale(q_dec.num_heads, v.num_heads / rv.num_heads)
    kv_heads = _scale(q_dec.num_kv_heads, v.num_kv_heads / rv.num_kv_heads)
    if q_heads % kv_heads:
        raise ValueError(f"MemER decoder: {q_heads} query heads do not group into {kv_heads} KV heads")
    decoder = QwenDecoderConfig(
        width=_scale(q_dec.width, v.width / rv.width),
        depth=_scale(q_dec.depth, v.depth / rv.depth),
        num_heads=q_heads,
        num_kv_heads=kv_heads,
        head_dim=_scale(q_dec.head_dim, v.head_dim / rv.head_dim, 2),
        mlp_dim=_scale(q_dec.mlp_dim, v.mlp_dim / rv.mlp_dim),
        vocab_size=_scale(q_dec.vocab_size, v.width / rv.width),
    )
    memer = MemERConfig(
        vision=vision,
        decoder=decoder,
        prompt_tokens=cfg.max_prompt_tokens,
        lora_rank=_scale(16, cfg.memory.adapter_rank / ref.memory.adapter_rank),
    )
    return modul, memer
