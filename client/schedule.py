"""The episode protocol's timetable as pure functions: when to replan, when to write.

Execution (control steps ``t = 0, 1, ...`` after the demonstration prefix):

- ``t % execution_horizon == 0`` is a chunk boundary: one ``Act`` returns ``prediction_horizon``
  actions and the step's action is ``chunk[0]``; the actions in between are ``chunk[t % E]``.
- ``t % write_stride == 0`` is a scheduled write: at a boundary it rides on the ``Act`` (committed
  server-side after the actions), elsewhere it is an ``Observe`` of that step's observation
  (with the defaults 64 / 32 / 16: an ``Observe`` at step 16 of every chunk).

Demonstration prefix: frames ``offset, offset + stride, ...`` are observed (read-then-write) in
order, ``offset = stride // 2`` by default (the paper's stride-4 prefix writes {2, 6, ..., 62}).
A ``WriteSchedule`` narrows both to what an intervention permits.

Latency-hiding replans (``T2MemClient(replan_lead=K)``): the chunk of boundary ``b`` is requested
``K`` ticks early with the observation of step ``b - K`` (no write rides on it) and executed by
time, ``chunk[t - (b - K)]`` from ``t = b`` on; the scheduled write of step ``b`` is then an
``Observe`` of that step's observation, so the written observations stay the ones above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Horizons:
    """Actions per chunk, actions executed before replanning, control steps between writes."""

    prediction: int = 64
    execution: int = 32
    write_stride: int = 16

    def __post_init__(self) -> None:
        if self.prediction < 1:
            raise ValueError(f"prediction_horizon: expected >= 1, got {self.prediction}")
        if not 1 <= self.execution <= self.prediction:
            raise ValueError(
                f"execution_horizon: expected 1..{self.prediction} (the prediction horizon), "
                f"got {self.execution}"
            )
        if self.write_stride < 1:
            raise ValueError(f"write_stride: expected >= 1, got {self.write_stride}")


@dataclass(frozen=True)
class StepPlan:
    """What the client does at one control step."""

    replan: bool  # request a new chunk (Act) with this step's observation
    write: bool  # commit this observation's write (on the Act, or with an Observe)
    index: int  # which action of the current chunk this step executes


def plan_step(t: int, horizons: Horizons, execution_writes: bool = True) -> StepPlan:
    """The plan of control step ``t`` (0-based, counted from the first ``act`` of the episode)."""
    if t < 0:
        raise ValueError(f"t: expected a step >= 0, got {t}")
    index = t % horizons.execution
    return StepPlan(
        replan=index == 0,
        write=execution_writes and t % horizons.write_stride == 0,
        index=index,
    )


def demo_frames(n_frames: int, stride: int, offset: int | None = None) -> list[int]:
    """Indices of the prefix frames observed at ``stride`` (from ``offset``, ``stride // 2`` if None)."""
    if stride < 1:
        raise ValueError(f"stride: expected >= 1, got {stride}")
    start = stride // 2 if offset is None else offset
    if start < 0:
        raise ValueError(f"offset: expected >= 0, got {start}")
    return list(range(start, n_frames, stride))


@dataclass(frozen=True)
class WriteSchedule:
    """Which observations of an episode may write (the paper's write-timing interventions).

    ``demo``: the prefix frame indices to observe (None: every ``stride``-th frame, see
    ``demo_frames``); ``execution``: whether the boundary and midpoint writes of the act loop
    happen. ``WriteSchedule.window(2, 31, 4, execution=False)`` observes prefix frames
    {2, 6, ..., 30} only; ``window(34, 63, 4, ...)`` the post-occlusion frames {34, ..., 62}.
    """

    demo: tuple[int, ...] | None = None
    execution: bool = True

    def __post_init__(self) -> None:
        if self.demo is not None:
            frames = tuple(self.demo)
            if any(b <= a for a, b in zip(frames, frames[1:])) or (frames and frames[0] < 0):
                raise ValueError(f"demo: expected increasing frame indices >= 0, got {frames}")
            object.__setattr__(self, "demo", frames)

    @classmethod
    def window(cls, start: int, stop: int, stride: int, execution: bool = True) -> WriteSchedule:
        """Prefix frames ``start, start + stride, ...`` below ``stop``."""
        if stride < 1:
            raise ValueError(f"stride: expected >= 1, got {stride}")
        return cls(demo=tuple(range(start, stop, stride)), execution=execution)

    def demo_indices(self, n_frames: int, stride: int, offset: int | None = None) -> list[int]:
        """The prefix frames to observe out of ``n_frames`` (indices past the prefix are dropped)."""
        if self.demo is None:
            return demo_frames(n_frames, stride, offset)
        return [i for i in self.demo if i < n_frames]


# ---------------------------------------------------------------------------------------------
# Latency-hiding replans

AUTO_LEAD_MARGIN_TICKS = 1  # ticks of slack added to the measured Act latency by ``auto_lead``


def max_replan_lead(horizons: Horizons) -> int:
    """The largest replan lead ``K`` the horizons allow: ``min(execution - 1, prediction - execution)``.

    A chunk requested ``K`` ticks before its boundary ``b`` is anchored at ``b - K`` and executes
    its actions ``K .. K + execution - 1`` (so ``K <= prediction - execution``); ``K < execution``
    keeps the request after the previous boundary. 0 when the horizons leave no room (then
    every replan is synchronous).
    """
    return max(0, min(horizons.execution - 1, horizons.prediction - horizons.execution))


def check_replan_lead(lead: int | str | None, horizons: Horizons) -> int | str | None:
    """``lead`` if valid for ``horizons``: None (synchronous replans), ``"auto"`` or ``1..max``."""
    if lead is None or lead == "auto":
        return lead
    limit = max_replan_lead(horizons)
    if isinstance(lead, bool) or not isinstance(lead, int) or not 1 <= lead <= limit:
        raise ValueError(
            f"replan_lead: expected None, 'auto' or ticks in 1..{limit} "
            f"(min(execution_horizon - 1, prediction_horizon - execution_horizon)), got {lead!r}"
        )
    return lead


def auto_lead(act_latency_s: float, tick_period_s: float, horizons: Horizons) -> int:
    """Ticks to request a chunk ahead of its boundary so it arrives in time: the measured Act
    latency in control ticks, rounded up, plus ``AUTO_LEAD_MARGIN_TICKS``, within ``1..max``.

    ``act_latency_s``: the latency to hide (request sent to chunk received); ``tick_period_s``:
    the control period (1 / control rate). Both > 0; O(1).
    """
    if act_latency_s < 0 or tick_period_s <= 0:
        raise ValueError(
            f"act_latency_s, tick_period_s: expected >= 0 and > 0, got {act_latency_s}, {tick_period_s}"
        )
    ticks = math.ceil(act_latency_s / tick_period_s) + AUTO_LEAD_MARGIN_TICKS
    return max(1, min(max_replan_lead(horizons), ticks))


def chunk_index(t: int, anchor: int) -> int:
    """The action of a chunk anchored at control step ``anchor`` (its observation's step) that
    step ``t`` executes: ``t - anchor`` (splicing by time)."""
    if t < anchor:
        raise ValueError(f"t: expected a step >= the chunk's anchor {anchor}, got {t}")
    return t - anchor
