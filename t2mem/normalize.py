"""State / action normalization from ``norm_stats.json``.

Format (lists have the robot's proprio_dim / action_dim entries, not the padded sizes)::

    {"mode": "mean_std",                              # or "quantile"
     "state":   {"mean": [...], "std": [...], "q01": [...], "q99": [...]},
     "actions": {"mean": [...], "std": [...], "q01": [...], "q99": [...]}}

mean_std:  x_n = (x - mean) / (std + 1e-6)
quantile:  x_n = 2 (x - q01) / (q99 - q01 + 1e-6) - 1     (q01 / q99 required; pi0.5's choice)

Only the keys the mode needs are required. Every value is finite and at most ``MAX_ABS`` in
magnitude; the mode's spread must be one: ``std > 0`` (mean_std), ``q01 <= q99`` (quantile).
The policy normalizes the state before padding it to ``state_pad_dim`` and un-normalizes the
first ``action_dim`` action channels it predicts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

EPS = 1e-6
MODES = ("mean_std", "quantile")
MAX_ABS = 1e9  # the largest magnitude of a statistic (robot units)


class NormStatsError(ValueError):
    """A norm-stats document that does not have the expected fields, sizes or values."""


def _check_values(where: str, values: tuple[float, ...]) -> None:
    """Every value finite and at most MAX_ABS in magnitude (so that un-normalizing stays finite)."""
    for i, x in enumerate(values):
        if not (math.isfinite(x) and abs(x) <= MAX_ABS):
            raise NormStatsError(f"{where}[{i}]: expected a finite number within +-{MAX_ABS:g}, got {x!r}")


def _check_spread(name: str, mode: str, values: dict[str, tuple[float, ...]]) -> None:
    """The mode's spread is a spread: std > 0 (mean_std), q01 <= q99 (quantile)."""
    if mode == "mean_std":
        for i, s in enumerate(values["std"]):
            if not s > 0:
                raise NormStatsError(f"{name}.std[{i}]: expected > 0, got {s!r}")
    else:
        for i, (lo, hi) in enumerate(zip(values["q01"], values["q99"])):
            if not lo <= hi:
                raise NormStatsError(f"{name}.q01[{i}]: expected <= q99[{i}] ({hi!r}), got {lo!r}")


@dataclass(frozen=True)
class FieldStats:
    mean: tuple[float, ...] | None = None
    std: tuple[float, ...] | None = None
    q01: tuple[float, ...] | None = None
    q99: tuple[float, ...] | None = None

    def to_dict(self) -> dict[str, list[float]]:
        return {k: list(v) for k, v in vars(self).items() if v is not None}


@dataclass(frozen=True)
class NormStats:
    state: FieldStats
    actions: FieldStats
    mode: str = "mean_std"

    @classmethod
    def identity(cls, state_dim: int, action_dim: int) -> NormStats:
        """Zero mean, unit std: normalization is (almost exactly) the identity."""
        return cls(
            state=FieldStats(mean=(0.0,) * state_dim, std=(1.0,) * state_dim),
            actions=FieldStats(mean=(0.0,) * action_dim, std=(1.0,) * action_dim),
        )

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "state": self.state.to_dict(), "actions": self.actions.to_dict()}

    @classmethod
    def from_dict(cls, data: Any, state_dim: int, action_dim: int) -> NormStats:
        """Validate and build. Raises ``NormStatsError`` naming the field and the expected value."""
        if not isinstance(data, dict):
            raise NormStatsError(f"expected an object at the top level, got {type(data).__name__}")
        mode = data.get("mode", "mean_std")
        if mode not in MODES:
            raise NormStatsError(f"mode: expected one of {list(MODES)}, got {mode!r}")
        needed = ("mean", "std") if mode == "mean_std" else ("q01", "q99")
        fields = {}
        for name, dim in (("state", state_dim), ("actions", action_dim)):
            entry = data.get(name)
            if not isinstance(entry, dict):
                raise NormStatsError(f"{name}: expected an object with {list(needed)}, got {entry!r}")
            values = {}
            for key in ("mean", "std", "q01", "q99"):
                if key not in entry:
                    if key in needed:
                        raise NormStatsError(f"{name}.{key}: missing (required by mode {mode!r})")
                    continue
                v = entry[key]
                if not isinstance(v, list) or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
                ):
                    raise NormStatsError(f"{name}.{key}: expected a list of {dim} numbers")
                if len(v) != dim:
                    raise NormStatsError(f"{name}.{key}: expected {dim} values, got {len(v)}")
                values[key] = tuple(float(x) for x in v)
                _check_values(f"{name}.{key}", values[key])
            _check_spread(name, mode, values)
            fields[name] = FieldStats(**values)
        unknown = sorted(set(data) - {"mode", "state", "actions"})
        if unknown:
            raise NormStatsError(f"unknown field(s) {unknown}; expected mode, state, actions")
        return cls(state=fields["state"], actions=fields["actions"], mode=mode)

    # -- application (torch, any leading shape; last dim = the robot's dim)

    def _affine(self, f: FieldStats, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(center, half-range or std) as tensors of ``like``'s device / FP32."""
        kw = dict(device=like.device, dtype=torch.float32)
        if self.mode == "mean_std":
            return torch.tensor(f.mean, **kw), torch.tensor(f.std, **kw) + EPS
        lo, hi = torch.tensor(f.q01, **kw), torch.tensor(f.q99, **kw)
        spread = (hi - lo + EPS) / 2
        return lo + spread, spread

    def normalize_state_f64(self, x: Any) -> np.ndarray:
        """The state [D] normalized in float64 with the mode's formula as written above (what
        openpi's transform computes before discretizing it into the prompt)."""
        x = np.asarray(x, dtype=np.float64)
        f = self.state
        if self.mode == "mean_std":
            return (x - np.asarray(f.mean)) / (np.asarray(f.std) + EPS)
        lo, hi = np.asarray(f.q01, dtype=np.float64), np.asarray(f.q99, dtype=np.float64)
        return (x - lo) / (hi - lo + EPS) * 2.0 - 1.0

    def normalize_state(self, x: torch.Tensor) -> torch.Tensor:
        center, spread = self._affine(self.state, x)
        return (x.float() - center) / spread

    def normalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        center, spread = self._affine(self.actions, a)
        return (a.float() - center) / spread

    def unnormalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        center, spread = self._affine(self.actions, a)
        return a.float() * spread + center
