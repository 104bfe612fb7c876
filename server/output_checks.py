"""The checks of what the model computed, before anything is kept: an Act's actions are finite, a
written state is finite and within the state range (``t2mem_sessions.spec.MAX_STATE_ABS``).

Validation keeps out the inputs known to break the arithmetic (a state past ±1e9, a restored
state past ±1e4); these checks catch whatever gets through. A refused result changes nothing: an
Act whose actions are not finite is not answered with them, writes nothing and leaves its step
uncommitted; a write whose result is refused is undone (``StateBatch.undo``) and its step left
uncommitted. Both are ``out_of_range`` errors (``OutOfRange``) naming the step and the way out.

Cost: actions are ``[B, horizon, action_dim]`` (a few thousand values per row), checked element
by element; a written state is checked by one ``aminmax`` pass per row (``StateBatch.magnitudes``).
"""

from __future__ import annotations

import torch

from t2mem_protos.errors import ErrorCode, T2MemError, protocol_error
from t2mem_sessions.spec import MAX_STATE_ABS


def non_finite_rows(actions: torch.Tensor) -> dict[int, tuple[int, int]]:
    """Rows of ``actions`` [B, horizon, action_dim] holding a NaN or an infinity: row -> (NaN count,
    infinity count). Empty for finite actions (one element-wise test, one host sync)."""
    finite = torch.isfinite(actions).flatten(1).all(dim=1)  # [B]
    if bool(finite.all()):
        return {}
    flat = actions.flatten(1)
    return {
        row: (int(torch.isnan(flat[row]).sum()), int(torch.isinf(flat[row]).sum()))
        for row in (~finite).nonzero().flatten().tolist()
    }


def actions_error(episode_id: str, step: int, counts: tuple[int, int], numel: int) -> T2MemError:
    """The Act of ``step`` computed non-finite actions (``counts``: NaN, infinities of ``numel``)."""
    nan, inf = counts
    return protocol_error(
        ErrorCode.OUT_OF_RANGE,
        f"actions: expected finite values, got {nan} NaN and {inf} infinite of {numel}; step {step} "
        f"was not run (the episode's next step is {step}): its state and this observation give no "
        "usable actions",
        field="actions",
        episode_id=episode_id,
        step=step,
        expected=step,
    )


def write_error(episode_id: str, step: int, call: str, magnitude: float) -> T2MemError:
    """The write of ``step`` (``call``: "observe" or "act") left the state range (its largest
    magnitude, NaN for a NaN); it was undone and the step left uncommitted."""
    way_out = "repeat it with write: false, " if call == "act" else "repeat it "
    return protocol_error(
        ErrorCode.OUT_OF_RANGE,
        f"state: the write of step {step} ({call}) gave values outside ±{MAX_STATE_ABS:g} (largest "
        f"magnitude {magnitude:.4g}); it did not land and step {step} is not committed (the episode's "
        f"next step is {step}): {way_out}with writes disabled (SetWrites) or reset the episode",
        field="state",
        episode_id=episode_id,
        step=step,
        expected=step,
        limit=MAX_STATE_ABS,
    )
