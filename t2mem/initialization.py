"""The random initialization rule shared by the policy and the profiling baselines.

Linear and conv weights N(0, 1/fan_in) with zero biases, embeddings N(0, 1/width), LayerNorms
(1, 0); then every submodule's own ``init_weights(generator)`` (zero modulations and adapter
up-projections, norm scales, positions, W0, gates, rho).
"""

from __future__ import annotations

import math

import torch
from torch import nn


@torch.no_grad()
def initialize_module(module: nn.Module, generator: torch.Generator) -> nn.Module:
    """Initialize ``module`` in place from ``generator`` (deterministic per device). Returns it."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d)):
            m.weight.normal_(0.0, 1.0 / math.sqrt(m.weight[0].numel()), generator=generator)
            if m.bias is not None:
                m.bias.zero_()
        elif isinstance(m, nn.Embedding):
            m.weight.normal_(0.0, 1.0 / math.sqrt(m.embedding_dim), generator=generator)
        elif isinstance(m, nn.LayerNorm):
            m.weight.fill_(1.0)
            m.bias.zero_()
    for m in module.modules():
        init_weights = getattr(m, "init_weights", None)
        if callable(init_weights):
            init_weights(generator)
    return module
