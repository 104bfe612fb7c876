"""The episode timetable: which control steps replan, which write, which prefix frames are observed."""

from __future__ import annotations

import pytest

from t2mem_client.schedule import (
    Horizons,
    WriteSchedule,
    auto_lead,
    check_replan_lead,
    chunk_index,
    demo_frames,
    max_replan_lead,
    plan_step,
)


def calls(n_steps: int, horizons: Horizons, execution_writes: bool = True) -> list[tuple[int, str]]:
    out = []
    for t in range(n_steps):
        plan = plan_step(t, horizons, execution_writes)
        if plan.replan:
            out.append((t, "act+write" if plan.write else "act"))
        elif plan.write:
            out.append((t, "observe"))
    return out


def test_default_cadence_acts_every_32_and_observes_the_midpoint() -> None:
    assert calls(100, Horizons()) == [
        (0, "act+write"),
        (16, "observe"),
        (32, "act+write"),
        (48, "observe"),
        (64, "act+write"),
        (80, "observe"),
        (96, "act+write"),
    ]


def test_each_step_executes_the_matching_action_of_its_chunk() -> None:
    h = Horizons()
    assert [plan_step(t, h).index for t in (0, 1, 16, 31, 32, 33, 63, 64)] == [0, 1, 16, 31, 0, 1, 31, 0]


def test_other_horizons_and_strides() -> None:
    h = Horizons(prediction=16, execution=8, write_stride=4)
    assert calls(17, h) == [
        (0, "act+write"),
        (4, "observe"),
        (8, "act+write"),
        (12, "observe"),
        (16, "act+write"),
    ]
    # A stride that does not divide the execution horizon still writes every stride steps.
    h = Horizons(prediction=64, execution=32, write_stride=24)
    assert calls(80, h) == [
        (0, "act+write"),
        (24, "observe"),
        (32, "act"),
        (48, "observe"),
        (64, "act"),
        (72, "observe"),
    ]


def test_execution_writes_off_acts_without_writes_and_never_observes() -> None:
    assert calls(70, Horizons(), execution_writes=False) == [(0, "act"), (32, "act"), (64, "act")]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"prediction": 0}, "prediction_horizon"),
        ({"execution": 65}, "execution_horizon"),
        ({"execution": 0}, "execution_horizon"),
        ({"write_stride": 0}, "write_stride"),
    ],
)
def test_horizons_name_the_bad_field(kwargs: dict[str, int], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        Horizons(**kwargs)


def test_negative_step_is_refused() -> None:
    with pytest.raises(ValueError, match="t: expected"):
        plan_step(-1, Horizons())


def test_demo_frames_follow_the_paper_stride_4_prefix() -> None:
    assert demo_frames(66, 4) == list(range(2, 63, 4))
    assert len(demo_frames(66, 4)) == 16
    assert demo_frames(66, 16) == [8, 24, 40, 56]
    assert demo_frames(66, 16, offset=0) == [0, 16, 32, 48, 64]
    assert demo_frames(0, 16) == []


def test_write_schedule_windows_are_the_paper_interventions() -> None:
    pre = WriteSchedule.window(2, 31, 4, execution=False)
    post = WriteSchedule.window(34, 63, 4, execution=False)
    assert pre.demo_indices(66, 16) == [2, 6, 10, 14, 18, 22, 26, 30]
    assert post.demo_indices(66, 16) == [34, 38, 42, 46, 50, 54, 58, 62]
    assert not pre.execution
    assert WriteSchedule().demo_indices(66, 4) == demo_frames(66, 4)
    # Frames past a shorter prefix are dropped.
    assert post.demo_indices(40, 16) == [34, 38]


def test_write_schedule_refuses_unordered_frames() -> None:
    with pytest.raises(ValueError, match="demo: expected increasing"):
        WriteSchedule(demo=(4, 2))
    with pytest.raises(ValueError, match="demo: expected increasing"):
        WriteSchedule(demo=(-1, 2))


def test_replan_lead_limits_and_validation() -> None:
    assert max_replan_lead(Horizons()) == 31  # min(32 - 1, 64 - 32)
    assert max_replan_lead(Horizons(prediction=40, execution=32)) == 8
    assert max_replan_lead(Horizons(prediction=32, execution=32)) == 0
    assert check_replan_lead(None, Horizons()) is None and check_replan_lead("auto", Horizons()) == "auto"
    assert check_replan_lead(31, Horizons()) == 31
    for bad in (0, 32, -1, True, 2.5, "fast"):
        with pytest.raises(ValueError, match=r"replan_lead: expected None, 'auto' or ticks in 1\.\.31"):
            check_replan_lead(bad, Horizons())
    with pytest.raises(ValueError, match=r"ticks in 1\.\.0"):
        check_replan_lead(1, Horizons(prediction=32, execution=32))


def test_auto_lead_is_the_latency_in_ticks_plus_one_within_the_limit() -> None:
    h = Horizons()
    assert auto_lead(0.070, 0.020, h) == 5  # ceil(3.5) + 1
    assert auto_lead(0.060, 0.020, h) == 4  # exactly 3 ticks + 1
    assert auto_lead(0.0, 0.020, h) == 1
    assert auto_lead(5.0, 0.020, h) == 31  # capped: never before the previous boundary
    assert auto_lead(0.3, 0.020, Horizons(prediction=40, execution=32)) == 8
    with pytest.raises(ValueError, match="tick_period_s"):
        auto_lead(0.07, 0.0, h)


def test_chunk_index_splices_by_time() -> None:
    assert chunk_index(32, 27) == 5 and chunk_index(27, 27) == 0
    with pytest.raises(ValueError, match="anchor 27"):
        chunk_index(26, 27)
