"""Transformer building blocks: norms, RoPE, multi-query attention, GeGLU, low-rank adapters.

Layouts used throughout (B batch, S query tokens, T key tokens, H query heads, K kv heads,
D head dim, W width):

    hidden      [B,S,W]
    queries     [B,S,H,D]       (as projected; RoPE applied in this layout)
    keys/values [B,K,T,D]       (the KV-cache layout, ready for SDPA)
    masks       [B,S,T] bool    True = the query may attend to the key

Multi-query / grouped attention folds the G = H / K query heads of a kv head into the query
axis (``fold_mask`` / ``mq_attention``) so that one SDPA call serves all heads without
repeating keys or values. A denoised stream that attends to cached keys plus its own reads
them from one ``kv_buffer`` [B,K,C+S,D] whose cached part is written once and whose last S
slots ``with_stream`` overwrites in place at each call (no per-call copy of the cache).
Norms compute in FP32 and return the input dtype.

``LoRALinear`` is a bias-free linear map that can carry a low-rank adapter (the VLM's LoRA);
without one it is exactly ``nn.Linear`` with the same parameter name (``weight``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

# ---------------------------------------------------------------------------------------------
# Norms


def upcast(x: torch.Tensor) -> torch.Tensor:
    """x in at least FP32 (FP64 stays FP64, for tests)."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def rms_norm(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """x / sqrt(mean(x^2, -1) + eps), computed in (at least) FP32, returned in x's dtype. [..., W]."""
    xf = upcast(x)
    return (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + eps)).to(x.dtype)


class RMSNorm(nn.Module):
    """Gemma RMSNorm: rms_norm(x) * (1 + scale), scale zero-initialized."""

    def __init__(self, dim: int, eps: float = 1e-6, device=None, dtype=None):
        super().__init__()
        self.eps = eps
        self.scale = nn.Parameter(torch.zeros(dim, device=device, dtype=dtype))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return rms_norm(x, self.eps) * (1.0 + self.scale)

    def init_weights(self, generator: torch.Generator) -> None:
        nn.init.zeros_(self.scale)


class AdaRMSNorm(nn.Module):
    """Adaptive RMSNorm conditioned on flow time (pi0.5 action expert).

    With a condition c [B,C]: (scale, shift, gate) = Linear(c) split in three [B,1,W] each;
    y = rms_norm(x) * (1 + scale) + shift, and the caller forms the gated residual x + gate * f(y).
    The modulation is zero-initialized (scale = shift = gate = 0 at init: adaLN-Zero).
    Without a condition (interface tokens, which carry no flow time) the norm is the
    parameter-free rms_norm(x) and the residual is ungated (gate None).
    """

    def __init__(self, dim: int, cond_dim: int, eps: float = 1e-6, device=None, dtype=None):
        super().__init__()
        self.eps = eps
        self.modulation = nn.Linear(cond_dim, 3 * dim, device=device, dtype=dtype)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        y = rms_norm(x, self.eps)  # [B,S,W]
        if cond is None:
            return y, None
        scale, shift, gate = self.modulation(cond).unsqueeze(1).chunk(3, dim=-1)  # 3 x [B,1,W]
        return y * (1.0 + scale) + shift, gate

    def init_weights(self, generator: torch.Generator) -> None:
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)


def gated_residual(x: torch.Tensor, y: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
    """x + gate * y (or x + y without a gate). Shapes [B,S,W], gate [B,1,W]."""
    return x + y if gate is None else x + gate * y


# ---------------------------------------------------------------------------------------------
# Rotary position embeddings


def rope_angles(positions: torch.Tensor, dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin of position * base^(-2i/dim), i < dim/2. positions [...] -> two [..., dim/2] FP32."""
    inv = base ** (-torch.arange(0, dim, 2, device=positions.device, dtype=torch.float32) / dim)  # [dim/2]
    ang = positions.to(torch.float32).unsqueeze(-1) * inv  # [..., dim/2]
    return ang.cos(), ang.sin()


def rope_half_tables(positions: torch.Tensor, dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Tables for ``rope_half`` from positions [B,S]: cos = [c, c], sin = [-s, s], each [B,S,1,D] FP32."""
    c, s = rope_angles(positions, dim, base)  # [B,S,D/2]
    return torch.cat([c, c], -1).unsqueeze(-2), torch.cat([-s, s], -1).unsqueeze(-2)


def rope_half(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Half-split RoPE (Gemma): rotate the pairs (x[i], x[i + D/2]) by position * base^(-2i/D).

    out = x * [c, c] + [x2, x1] * [-s, s] = [x1 c - x2 s, x2 c + x1 s].
    Args: x [B,S,H,D]; cos, sin [B,S,1,D] from ``rope_half_tables``.
    Returns x's shape and dtype; computed in (at least) FP32.
    """
    xf = upcast(x)
    x1, x2 = xf.chunk(2, dim=-1)  # [B,S,H,D/2] each
    return (xf * cos + torch.cat([x2, x1], dim=-1) * sin).to(x.dtype)


def rope_interleaved(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Interleaved RoPE: rotate adjacent pairs (x[2i], x[2i+1]).

    Args: x [..., N, d]; cos, sin [N, d/2] (broadcast over leading dims). Returns x's shape/dtype.
    """
    xf = upcast(x)
    xe, xo = xf[..., 0::2], xf[..., 1::2]  # [..., N, d/2]
    out = torch.stack([xe * cos - xo * sin, xo * cos + xe * sin], dim=-1)  # [..., N, d/2, 2]
    return out.flatten(-2).to(x.dtype)


# ---------------------------------------------------------------------------------------------
# Attention


def fold_mask(mask: torch.Tensor, groups: int, dtype: torch.dtype) -> torch.Tensor:
    """[B,S,T] bool -> additive [B,1,S*G,T] in ``dtype`` (0 where allowed, -inf elsewhere): one
    row per (query, head in the kv group), query-major.

    Build once per forward and reuse at every layer: the mask does not depend on the layer, and
    an additive mask spares SDPA converting a bool mask at every call.
    """
    b, s, t = mask.shape
    folded = mask[:, None, :, None, :].expand(b, 1, s, groups, t).reshape(b, 1, s * groups, t)
    return torch.zeros(folded.shape, dtype=dtype, device=mask.device).masked_fill_(~folded, float("-inf"))


def mq_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, folded_mask: torch.Tensor
) -> torch.Tensor:
    """Multi-query (grouped) attention through one SDPA call.

    Args: q [B,S,H,D]; k, v [B,K,T,D] with H = K G; folded_mask [B,1,S*G,T] (``fold_mask``).
    Returns [B,S,H*D]. Scale 1/sqrt(D). Cost: 2 B H S T D multiply-adds.
    Every query row must see at least one key (a fully masked row gives NaN).
    """
    b, s, h, d = q.shape
    kv = k.shape[1]
    g = h // kv
    qf = q.reshape(b, s, kv, g, d).transpose(1, 2).reshape(b, kv, s * g, d)  # [B,K,S*G,D]
    o = F.scaled_dot_product_attention(qf, k, v, attn_mask=folded_mask)  # [B,K,S*G,D]
    return o.reshape(b, kv, s, g, d).transpose(1, 2).reshape(b, s, h * d)  # [B,S,H*D]


def kv_buffer(cached: Sequence[torch.Tensor], stream_len: int) -> torch.Tensor:
    """A KV buffer [B,K,C+S,D]: the cached tokens' keys (or values) [B,K,C_i,D] in order, C = sum
    C_i, then ``stream_len`` = S zeroed slots for a stream whose keys ``with_stream`` writes
    there. One copy of the cached part, made once; same dtype and device as the inputs."""
    first = cached[0]
    b, k, _, d = first.shape
    return torch.cat([*cached, first.new_zeros(b, k, stream_len, d)], dim=2)  # [B,K,C+S,D]


def with_stream(cache: torch.Tensor, stream: torch.Tensor, total: int) -> torch.Tensor:
    """Keys (or values) [B,K,total,D] over [cached tokens | stream tokens].

    Args: stream [B,K,S,D] (this call's stream keys); cache either [B,K,total-S,D] (the cached
    tokens alone) or a ``kv_buffer`` [B,K,total,D] whose last S slots belong to the stream.

    * A buffer, with autograd off (inference, a CUDA graph's capture): ``stream`` is written into
      the buffer's tail in place and the buffer itself is returned, so the cached part is never
      copied again (the same storage at every Euler step). The buffer must not be shared by two
      concurrent calls.
    * A buffer with autograd on (training), or an inference-mode buffer outside inference mode:
      cat(cache[:, :, :total-S], stream), a new tensor; the buffer is left untouched, so one
      context can serve several differentiable calls.
    * Cached tokens alone: cat(cache, stream), a new tensor.

    Every path gives the same values, laid out the same way (contiguous [B,K,total,D] when the
    cache is contiguous), so attention over either returns identical results.
    """
    s = stream.shape[2]
    t = cache.shape[2]
    if t == total - s:
        return torch.cat([cache, stream], dim=2)  # [B,K,total,D]
    if t != total:
        raise ValueError(
            f"kv cache: expected {total - s} cached positions or a {total}-position buffer, got {t}"
        )
    if torch.is_grad_enabled() or (cache.is_inference() and not torch.is_inference_mode_enabled()):
        return torch.cat([cache[:, :, : total - s], stream], dim=2)  # [B,K,total,D]
    cache[:, :, total - s :].copy_(stream)  # the stream's slots [B,K,S,D], in place
    return cache


class LowRank(nn.Module):
    """Low-rank adapter x -> up(down(x)): rank (in + out) parameters, no biases, zero at init."""

    def __init__(self, dim_in: int, dim_out: int, rank: int, device=None, dtype=None):
        super().__init__()
        self.down = nn.Linear(dim_in, rank, bias=False, device=device, dtype=dtype)
        self.up = nn.Linear(rank, dim_out, bias=False, device=device, dtype=dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.up(self.down(x))

    def init_weights(self, generator: torch.Generator) -> None:
        fan_in = self.down.in_features
        with torch.no_grad():
            self.down.weight.normal_(0.0, 1.0 / math.sqrt(fan_in), generator=generator)
        nn.init.zeros_(self.up.weight)


class LoRALinear(nn.Linear):
    """Bias-free linear map y = W x, plus (alpha / r) B A x once ``add_lora`` gave it a rank r.

    Parameters: ``weight`` [out,in] (the base, same name as ``nn.Linear``), ``lora_a`` [r,in]
    (N(0, 1/in) at init) and ``lora_b`` [out,r] (zero at init, so an added adapter starts as the
    identity change). Cost of the adapter: r (in + out) multiply-adds per token.
    """

    def __init__(self, dim_in: int, dim_out: int, device=None, dtype=None):
        super().__init__(dim_in, dim_out, bias=False, device=device, dtype=dtype)
        self.lora_a: nn.Parameter | None = None
        self.lora_b: nn.Parameter | None = None
        self.lora_scale = 0.0

    @property
    def lora_rank(self) -> int:
        return 0 if self.lora_a is None else self.lora_a.shape[0]

    def add_lora(self, rank: int, alpha: float, generator: torch.Generator | None = None) -> None:
        """Attach a rank-``rank`` adapter (A random, B zero) on the weight's device and dtype.
        On the meta device the adapter is shaped but not initialized."""
        if self.lora_a is not None:
            raise ValueError(f"lora: this map already has a rank-{self.lora_rank} adapter")
        if rank < 1:
            raise ValueError(f"lora rank: expected >= 1, got {rank}")
        kw = dict(device=self.weight.device, dtype=self.weight.dtype)
        self.lora_a = nn.Parameter(torch.empty(rank, self.in_features, **kw))
        self.lora_b = nn.Parameter(torch.zeros(self.out_features, rank, **kw))
        self.lora_scale = alpha / rank
        if self.weight.device.type != "meta":
            self.init_weights(generator or torch.Generator(device=self.weight.device).manual_seed(0))

    def init_weights(self, generator: torch.Generator) -> None:
        if self.lora_a is None:
            return
        with torch.no_grad():
            self.lora_a.normal_(0.0, 1.0 / math.sqrt(self.in_features), generator=generator)
            self.lora_b.zero_()

    @torch.no_grad()
    def merge_lora(self) -> None:
        """W <- W + (alpha / r) B A in FP32, then drop the adapter (a plain linear map again)."""
        if self.lora_a is None:
            return
        delta = (self.lora_b.float() @ self.lora_a.float()) * self.lora_scale  # [out,in]
        self.weight.copy_((self.weight.float() + delta).to(self.weight.dtype))
        self.lora_a = self.lora_b = None
        self.lora_scale = 0.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.linear(x, self.weight)
        if self.lora_a is None:
            return y
        return y + F.linear(F.linear(x, self.lora_a), self.lora_b) * self.lora_scale


class QKVAdapter(nn.Module):
    """Rank-r adapters on an expert layer's q, k and v (used for interface tokens only)."""

    def __init__(self, width: int, q_dim: int, kv_dim: int, rank: int, device=None, dtype=None):
        super().__init__()
        self.q = LowRank(width, q_dim, rank, device=device, dtype=dtype)
        self.k = LowRank(width, kv_dim, rank, device=device, dtype=dtype)
        self.v = LowRank(width, kv_dim, rank, device=device, dtype=dtype)


class Attention(nn.Module):
    """One expert's attention weights (no biases, Gemma): q W->H*D, k/v W->K*D, o H*D->W."""

    def __init__(self, width: int, num_heads: int, num_kv_heads: int, head_dim: int, device=None, dtype=None):
        super().__init__()
        self.num_heads, self.num_kv_heads, self.head_dim = num_heads, num_kv_heads, head_dim
        kw = dict(device=device, dtype=dtype)
        self.q = LoRALinear(width, num_heads * head_dim, **kw)
        self.k = LoRALinear(width, num_kv_heads * head_dim, **kw)
        self.v = LoRALinear(width, num_kv_heads * head_dim, **kw)
        self.o = LoRALinear(num_heads * head_dim, width, **kw)

    def qkv(
        self,
        h: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        adapter: QKVAdapter | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Projected, rotated q [B,S,H,D], k [B,K,S,D] and v [B,K,S,D] from normed h [B,S,W].

        ``adapter`` adds its low-rank deltas to the three projections (interface tokens).
        """
        b, s, _ = h.shape
        q, k, v = self.q(h), self.k(h), self.v(h)
        if adapter is not None:
            q, k, v = q + adapter.q(h), k + adapter.k(h), v + adapter.v(h)
        q = rope_half(q.view(b, s, self.num_heads, self.head_dim), cos, sin)  # [B,S,H,D]
        k = rope_half(k.view(b, s, self.num_kv_heads, self.head_dim), cos, sin).transpose(1, 2)  # [B,K,S,D]
        v = v.view(b, s, self.num_kv_heads, self.head_dim).transpose(1, 2)  # [B,K,S,D]
        return q, k, v

    def kv(self, h: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values only (a layer whose queries have no consumer): two [B,K,S,D]."""
        b, s, _ = h.shape
        k = rope_half(self.k(h).view(b, s, self.num_kv_heads, self.head_dim), cos, sin).transpose(1, 2)
        v = self.v(h).view(b, s, self.num_kv_heads, self.head_dim).transpose(1, 2)
        return k, v


class GeGLU(nn.Module):
    """Gemma feed-forward: down(gelu_tanh(gate(x)) * up(x)); gate and up fused in one matmul."""

    def __init__(self, width: int, hidden: int, device=None, dtype=None):
        super().__init__()
        self.gate_up = LoRALinear(width, 2 * hidden, device=device, dtype=dtype)  # [gate; up] rows
        self.down = LoRALinear(hidden, width, device=device, dtype=dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate, up = self.gate_up(x).chunk(2, dim=-1)  # [B,S,hidden] each
        return self.down(F.gelu(gate, approximate="tanh") * up)


class DecoderLayer(nn.Module):
    """One Gemma-shaped layer of one expert: pre-norm attention and pre-norm GeGLU.

    ``cond_dim`` None: plain Gemma RMSNorms (the VLM). Otherwise adaptive RMSNorms conditioned
    on flow time (the action expert); tokens passed without a condition get the parameter-free
    norm and an ungated residual (the interface tokens).
    The attention itself is done by the caller (joint attention spans both experts).
    """

    def __init__(
        self,
        width: int,
        mlp_dim: int,
        num_heads: int,
        num_kv_heads: int,
        head_dim: int,
        cond_dim: int | None,
        eps: float = 1e-6,
        device=None,
        dtype=None,
    ):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        self.attn = Attention(width, num_heads, num_kv_heads, head_dim, **kw)
        if cond_dim is None:
            self.pre_attn_norm: nn.Module = RMSNorm(width, eps, **kw)
            self.pre_ffw_norm: nn.Module = RMSNorm(width, eps, **kw)
        else:
            self.pre_attn_norm = AdaRMSNorm(width, cond_dim, eps, **kw)
            self.pre_ffw_norm = AdaRMSNorm(width, cond_dim, eps, **kw)
        self.adaptive = cond_dim is not None
        self.mlp = GeGLU(width, mlp_dim, **kw)

    def lora_maps(self) -> dict[str, LoRALinear]:
        """The layer's linear maps by LoRA target name (``t2mem.config.LORA_TARGETS``)."""
        a, m = self.attn, self.mlp
        return {"q": a.q, "k": a.k, "v": a.v, "o": a.o, "gate_up": m.gate_up, "down": m.down}

    def add_lora(self, rank: int, alpha: float, targets, generator: torch.Generator | None = None) -> None:
        """Attach rank-``rank`` adapters to the maps named in ``targets``."""
        maps = self.lora_maps()
        for t in targets:
            maps[t].add_lora(rank, alpha, generator)

    def _norm(self, norm: nn.Module, x: torch.Tensor, cond: torch.Tensor | None):
        return norm(x, cond) if self.adaptive else (norm(x), None)

    def attn_input(self, x: torch.Tensor, cond: torch.Tensor | None = None):
        """Normed attention input h [B,S,W] and the attention residual gate ([B,1,W] or None)."""
        return self._norm(self.pre_attn_norm, x, cond)

    def attn_residual(self, x: torch.Tensor, attn: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
        """x + gate * o(attn); attn [B,S,H*D] (``mq_attention`` output)."""
        return gated_residual(x, self.attn.o(attn), gate)

    def ffw_residual(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """x + gate * mlp(norm(x)). Cost: 3 S W mlp_dim multiply-adds."""
        h, gate = self._norm(self.pre_ffw_norm, x, cond)
        return gated_residual(x, self.mlp(h), gate)
