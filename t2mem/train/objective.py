"""The shared action objective of one batch (Appendix B, "Training: one alternating-phase update").

``Objective(policy)(steps, memory=...)``:

  1. fresh fast states W <- W0 for the B rows (differentiable copies: gradients reach W0), or,
     memory-free (Stage 1), W0 itself and no writes;
  2. traverse the steps in order; at each, read the memory and, for supervised rows, accumulate
     the masked flow-matching loss of the expert chunk (``T2MemPolicy.loss``);
  3. at scheduled writes, update the rows' states from the same observation (after the read);
  4. return the mean over rows of each row's mean loss over its supervised frames, weighted
     by each step's weight (``Step.weight``: the first chunk's ``first_chunk_weight``).

Backpropagating the result reaches the current reads and, through the state recurrence, every
earlier write (its K, V, the projections, rho and W0): backpropagation through the sequence.
It is an ``nn.Module`` so that ``DistributedDataParallel`` can wrap it (one forward per update).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from t2mem.memory import WriteStats
from t2mem.policy import T2MemPolicy
from t2mem.train.batches import StepInputs


class Objective(nn.Module):
    def __init__(self, policy: T2MemPolicy):
        super().__init__()
        self.policy = policy

    def forward(
        self, steps: Sequence[StepInputs], memory: bool = True
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Loss (scalar) and detached diagnostics of B sequences (or B single frames).

        ``memory`` False: the memory-free pass of Stage 1 (reads of W0, nothing written).
        Diagnostics: ``frames`` [B] supervised frames per row, ``beta`` / ``eta`` [L] the mean
        adaptive scale and step size of the writes per layer (NaN without writes).
        """
        p = self.policy
        b = steps[0].obs.batch
        states = p.new_state(b, differentiable=True) if memory else p.init_states()
        total = torch.zeros(b, device=p.device)
        frames = torch.zeros(b, device=p.device)
        layers = p.cfg.depth
        beta_sum = torch.zeros(layers, device=p.device)
        eta_sum = torch.zeros(layers, device=p.device)
        write_rows = torch.zeros((), device=p.device)
        for s in steps:
            write = _write_arg(s.write) if memory else False
            r = p.loss(s.obs, states, s.actions, s.valid, write=write, noise=s.noise, tau=s.tau)
            if r.loss is not None:
                total = total + r.loss * s.weight
                frames = frames + s.weight
            states = r.states
            if r.stats is not None:
                rows = s.write.to(torch.float32)
                beta_sum += _row_mean(r.stats, "beta", rows)
                eta_sum += _row_mean(r.stats, "eta", rows)
                write_rows += rows.sum()
        loss = (total / frames.clamp_min(1.0)).mean()
        n = write_rows.clamp_min(1.0)
        nan = torch.full((layers,), float("nan"), device=p.device)
        stats = {
            "frames": frames.detach(),
            "beta": beta_sum / n if write_rows > 0 else nan,
            "eta": eta_sum / n if write_rows > 0 else nan,
        }
        return loss, stats


def _write_arg(mask: torch.Tensor) -> bool | torch.Tensor:
    """A [B] write mask as ``T2MemPolicy.loss`` takes it (a plain bool when uniform)."""
    if bool(mask.all()):
        return True
    if not bool(mask.any()):
        return False
    return mask


def _row_mean(stats: list[WriteStats], field: str, rows: torch.Tensor) -> torch.Tensor:
    """Per layer: sum over writing rows of the head-mean of ``field`` ([B,H] per layer) -> [L]."""
    return torch.stack([(getattr(s, field).mean(-1) * rows).sum() for s in stats])
