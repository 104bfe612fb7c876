"""The memory-free pi0.5 path of a ``T2MemPolicy``: the same weights without the interface.

``encode_prefix`` (ViT + VLM KV cache) is the policy's own; the Euler loop is the policy's own
``sample`` over a ``DenoiseContext`` whose keys are the prefix's alone: no interface tokens, no
memory reads, no write. The stream (proprio + action tokens) sees the valid prefix and itself,
with positions right after the valid prefix. This is the backbone that FrameSamp+Modul modulates
and MemER's low-level policy, and the reference its memory costs are measured against.
"""

from __future__ import annotations

import torch

from t2mem import masks
from t2mem.blocks import fold_mask, rope_half_tables
from t2mem.observation import Observation
from t2mem.policy import DenoiseContext, PrefixCache, T2MemPolicy


def stream_types(policy: T2MemPolicy, device: torch.device) -> torch.Tensor:
    """Token types [S] of the denoised stream: proprio token(s), then the action tokens."""
    c = policy.cfg
    return torch.cat(
        [masks.types(c.proprio_tokens, masks.PROPRIO, device), masks.types(c.horizon, masks.ACTION, device)]
    )


def backbone_context(policy: T2MemPolicy, prefix: PrefixCache, state: torch.Tensor) -> DenoiseContext:
    """What every Euler step of the memory-free policy reuses.

    Args: the observation's ``prefix`` cache (per layer [B,K,P,D]), its padded state
    [B,state_pad_dim]. Returns a context with keys [B,K,P,D] (prefix only), the folded stream
    mask [B,1,S*G,P+S] and RoPE tables [B,S,1,D] for positions length .. length + S - 1.
    """
    c = policy.cfg
    dev = prefix.valid.device
    b, p = prefix.valid.shape
    s = c.stream_len
    q_types = stream_types(policy, dev)
    k_types = torch.cat([masks.types(p, masks.PREFIX, dev), q_types])
    k_valid = torch.cat([prefix.valid, prefix.valid.new_ones(b, s)], dim=1)  # [B,P+S]
    groups = c.vlm.num_heads // c.vlm.num_kv_heads
    mask = fold_mask(masks.block_mask(q_types, k_types, k_valid), groups, policy.dtype)
    positions = prefix.length[:, None] + torch.arange(s, device=dev)  # [B,S]
    cos, sin = rope_half_tables(positions, c.vlm.head_dim, c.rope_base)
    return DenoiseContext(list(prefix.k), list(prefix.v), mask, cos, sin, policy.proprio_tokens(state))


@torch.no_grad()
def backbone_act(policy: T2MemPolicy, obs: Observation, noise: torch.Tensor) -> torch.Tensor:
    """Normalized action chunk [B,H,action_pad_dim] of the memory-free policy from noise [B,H,A]."""
    prefix = policy.encode_prefix(obs)
    return policy.sample(backbone_context(policy, prefix, obs.state), noise)
