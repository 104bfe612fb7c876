"""Which slow parameters each training stage updates (Appendix B, "Stage-specific parameter groups").

    memory  (phi)    the interface (token embeddings and its rank-r q/k/v adapters), the memory
                     Q/K/V projections, the fast-weight initialization W0 and the step-multiplier
                     parameters rho of every layer
    gates   (phi)    the channel-wise fusion gates alpha (their own learning rate)
    policy  (theta)  the action expert (all its layers and the final norm), the action in/out and
                     flow-time projections, the proprioceptive projection, and, when the recipe
                     trains it, the vision encoder, prompt embedding and VLM ("vlm")
    vlm              vision encoder, prompt embedding and VLM layers: part of theta when trained,
                     frozen otherwise (there is no VLM LoRA in this model: at the reference size
                     one would freeze it; the tiny model has nothing pretrained, so it trains it)

Stage 1 and Stage 2B train ``policy`` (+ ``vlm``), Stage 2A trains ``memory`` + ``gates``, the
joint baseline trains all of them. Freezing is ``requires_grad``: a frozen parameter gets no
gradient, and the fast state still evolves through writes (writes are not parameters).
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn

MEMORY, GATES, POLICY, VLM = "memory", "gates", "policy", "vlm"
GROUPS = (MEMORY, GATES, POLICY, VLM)
_MEMORY_LEAVES = ("q_proj", "k_proj", "v_proj", "w1", "b1", "w2", "b2", "rho")


def group_of(name: str) -> str:
    """The training group of a ``T2MemPolicy`` parameter name."""
    if name.startswith("interface.memory."):
        leaf = name.split(".")[3]
        if leaf == "alpha":
            return GATES
        if leaf in _MEMORY_LEAVES:
            return MEMORY
    elif name.startswith(("interface.embeddings", "interface.adapters.")):
        return MEMORY
    elif name.startswith(("vision.", "embed.", "vlm.")):
        return VLM
    elif name.startswith(("expert.", "final_norm.", "action_in.", "action_out.", "time_mlp_", "state_proj.")):
        return POLICY
    raise KeyError(f"parameter {name!r} belongs to no training group")


def named(model: nn.Module, groups: Iterable[str]) -> list[tuple[str, nn.Parameter]]:
    """The (name, parameter) pairs of ``groups``, in the model's order."""
    wanted = set(groups)
    unknown = wanted - set(GROUPS)
    if unknown:
        raise KeyError(f"groups: unknown {sorted(unknown)}; expected a subset of {list(GROUPS)}")
    return [(n, p) for n, p in model.named_parameters() if group_of(n) in wanted]


def set_trainable(model: nn.Module, groups: Iterable[str]) -> list[str]:
    """Unfreeze exactly ``groups`` (everything else frozen); returns the trainable names."""
    wanted = set(groups)
    out = []
    for n, p in model.named_parameters():
        p.requires_grad_(group_of(n) in wanted)
        if p.requires_grad:
            out.append(n)
    return out
