"""FrameSamp+Modul: a frame-sampling memory read by memory cross-attention in the action expert.

Memory (FrameSamp): each observation contributes ``tokens_per_frame`` tokens, its first camera's
image tokens (the ViT output at the VLM width, taken from the policy's own prefix pass)
average-pooled to a 4 x 4 grid; a ``FrameBank`` keeps them for the episode and every call reads
``frames`` of them sampled uniformly over the history: M [B, frames * tokens_per_frame, Wv].

Integration (Modul): in every action-expert layer, after the joint attention,

    h, gate = AdaRMSNorm_ffw(x, c)                    the backbone's flow-time-conditioned norm
    scale, shift = Mod(o(Attn(q(h_a), K_M, V_M)))     memory cross-attention from the action rows
    h_a <- h_a * (1 + scale) + shift                  modulated pre-FFN norm of the action tokens
    x <- x + gate * FFN(h)

with q: W -> H*D, K_M = k(RMSNorm(M)), V_M = v(RMSNorm(M)): Wv -> 1*D (one KV head), o: H*D -> W,
Mod: W -> 2W (zero-initialized, so the block is the identity at initialization). The memory's
keys and values do not depend on the action tokens: they are computed once per observation
(``memory_kv``) and reused by the 10 Euler steps; the queries, attention, output and modulation
run at every step. Everything else is the policy's backbone (``t2mem.baselines.backbone``).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

from t2mem import flow
from t2mem.baselines.backbone import backbone_context
from t2mem.baselines.scaling import ModulConfig
from t2mem.blocks import RMSNorm, fold_mask, gated_residual, mq_attention, upcast
from t2mem.observation import Observation
from t2mem.policy import DenoiseContext, PrefixCache, T2MemPolicy

MemoryKV = list[tuple[torch.Tensor, torch.Tensor]]  # per layer (k, v), each [B,1,T,D]


class MemoryModulation(nn.Module):
    """One expert layer's memory cross-attention producing the pre-FFN norm's scale and shift."""

    def __init__(self, cfg: ModulConfig, eps: float = 1e-6, device=None, dtype=None):
        super().__init__()
        kw = dict(device=device, dtype=dtype)
        self.heads, self.kv_heads, self.head_dim = cfg.heads, cfg.kv_heads, cfg.head_dim
        self.memory_norm = RMSNorm(cfg.memory_width, eps, **kw)
        self.q = nn.Linear(cfg.width, cfg.heads * cfg.head_dim, bias=False, **kw)
        self.k = nn.Linear(cfg.memory_width, cfg.kv_heads * cfg.head_dim, bias=False, **kw)
        self.v = nn.Linear(cfg.memory_width, cfg.kv_heads * cfg.head_dim, bias=False, **kw)
        self.o = nn.Linear(cfg.heads * cfg.head_dim, cfg.width, bias=False, **kw)
        self.modulation = nn.Linear(cfg.width, 2 * cfg.width, **kw)

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of the memory tokens M [B,T,Wv]: two [B,K,T,D]. Cost: 2 T Wv K D MACs."""
        b, t, _ = memory.shape
        m = self.memory_norm(memory)
        k = self.k(m).view(b, t, self.kv_heads, self.head_dim).transpose(1, 2)
        v = self.v(m).view(b, t, self.kv_heads, self.head_dim).transpose(1, 2)
        return k, v

    def forward(
        self, h: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(scale, shift) [B,S,W] each for normed action tokens h [B,S,W] over the memory (k, v).

        ``mask``: the folded all-visible mask [B,1,S*G,T]. Cost: S W H D (q) + 2 S T H D
        (attention) + S H D W (o) + 2 S W^2 (modulation) MACs.
        """
        b, s, _ = h.shape
        q = self.q(h).view(b, s, self.heads, self.head_dim)
        return self.modulation(self.o(mq_attention(q, k, v, mask))).chunk(2, dim=-1)

    def init_weights(self, generator: torch.Generator) -> None:
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)


class FrameSampModul(nn.Module):
    """The Modul blocks of every expert layer and the FrameSamp pooling of a frame's tokens."""

    def __init__(self, cfg: ModulConfig, eps: float = 1e-6, device=None, dtype=None):
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList(MemoryModulation(cfg, eps, device, dtype) for _ in range(cfg.depth))

    def frame_tokens(self, image_tokens: torch.Tensor) -> torch.Tensor:
        """One camera's image tokens [B,P,Wv] (a g x g grid) -> the frame's memory tokens [B,n,Wv]."""
        b, p, w = image_tokens.shape
        g = int(round(p**0.5))
        grid = image_tokens.transpose(1, 2).reshape(b, w, g, g)
        pooled = F.adaptive_avg_pool2d(grid, self.cfg.pool_grid)  # [B,Wv,4,4]
        return pooled.flatten(2).transpose(1, 2)

    def memory_kv(self, memory: torch.Tensor) -> MemoryKV:
        """Per-layer keys and values of the memory M [B,T,Wv] (once per observation)."""
        return [layer.memory_kv(memory) for layer in self.layers]

    def memory_mask(self, memory: torch.Tensor, queries: int) -> torch.Tensor:
        """The folded mask [B,1,S*G,T] of ``queries`` action tokens seeing every memory token."""
        b, t, _ = memory.shape
        visible = torch.ones(b, queries, t, dtype=torch.bool, device=memory.device)
        return fold_mask(visible, self.cfg.heads // self.cfg.kv_heads, memory.dtype)

    def velocity(
        self,
        policy: T2MemPolicy,
        ctx: DenoiseContext,
        kv: MemoryKV,
        mem_mask: torch.Tensor,
        x_t: torch.Tensor,
        tau: torch.Tensor,
    ) -> torch.Tensor:
        """The backbone's velocity [B,H,A] (``T2MemPolicy.velocity`` without interface keys) with
        the memory modulating the pre-FFN norm of the action tokens at every expert layer."""
        n_p = policy.cfg.proprio_tokens
        cond = policy.time_condition(tau)  # [B,W]
        x = torch.cat([ctx.proprio, policy.action_in(x_t.to(policy.dtype))], dim=1)  # [B,S,W]
        for l, (layer, mod) in enumerate(zip(policy.expert, self.layers)):
            h, gate = layer.attn_input(x, cond)
            q, k, v = layer.attn.qkv(h, ctx.cos, ctx.sin)
            keys = torch.cat([ctx.k[l], k], dim=2)  # [B,K,P+S,D]
            values = torch.cat([ctx.v[l], v], dim=2)
            x = layer.attn_residual(x, mq_attention(q, keys, values, ctx.mask), gate)
            h, gate = layer.pre_ffw_norm(x, cond)  # [B,S,W]
            scale, shift = mod(h[:, n_p:], *kv[l], mem_mask)  # [B,H,W] each
            h = torch.cat([h[:, :n_p], h[:, n_p:] * (1.0 + scale) + shift], dim=1)
            x = gated_residual(x, layer.mlp(h), gate)
        h, _ = policy.final_norm(x[:, n_p:], cond)
        return upcast(policy.action_out(h))


class FrameBank:
    """The episode's memory frames: ``add`` one frame's tokens [B,n,Wv] per observation, ``sample``
    ``frames`` of them uniformly over the history -> [B, frames * n, Wv] (all of them while fewer)."""

    def __init__(self, frames: int):
        self.frames = frames
        self.history: list[torch.Tensor] = []

    def add(self, tokens: torch.Tensor) -> None:
        self.history.append(tokens)

    def sample(self) -> torch.Tensor:
        n = len(self.history)
        if n == 0:
            raise ValueError("FrameBank.sample: no frames yet")
        if n <= self.frames:
            picked = self.history
        else:
            step = (n - 1) / (self.frames - 1) if self.frames > 1 else 0.0
            picked = [self.history[round(i * step)] for i in range(self.frames)]
        return torch.cat(picked, dim=1)


@contextmanager
def captured_image_tokens(policy: T2MemPolicy) -> Iterator[list[torch.Tensor]]:
    """Collect the ViT's outputs [B*C,P,Wv] of the policy's prefix passes inside the block."""
    seen: list[torch.Tensor] = []
    handle = policy.vision.register_forward_hook(lambda _m, _i, out: seen.append(out))
    try:
        yield seen
    finally:
        handle.remove()


@torch.no_grad()
def framesamp_act(
    policy: T2MemPolicy, modul: FrameSampModul, bank: FrameBank, obs: Observation, noise: torch.Tensor
) -> torch.Tensor:
    """One FrameSamp+Modul call: prefix (the policy's), the frame into the bank, the memory's
    keys and values, 10 modulated Euler steps. Returns actions [B,H,action_pad_dim]."""
    prefix, tokens = encode_with_frame(policy, modul, obs)
    bank.add(tokens)
    memory = bank.sample()  # [B,T,Wv]
    kv = modul.memory_kv(memory)
    mem_mask = modul.memory_mask(memory, policy.cfg.horizon)
    ctx = backbone_context(policy, prefix, obs.state)
    return flow.euler_sample(
        lambda x, tau: modul.velocity(policy, ctx, kv, mem_mask, x, tau), noise, policy.cfg.num_steps
    )


def encode_with_frame(
    policy: T2MemPolicy, modul: FrameSampModul, obs: Observation
) -> tuple[PrefixCache, torch.Tensor]:
    """The policy's prefix cache and the observation's frame tokens [B,n,Wv] (first camera)."""
    with captured_image_tokens(policy) as seen:
        prefix = policy.encode_prefix(obs)
    b, cams = obs.image_mask.shape
    per_camera = seen[0].reshape(b, cams, *seen[0].shape[1:])  # [B,C,P,Wv]
    return prefix, modul.frame_tokens(per_camera[:, 0])
