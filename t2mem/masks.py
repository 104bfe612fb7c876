"""Who may attend to whom: the attention rule of the paper, from token types.

Token types of one joint sequence ``[prefix | interface | proprio | actions]``:

    PREFIX     images and prompt (VLM weights)
    INTERFACE  the learned interface tokens (expert weights + adapters)
    PROPRIO    proprioceptive token(s) (expert weights)
    ACTION     the noisy action tokens (expert weights, flow-time conditioned)

Rules (query -> key), always restricted to valid keys:

    PREFIX    -> PREFIX                          bidirectional; never sees the suffix
    INTERFACE -> PREFIX                          only valid VLM keys (observation-grounded)
    PROPRIO, ACTION -> PREFIX, INTERFACE, PROPRIO, ACTION

The cached paths of the policy build their sub-blocks of this mask with ``block_mask`` and the
uncached reference path builds the whole matrix with it, so there is one definition.
"""

from __future__ import annotations

import torch

PREFIX, INTERFACE, PROPRIO, ACTION = 0, 1, 2, 3


def allowed(q_types: torch.Tensor, k_types: torch.Tensor) -> torch.Tensor:
    """[Sq] x [Tk] int -> [Sq,Tk] bool: may a query of type q attend to a key of type k."""
    q, k = q_types[:, None], k_types[None, :]
    stream = q >= PROPRIO  # proprio and action queries
    return (k == PREFIX) | (stream & (k != PREFIX))


def block_mask(q_types: torch.Tensor, k_types: torch.Tensor, k_valid: torch.Tensor) -> torch.Tensor:
    """The [B,Sq,Tk] bool mask of a block of queries over a block of keys.

    Args: q_types [Sq], k_types [Tk] (the same for every batch row); k_valid [B,Tk] bool.
    """
    return allowed(q_types, k_types).unsqueeze(0) & k_valid.unsqueeze(1)


def types(n: int, kind: int, device: torch.device | str | None = None) -> torch.Tensor:
    """[n] int64 filled with a token type."""
    return torch.full((n,), kind, dtype=torch.int64, device=device)
