"""The adaptive-writing diagnostic (Appendix D): do early K/V bindings survive further writes?

Per episode (in-process, with the checkpoint's policy; images rendered by the task):

  1. eight prefix observations at frames 2, 6, ..., 30 (the binding is visible) are written into
     a fresh state with the adaptive rule: the common state; their bindings (K, V per layer, as
     computed at write time) are kept for measurement;
  2. two clones continue with the same later observations at stride 4 (frames 34, 38, ..., the
     rest of the prefix, then the execution with the gripper holding still until the step
     limit), one with the adaptive scale beta, one with beta = 1 (curvature-calibrated step and
     cadence unchanged; only beta differs);
  3. after 0, 5, 10, ... further writes, for each saved frame and layer
     NMSE = mean (f_W(K) - V)^2 / max(mean V^2, 1e-12), averaged over saved frames and layers.

Differences from the paper's protocol: it used 20 Hard episodes and offsets up to 300 frames; an
easy VideoUnmask episode has 66 + 80 frames, so the offsets here reach 25 writes (100 frames), the
paper's first reported offset.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from t2mem import memory
from t2mem.memory import FastState
from t2mem.policy import T2MemPolicy

EARLY = tuple(range(2, 32, 4))  # 2, 6, ..., 30
STRIDE = 4
FIRST_LATER = 34


@dataclass
class RetentionResult:
    writes: list[int]  # further writes after the common state
    offsets: list[int]  # frames after frame 30 at which NMSE was measured
    adaptive: np.ndarray  # [episodes, len(writes)] NMSE
    beta_one: np.ndarray  # [episodes, len(writes)]
    seeds: list[int]

    def to_dict(self) -> dict[str, Any]:
        wins = (self.adaptive < self.beta_one).sum(0).tolist()
        return {
            "writes": self.writes,
            "offsets": self.offsets,
            "adaptive_mean": self.adaptive.mean(0).tolist(),
            "beta_one_mean": self.beta_one.mean(0).tolist(),
            "adaptive_wins": wins,
            "episodes": len(self.seeds),
            "seeds": self.seeds,
        }


def episode_stream(env: Any, seed: int, difficulty: str) -> list[dict[str, Any]]:
    """All observations of an episode in time order: the prefix, then execution frames with the
    gripper holding its pose (open) until the step limit (timeline frame ``len(prefix) + i`` is
    the observation after ``i + 1`` execution steps; the reset observation repeats the last
    prefix frame and is left out)."""
    _, info = env.reset(seed=seed, difficulty=difficulty)
    stream = list(info["demo"])
    hold = env.hold_action()
    while True:
        obs, _, terminated, truncated, _ = env.step(hold)
        stream.append(obs)
        if terminated or truncated:
            return stream


@torch.no_grad()
def bindings(policy: T2MemPolicy, obs: dict[str, Any], states: Sequence[FastState]) -> tuple[list, list]:
    """The write keys and values (per layer [1,Hm,N,dm]) of one observation under ``states``."""
    iface = policy.run_interface(policy.encode_prefix(policy.prepare([obs])), states)
    return iface.mem_k, iface.mem_v


@torch.no_grad()
def nmse(states: Sequence[FastState], saved: Sequence[tuple[list, list]]) -> float:
    """Mean over saved frames and layers of mean (f_W(K) - V)^2 / max(mean V^2, 1e-12)."""
    ratios = []
    for keys, values in saved:
        for s, k, v in zip(states, keys, values):
            err = (memory.read(s, k) - v).pow(2).mean()
            ratios.append(float(err / v.pow(2).mean().clamp_min(1e-12)))
    return float(np.mean(ratios))


@torch.no_grad()
def retention(
    policy: T2MemPolicy,
    env: Any,
    seeds: Sequence[int],
    difficulty: str = "easy",
    every: int = 5,
    max_writes: int = 25,
) -> RetentionResult:
    """The diagnostic over ``seeds`` (see the module docstring)."""
    rows_a, rows_1 = [], []
    marks = list(range(0, max_writes + 1, every))
    for seed in seeds:
        stream = episode_stream(env, seed, difficulty)
        states = policy.new_state(1)
        saved = []
        for f in EARLY:
            k, v = bindings(policy, stream[f], states)
            saved.append((k, v))
            states, _ = policy.apply_write(states, k, v, None, adaptive=True)
        later = list(range(FIRST_LATER, len(stream), STRIDE))[:max_writes]
        if len(later) < max_writes:
            raise ValueError(
                f"seed {seed}: {len(stream)} frames give {len(later)} later writes, need {max_writes}"
            )
        row_a, row_1 = [], []
        for adaptive, row in ((True, row_a), (False, row_1)):
            s = list(states)
            row.append(nmse(s, saved))
            for i, f in enumerate(later, start=1):
                k, v = bindings(policy, stream[f], s)
                s, _ = policy.apply_write(s, k, v, None, adaptive=adaptive)
                if i in marks:
                    row.append(nmse(s, saved))
        rows_a.append(row_a)
        rows_1.append(row_1)
    return RetentionResult(
        writes=marks,
        offsets=[STRIDE * m for m in marks],
        adaptive=np.array(rows_a),
        beta_one=np.array(rows_1),
        seeds=list(seeds),
    )
