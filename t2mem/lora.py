"""LoRA on the VLM: attach adapters to a policy, list them, merge them into the base weights.

A VLM layer's linear maps (``q``, ``k``, ``v``, ``o``, ``gate_up``, ``down``; see
``t2mem.config.LoRAConfig``) are ``t2mem.blocks.LoRALinear``: with an adapter of rank r the map
is ``W x + (alpha / r) B A x`` with ``A`` [r,in] random and ``B`` [out,r] zero at attach time,
so attaching changes no output. The adapters' parameters are named ``vlm.L.attn.q.lora_a`` /
``lora_b`` (``...mlp.gate_up.lora_a`` ...) beside the base ``weight``; the training groups
(``t2mem.train.groups``) put them in their own ``lora`` group while the base VLM stays frozen.

``merge(policy)`` folds every adapter into its base weight (FP32 arithmetic) and sets the
config's ``vlm_lora`` back to rank 0: the served model then runs the plain VLM.
"""

from __future__ import annotations

import dataclasses

import torch

from t2mem.blocks import LoRALinear
from t2mem.config import LoRAConfig
from t2mem.policy import T2MemPolicy


def is_lora_name(name: str) -> bool:
    """Whether a parameter name is a LoRA adapter's (``...lora_a`` / ``...lora_b``)."""
    return name.rsplit(".", 1)[-1] in ("lora_a", "lora_b")


def adapted_maps(policy: T2MemPolicy) -> dict[str, LoRALinear]:
    """The VLM maps that carry an adapter, by module name (``vlm.3.attn.q``)."""
    modules = dict(policy.vlm.named_modules(prefix="vlm"))
    return {n: m for n, m in modules.items() if isinstance(m, LoRALinear) and m.lora_rank}


def attach(policy: T2MemPolicy, lora: LoRAConfig, seed: int = 0) -> T2MemPolicy:
    """Give ``policy`` the VLM adapters of ``lora`` (in place; returns it). Outputs unchanged.

    Raises ``ValueError`` if the policy already has adapters of another shape; attaching the
    same config again is a no-op (a resumed run, or a checkpoint saved with them).
    """
    have = policy.cfg.vlm_lora
    if have.enabled:
        if (have.rank, tuple(have.targets)) == (lora.rank, tuple(lora.targets)) and have.alpha == lora.alpha:
            return policy
        raise ValueError(
            f"vlm_lora: the policy has rank {have.rank} on {list(have.targets)} (alpha {have.alpha}); "
            f"expected none or rank {lora.rank} on {list(lora.targets)} (alpha {lora.alpha})"
        )
    if not lora.enabled:
        return policy
    dev = policy.device
    gen = None if dev.type == "meta" else torch.Generator(device=dev).manual_seed(seed)
    for layer in policy.vlm:
        layer.add_lora(lora.rank, lora.alpha, lora.targets, gen)
    policy.cfg = dataclasses.replace(policy.cfg, vlm_lora=lora)
    return policy


@torch.no_grad()
def merge(policy: T2MemPolicy) -> T2MemPolicy:
    """Fold every adapter into its weight, W <- W + (alpha / r) B A (FP32), drop the adapters
    and set ``cfg.vlm_lora`` to rank 0 (in place; returns the policy). Cost: r in out per map."""
    for m in adapted_maps(policy).values():
        m.merge_lora()
    policy.cfg = dataclasses.replace(policy.cfg, vlm_lora=LoRAConfig())
    return policy


def count(policy: T2MemPolicy) -> int:
    """Adapter parameters of a policy: sum over adapted maps of r (in + out)."""
    return sum(p.numel() for n, p in policy.named_parameters() if is_lora_name(n))
