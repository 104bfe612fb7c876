"""Parameter accounting by group (built on the meta device: nothing is allocated).

Groups of the base pi0.5-shaped model: vision, VLM, action expert, action/time projections.
Groups added by T2Mem (the paper's Appendix A figures at the reference size):

    memory Q/K/V projections      3 x L x (W^2 + W)                       56,678,400
    fast-state init W0            L x Hm x (2 dm h + h + dm)               9,529,344
    interface q/k/v adapters      L x r x [(W + Hq D) + 2 (W + K D)]      1,622,016
    interface embeddings, gates,  N W + L W + L + (state_pad x n_p W + n_p W)   68,626
      step multipliers, proprio projection (a 32-dim padded state -> one 1024 token, biased)
    total added                                                          67,898,386
"""

from __future__ import annotations

from collections import OrderedDict

import torch

from t2mem.config import PolicyConfig

ADDED = (
    "memory Q/K/V projections",
    "fast-state init W0",
    "interface q/k/v adapters",
    "interface embeddings + gates + step multipliers + proprio projection",
)
BASE = ("vision (SigLIP-shaped)", "VLM (Gemma-shaped)", "action expert", "action/time projections")
LORA = "VLM LoRA adapters"  # training-time only: merged into the VLM for serving (t2mem.lora)


def group_of(name: str) -> str:
    """The accounting group of a parameter name of ``T2MemPolicy``."""
    if name.startswith("interface.memory."):
        leaf = name.split(".")[3]
        if leaf in ("q_proj", "k_proj", "v_proj"):
            return ADDED[0]
        if leaf in ("w1", "b1", "w2", "b2"):
            return ADDED[1]
        return ADDED[3]  # alpha, rho
    if name.startswith("interface.adapters."):
        return ADDED[2]
    if name.startswith(("interface.embeddings", "state_proj.")):
        return ADDED[3]
    if name.startswith("vlm.") and name.rsplit(".", 1)[-1] in ("lora_a", "lora_b"):
        return LORA
    if name.startswith("vision."):
        return BASE[0]
    if name.startswith(("vlm.", "embed.")):
        return BASE[1]
    if name.startswith(("expert.", "final_norm.")):
        return BASE[2]
    if name.startswith(("action_in.", "action_out.", "time_mlp_")):
        return BASE[3]
    raise KeyError(f"parameter {name!r} has no accounting group")


def count(model: torch.nn.Module) -> OrderedDict[str, int]:
    """Parameters per group (base groups, then added groups), from any model (meta is fine)."""
    out: OrderedDict[str, int] = OrderedDict((g, 0) for g in (*BASE, *ADDED, LORA))
    for name, p in model.named_parameters():
        out[group_of(name)] += p.numel()
    return out


def count_config(cfg: PolicyConfig) -> OrderedDict[str, int]:
    """``count`` of a config's model built on the meta device."""
    from t2mem.policy import T2MemPolicy

    return count(T2MemPolicy(cfg, device="meta"))


def format_table(cfg: PolicyConfig) -> str:
    groups = count_config(cfg)
    added = sum(groups[g] for g in ADDED)
    lora = groups.pop(LORA)
    total = sum(groups.values())
    width = max(len(g) for g in groups) + 2
    lines = [f"T2Mem parameters: config {cfg.name!r} (meta device)", ""]
    lines += [f"  {g:<{width}}{n:>16,}" for g, n in groups.items() if g in BASE]
    lines.append(f"  {'base total':<{width}}{total - added:>16,}")
    lines.append("")
    lines += [f"  {g:<{width}}{n:>16,}" for g, n in groups.items() if g in ADDED]
    lines.append(f"  {'added total':<{width}}{added:>16,}   ({added / 1e6:.2f}M)")
    lines.append("")
    lines.append(f"  {'total':<{width}}{total:>16,}   ({total / 1e9:.3f}B, FP32 {total * 4 / 2**30:.2f} GiB)")
    if lora:
        r = cfg.vlm_lora
        lines.append(f"  {LORA:<{width}}{lora:>16,}   (rank {r.rank}: {'/'.join(r.targets)})")
    m = cfg.memory
    state = cfg.depth * m.heads * (2 * m.head_dim * m.hidden + m.hidden + m.head_dim)
    lines.append("")
    lines.append(
        f"  image tokens: {cfg.vision.tokens_per_image} per camera x {len(cfg.cameras)} cameras"
        f" = {cfg.image_tokens}; prompt tokens {cfg.max_prompt_tokens}; prefix {cfg.prefix_len}"
    )
    lines.append(
        f"  suffix: {cfg.proprio_tokens} proprio + {cfg.horizon} action + {m.num_tokens} interface tokens"
    )
    lines.append(f"  fast state per episode: {state:,} FP32 scalars = {state * 4 / 2**20:.2f} MiB")
    return "\n".join(lines)
