"""Which slow parameters each training stage updates (Appendix B, "Stage-specific parameter groups").

    memory  (phi)    the interface (token embeddings and its rank-r q/k/v adapters), the memory
                     Q/K/V projections, the fast-weight initialization W0 and the step-multiplier
                     parameters rho of every layer
    gates   (phi)    the channel-wise fusion gates alpha (their own learning rate)
    policy  (theta)  the complete action expert (all its layers and the final norm), the action
                     in/out and flow-time projections
    proprio (theta)  the proprioceptive projection (state -> proprio token)
    lora    (theta)  the VLM's LoRA adapters (``t2mem.lora``), when the model has them
    vlm              vision encoder, prompt embedding and base VLM weights: frozen in the paper's
                     recipe; trained only by a recipe with ``train_vlm`` (the tiny model, which
                     has nothing pretrained)

``phase_groups`` is the table of the paper (and of the trainer):

    Stage 1   lora + policy (+ proprio when ``recipe.stage1_proprio``; the paper's table leaves
              it out of Stage 1)                                     (+ vlm with train_vlm)
    Stage 2A  memory + gates
    Stage 2B  lora + policy + proprio                                (+ vlm with train_vlm)
    joint     every group above

Freezing is ``requires_grad``: a frozen parameter gets no gradient, and the fast state still
evolves through writes (writes are not parameters).
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn

from t2mem.train.recipe import JOINT, MEMORY_PHASE, POLICY_PHASE, STAGE1, Recipe

MEMORY, GATES, POLICY, PROPRIO, LORA, VLM = "memory", "gates", "policy", "proprio", "lora", "vlm"
GROUPS = (MEMORY, GATES, POLICY, PROPRIO, LORA, VLM)
_MEMORY_LEAVES = ("q_proj", "k_proj", "v_proj", "w1", "b1", "w2", "b2", "rho")
_POLICY_PREFIXES = ("expert.", "final_norm.", "action_in.", "action_out.", "time_mlp_")
LABELS = {
    LORA: "VLM LoRA",
    POLICY: "action expert + action in/out + time projections",
    PROPRIO: "proprioceptive projection",
    MEMORY: "interface + adapters, memory projections + init, step multipliers",
    GATES: "fusion gates",
    VLM: "vision encoder + base VLM",
}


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
    elif name.startswith("vlm.") and name.rsplit(".", 1)[-1] in ("lora_a", "lora_b"):
        return LORA
    elif name.startswith(("vision.", "embed.", "vlm.")):
        return VLM
    elif name.startswith(_POLICY_PREFIXES):
        return POLICY
    elif name.startswith("state_proj."):
        return PROPRIO
    raise KeyError(f"parameter {name!r} belongs to no training group")


def phase_groups(recipe: Recipe, phase: str) -> list[str]:
    """The groups ``phase`` (stage1 / memory = 2A / policy = 2B / joint) trains under ``recipe``.

    ``lora`` is listed whenever the phase trains the policy; a model without adapters simply
    has no parameter in it.
    """
    theta = [LORA, POLICY] + ([VLM] if recipe.train_vlm else [])
    table = {
        STAGE1: theta + ([PROPRIO] if recipe.stage1_proprio else []),
        MEMORY_PHASE: [MEMORY, GATES],
        POLICY_PHASE: theta + [PROPRIO],
        JOINT: [MEMORY, GATES, *theta, PROPRIO],
    }
    if phase not in table:
        raise KeyError(f"phase {phase!r}: expected one of {sorted(table)}")
    return table[phase]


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
