"""A real-time control clock and its tick log: which ticks were late, and by how much.

    clock = ControlClock(50.0)          # 50 Hz: a 20 ms period
    log = TickLog(50.0)
    clock.start()                       # after the first action (start-up is not a tick)
    while not done:
        wake_ms = clock.wait()          # sleep until tick k is due (origin + k * period)
        started = clock.now()
        action = policy.act(obs)
        act_ms = (clock.now() - started) * 1e3
        late_ms = clock.lateness_ms()   # how late the action is (ms), 0 when on time
        obs, done = robot.step(action)
        clock.finish()
        log.add(act_ms, late_ms, boundary, wake_ms=wake_ms)

Tick ``k`` is due at ``origin + k * period`` and its action must be ready by
``origin + (k + 1) * period``; the tick is late when the action comes after that, by the
difference. The clock never shifts: after a stall the following ticks start at once, and each
one whose action still comes past its own deadline is late too (the missed ticks of a robot whose
command did not arrive). The rest of a tick (applying the action, a simulator's step) delays
the next tick only if it overruns the period. ``start`` is called once the first action exists:
a robot does not move before it. ``wait`` returns how late the tick started: behind the
clock after an overrun, or woken late by the host (a busy machine's scheduler).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PERCENTILES = (50, 99)


class ControlClock:
    """Ticks of ``1 / hz`` seconds from ``start()`` (``now`` and ``sleep`` injectable for tests)."""

    def __init__(
        self,
        hz: float,
        now: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not hz > 0:
            raise ValueError(f"control_hz: expected > 0 (Hz), got {hz}")
        self.hz = hz
        self.period = 1.0 / hz
        self.now = now
        self._sleep = sleep
        self.origin: float | None = None
        self.tick = 0  # the tick to run next

    def start(self) -> None:
        """Tick 0 is due now."""
        self.origin = self.now()
        self.tick = 0

    def wait(self) -> float:
        """Sleep until the next tick is due (at once when behind); returns how late it starts, ms."""
        due = self._due(self.tick)
        remaining = due - self.now()
        if remaining > 0:
            self._sleep(remaining)
        return max(0.0, (self.now() - due) * 1e3)

    def lateness_ms(self, at: float | None = None) -> float:
        """How far past the current tick's deadline ``at`` (default: now) is, in ms (0.0 if not)."""
        at = self.now() if at is None else at
        return max(0.0, (at - self._due(self.tick + 1)) * 1e3)

    def finish(self) -> float:
        """End the current tick; returns how late it finished, in ms (0.0 when on time)."""
        late = self.lateness_ms()
        self.tick += 1
        return late

    def _due(self, tick: int) -> float:
        if self.origin is None:
            raise RuntimeError("ControlClock: call start() first")
        return self.origin + tick * self.period


@dataclass
class TickLog:
    """Per tick: ``act`` wall ms, lateness ms (0: on time), whether it was a chunk boundary, and
    optionally the wall ms of the rest of the tick (``step_ms``: e.g. the simulator's step) and
    how late the tick started (``wake_ms``: behind the clock, or woken late)."""

    hz: float
    act_ms: list[float] = field(default_factory=list)
    late_ms: list[float] = field(default_factory=list)
    boundary: list[bool] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    wake_ms: list[float] = field(default_factory=list)

    def add(
        self,
        act_ms: float,
        late_ms: float,
        boundary: bool,
        step_ms: float | None = None,
        wake_ms: float | None = None,
    ) -> None:
        self.act_ms.append(act_ms)
        self.late_ms.append(late_ms)
        self.boundary.append(boundary)
        if step_ms is not None:
            self.step_ms.append(step_ms)
        if wake_ms is not None:
            self.wake_ms.append(wake_ms)

    @property
    def ticks(self) -> int:
        return len(self.late_ms)

    @property
    def late(self) -> int:
        return sum(ms > 0 for ms in self.late_ms)

    @classmethod
    def merge(cls, logs: Iterable[TickLog]) -> TickLog:
        """One log of every tick of ``logs`` (all at the same rate)."""
        logs = list(logs)
        rates = {log.hz for log in logs}
        if len(rates) > 1:
            raise ValueError(f"logs: expected one control rate, got {sorted(rates)}")
        out = cls(rates.pop() if rates else 0.0)
        for log in logs:
            out.act_ms += log.act_ms
            out.late_ms += log.late_ms
            out.boundary += log.boundary
            out.step_ms += log.step_ms
            out.wake_ms += log.wake_ms
        return out

    def summary(self) -> dict[str, Any]:
        """Late ticks (count, fraction, lateness p50 / p99 / max over the late ones) and ``act``
        ms p50 / p99 / max at non-boundary and boundary ticks, and of ``step_ms`` and ``wake_ms``
        (None where there are none); ``late_act`` counts the late ticks whose ``act`` alone took
        longer than a period (the rest were late from the start: woken late or behind)."""
        period_ms = 1e3 / self.hz if self.hz else float("inf")
        late = [ms for ms in self.late_ms if ms > 0]
        inner = [ms for ms, b in zip(self.act_ms, self.boundary) if not b]
        edges = [ms for ms, b in zip(self.act_ms, self.boundary) if b]
        return {
            "control_hz": self.hz,
            "ticks": self.ticks,
            "late": len(late),
            "late_fraction": len(late) / self.ticks if self.ticks else 0.0,
            "late_act": sum(ms > 0 and a > period_ms for ms, a in zip(self.late_ms, self.act_ms)),
            "lateness_ms": _spread(late),
            "act_ms": _spread(inner),
            "act_boundary_ms": _spread(edges),
            "step_ms": _spread(self.step_ms),
            "wake_ms": _spread(self.wake_ms),
        }


def _spread(values: Sequence[float]) -> dict[str, float] | None:
    if not values:
        return None
    p = np.percentile(values, PERCENTILES)
    return {**{f"p{q}": float(v) for q, v in zip(PERCENTILES, p)}, "max": float(max(values))}


def format_ticks(summary: dict[str, Any]) -> str:
    """One line: late ticks and by how much, and act latency off and at boundaries."""

    def spread(s: dict[str, float] | None) -> str:
        return "-" if s is None else f"p50 {s['p50']:.2f} / p99 {s['p99']:.2f} / max {s['max']:.2f}"

    return (
        f"late ticks {summary['late']}/{summary['ticks']} = {100 * summary['late_fraction']:.2f}% "
        f"(late by ms {spread(summary['lateness_ms'])}; {summary['late_act']} with an act over a period); "
        f"act ms between boundaries "
        f"{spread(summary['act_ms'])}, at boundaries {spread(summary['act_boundary_ms'])}"
        + (f"; env step ms {spread(summary['step_ms'])}" if summary.get("step_ms") else "")
        + (f"; started late by ms {spread(summary['wake_ms'])}" if summary.get("wake_ms") else "")
    )
