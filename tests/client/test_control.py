"""``t2mem_client.control``: the real-time clock on a fake time source (late ticks and by how much),
the tick log's summaries, and ``run_episode`` on the clock against the live server."""

from __future__ import annotations

from typing import Any

import pytest

from t2mem_client.control import ControlClock, TickLog, format_ticks
from t2mem_client.local_server import LocalServer
from t2mem_client.rollout import run_episode


class FakeTime:
    """A clock that moves only when told (``sleep`` advances it)."""

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert s > 0
        self.t += s


def test_ticks_are_late_when_they_end_past_their_period_and_the_clock_never_shifts() -> None:
    fake = FakeTime()
    clock = ControlClock(50.0, now=fake.now, sleep=fake.sleep)  # 20 ms
    clock.start()
    work_ms = [5, 19, 65, 1, 1, 1, 30]
    late, started_late = [], []
    for ms in work_ms:
        started_late.append(clock.wait())
        fake.t += ms / 1e3
        late.append(clock.finish())
    # Tick 2, due at 40 ms, ends at 105: 45 ms past its deadline (60). Ticks 3 and 4 start at
    # once, behind the clock, and end at 106 and 107: late by 26 and 7. Tick 5 (due 100) ends at
    # 108, before 120: on time. Tick 6 waits for 120 and ends at 150: 10 ms late.
    assert late == pytest.approx([0, 0, 45, 26, 7, 0, 10], abs=1e-6)
    assert started_late == pytest.approx([0, 0, 0, 45, 26, 7, 0], abs=1e-6)
    assert fake.t == pytest.approx(100.150)
    assert clock.lateness_ms(at=100.165) == pytest.approx(5.0) and clock.lateness_ms(at=100.155) == 0.0
    with pytest.raises(ValueError, match="control_hz"):
        ControlClock(0.0)
    with pytest.raises(RuntimeError, match="start"):
        ControlClock(10.0).wait()


def test_tick_log_summaries_and_merge() -> None:
    a, b = TickLog(50.0), TickLog(50.0)
    for i in range(10):
        a.add(act_ms=0.1 * (i + 1), late_ms=0.0, boundary=False)
    a.add(act_ms=70.0, late_ms=55.0, boundary=True)
    b.add(act_ms=0.5, late_ms=2.0, boundary=False)
    s = TickLog.merge([a, b]).summary()
    assert (s["ticks"], s["late"]) == (12, 2) and s["late_fraction"] == pytest.approx(2 / 12)
    assert s["lateness_ms"]["max"] == 55.0 and s["act_boundary_ms"] == {"p50": 70.0, "p99": 70.0, "max": 70.0}
    assert s["act_ms"]["max"] == 1.0
    assert s["late_act"] == 1  # the 70 ms act; the other late tick's act took 0.5 ms of its 20
    line = format_ticks(s)
    assert (
        line.startswith("late ticks 2/12 = 16.67% (late by ms p50 28.50")
        and "at boundaries p50 70.00" in line
    )
    assert TickLog(50.0).summary()["lateness_ms"] is None
    with pytest.raises(ValueError, match="one control rate"):
        TickLog.merge([a, TickLog(10.0)])


@pytest.mark.parametrize("lead", [None, "auto"])
def test_run_episode_on_a_real_time_clock(
    live_server: LocalServer, make_client: Any, lead: str | None
) -> None:
    from t2mem_client.tasks import make

    env = make("VideoUnmask", image_size=64)
    try:
        client = make_client("grpc", replan_lead=lead, control_hz=50.0)
        result = run_episode(env, client, seed=3, control_hz=50.0)
    finally:
        env.close()
    ticks = result.ticks
    assert ticks is not None and result.startup_ms is not None and result.startup_ms > 0
    assert ticks.ticks == result.steps - 1  # every step after the first action
    assert len(ticks.act_ms) == len(ticks.boundary) == len(ticks.step_ms) == ticks.ticks
    assert 0 <= ticks.late <= ticks.ticks and ticks.summary()["step_ms"] is not None
    boundaries = [t for t in range(1, result.steps) if t % 32 == 0]
    assert [t for t, b in zip(range(1, result.steps), ticks.boundary) if b] == boundaries
    acts = [c for c in result.calls if c.method == "Act"]
    assert not acts[0].background  # the first chunk: nothing to execute before it
    if lead is None:
        assert len(acts) == 1 + len(boundaries) and not any(c.background for c in acts)
    else:  # every boundary reached had its chunk requested ahead, in the background
        assert len(acts) >= 1 + len(boundaries) and all(c.background for c in acts[1:])
