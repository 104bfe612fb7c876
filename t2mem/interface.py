"""The observation-grounded memory interface: per-layer projections, reads, fusion and bindings.

At layer l, with interface state E [B,N,W] (N interface tokens, W expert width) and the
interface attention output U = o(Attn(q_if(E), K_VL, V_VL)) [B,N,W] (queries see only valid
VLM keys):

    Q = rope(rmsnorm_h(U Wq + bq))          [B,Hm,N,dm]  FP32, per-head RMSNorm (eps 1e-6)
    R = f_W(Q)                              [B,Hm,N,dm]  t2mem.memory.read
    U~ = U + tanh(alpha) * merge(R)         [B,N,W]      channel-wise gate, tanh(alpha) = 0.01 at init
    E' = E + U~ ;  E'' = E' + FFN(E')       the expert layer's FFN, ungated, no flow-time condition
    K = rope(rmsnorm_h(U Wk + bk)), V = rmsnorm_h(U Wv + bv)   the bindings of a later write

RoPE here is interleaved (pairs 2i, 2i+1), base 1e4, over the interface token positions
0..N-1 (not episode time). The RMSNorms have no learned scale (the paper's parameter count
has none). E'' is the interface state of layer l+1, whose keys and values the action tokens
attend to at l+1: the layer-l update is consumed by later layers only.

The memory of every layer also owns its learned fast-state initialization W0 (fields with a
leading dim 1, FP32 always) and its step-multiplier parameter rho (eta = 0.5 softplus(rho) ell).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from t2mem import memory
from t2mem.blocks import DecoderLayer, QKVAdapter, rms_norm, rope_angles, rope_interleaved, upcast
from t2mem.config import MemoryConfig
from t2mem.memory import FastState


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """[B,N,H*d] -> [B,H,N,d]."""
    b, n, w = x.shape
    return x.view(b, n, heads, w // heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """[B,H,N,d] -> [B,N,H*d]."""
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


class MemoryLayer(nn.Module):
    """One layer's memory: biased Q/K/V projections, fusion gate alpha, rho and W0."""

    def __init__(self, cfg: MemoryConfig, device=None, dtype=None):
        super().__init__()
        w = cfg.width
        self.cfg = cfg
        kw = dict(device=device, dtype=dtype)
        self.q_proj = nn.Linear(w, w, **kw)
        self.k_proj = nn.Linear(w, w, **kw)
        self.v_proj = nn.Linear(w, w, **kw)
        self.alpha = nn.Parameter(torch.empty(w, **kw))
        # rho and W0 stay FP32 whatever the weights' dtype (see T2MemPolicy.cast_weights).
        f32 = dict(device=device, dtype=torch.float32)
        self.rho = nn.Parameter(torch.empty((), **f32))
        self.w1 = nn.Parameter(torch.empty(1, cfg.heads, cfg.head_dim, cfg.hidden, **f32))
        self.b1 = nn.Parameter(torch.empty(1, cfg.heads, cfg.hidden, **f32))
        self.w2 = nn.Parameter(torch.empty(1, cfg.heads, cfg.hidden, cfg.head_dim, **f32))
        self.b2 = nn.Parameter(torch.empty(1, cfg.heads, cfg.head_dim, **f32))

    def init_weights(self, generator: torch.Generator) -> None:
        c = self.cfg
        with torch.no_grad():
            for proj in (self.q_proj, self.k_proj, self.v_proj):
                proj.weight.normal_(0.0, c.proj_std, generator=generator)
                proj.bias.zero_()
            self.alpha.fill_(math.atanh(c.gate_init))
            self.rho.fill_(c.rho_init)
            self.w1.normal_(0.0, c.init_std, generator=generator)
            self.w2.normal_(0.0, c.init_std, generator=generator)
            self.b1.zero_()
            self.b2.zero_()

    def init_state(self) -> FastState:
        """W0 (the parameters themselves, leading dim 1)."""
        return FastState(self.w1, self.b1, self.w2, self.b2)

    def _heads(self, proj: nn.Linear, u: torch.Tensor) -> torch.Tensor:
        """rmsnorm_h(u W + b) in FP32: [B,N,W] -> [B,Hm,N,dm]."""
        return rms_norm(split_heads(upcast(proj(u)), self.cfg.heads), self.cfg.norm_eps)

    def queries(self, u: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        """Read queries Q [B,Hm,N,dm] FP32 from U [B,N,W]. Cost: N W^2 multiply-adds."""
        return rope_interleaved(self._heads(self.q_proj, u), cos, sin)

    def bindings(
        self, u: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Write keys and values K, V [B,Hm,N,dm] FP32 from U [B,N,W]. Cost: 2 N W^2 multiply-adds."""
        return rope_interleaved(self._heads(self.k_proj, u), cos, sin), self._heads(self.v_proj, u)

    def fuse(self, u: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """U + tanh(alpha) * R; u [B,N,W], r [B,Hm,N,dm] (cast to u's dtype)."""
        return u + torch.tanh(self.alpha) * merge_heads(r).to(u.dtype)


class Interface(nn.Module):
    """Interface token embeddings, the q/k/v adapters and the memory of every layer."""

    def __init__(self, cfg: MemoryConfig, depth: int, q_dim: int, kv_dim: int, device=None, dtype=None):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        self.cfg = cfg
        self.embeddings = nn.Parameter(torch.empty(cfg.num_tokens, cfg.width, **kw))
        self.adapters = nn.ModuleList(
            QKVAdapter(cfg.width, q_dim, kv_dim, cfg.adapter_rank, **kw) for _ in range(depth)
        )
        self.memory = nn.ModuleList(MemoryLayer(cfg, **kw) for _ in range(depth))

    def init_weights(self, generator: torch.Generator) -> None:
        with torch.no_grad():
            self.embeddings.normal_(0.0, self.cfg.embed_std, generator=generator)

    def init_states(self) -> list[FastState]:
        """W0 of every layer (parameters, leading dim 1)."""
        return [m.init_state() for m in self.memory]

    def rope(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """cos, sin [N, dm/2] of the interface token positions 0..N-1."""
        pos = torch.arange(self.cfg.num_tokens, device=device)
        return rope_angles(pos, self.cfg.head_dim, self.cfg.rope_base)


def interface_update(
    layer: DecoderLayer,
    mem: MemoryLayer,
    state: FastState,
    e: torch.Tensor,
    u: torch.Tensor,
    rope: tuple[torch.Tensor, torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """From the interface attention output U to the next interface state, reading the memory.

    Args: e, u [B,N,W]; ``state`` this layer's fast state (batch B or 1); ``rope`` from
    ``Interface.rope``.
    Returns: (E_next [B,N,W], K [B,Hm,N,dm], V [B,Hm,N,dm]); K, V FP32 for the write.
    Reads precede writes: the read uses ``state`` as given; nothing is written here.
    """
    cos, sin = rope
    r = memory.read(state, mem.queries(u, cos, sin))  # [B,Hm,N,dm]
    e = e + mem.fuse(u, r)  # [B,N,W]
    e = layer.ffw_residual(e, None)
    k, v = mem.bindings(u, cos, sin)
    return e, k, v
