"""The intervention protocols, checked call by call against a live server (random tiny policy)."""

from __future__ import annotations

import numpy as np
import pytest
import safetensors.numpy

from t2mem_client.schedule import WriteSchedule
from t2mem_client.sdk import CallRecord, T2MemClient
from t2mem_client.tasks import make
from t2mem_evaluation.conditions import (
    CONDITIONS,
    VIDEO_UNMASK_DEFAULT,
    conflicting_donors,
    default_conditions,
    prefix_window,
    run_condition,
    task_conditions,
)

SEED = 100_000


def test_prefix_windows_split_at_the_occlusion():
    assert prefix_window(66, 16, "all") == (8, 24, 40, 56)
    assert prefix_window(66, 16, "pre") == (8, 24)
    assert prefix_window(66, 16, "post") == (40, 56)
    assert prefix_window(66, 4, "pre") == tuple(range(2, 32, 4))  # the paper's stride-4 windows
    assert prefix_window(66, 4, "post") == tuple(range(34, 66, 4))


def test_donors_conflict_and_pair_up():
    facts = {1: ("red", 0), 2: ("red", 1), 3: ("blue", 2), 4: ("red", 0), 9: ("blue", 0)}
    donors = conflicting_donors([1, 2, 3, 4], facts.__getitem__, [9])
    for s, d in donors.items():
        assert facts[d][0] == facts[s][0] and facts[d][1] != facts[s][1]
    assert donors[1] == 2 and donors[2] == 1 and donors[3] == 9
    with pytest.raises(ValueError, match="no donor"):
        conflicting_donors([1], {1: ("red", 0), 2: ("red", 0)}.__getitem__, [2])


@pytest.fixture(scope="module")
def env():
    e = make("VideoUnmask", image_size=64)
    yield e
    e.close()


def calls_of(condition: str, env, server, donor: int | None = None) -> list[CallRecord]:
    calls: list[CallRecord] = []
    with T2MemClient(server.address("grpc"), on_call=calls.append) as client:
        out = run_condition(condition, env, client, SEED, 0, 7, donor=donor)
    assert out.condition == condition and out.steps >= 1
    return calls


def demo_observes(calls: list[CallRecord]) -> list[CallRecord]:
    """Observe calls before the first Act of the (last) episode."""
    last_reset = max(i for i, c in enumerate(calls) if c.method == "Reset")
    first_act = next(i for i, c in enumerate(calls) if c.method == "Act")
    return [c for c in calls[last_reset:first_act] if c.method == "Observe"]


def test_normal_and_no_writes_make_the_same_calls(env, server):
    normal, off = calls_of("normal", env, server), calls_of("no_writes", env, server)
    assert [c.method for c in normal] == [c.method for c in off]
    assert len(demo_observes(normal)) == 4 and all(c.wrote for c in demo_observes(normal))
    assert not any(c.wrote for c in off)


def test_empty_memory_observes_no_prefix(env, server):
    calls = calls_of("empty", env, server)
    assert demo_observes(calls) == [] and any(c.wrote for c in calls if c.method == "Act")


def test_conflict_restores_the_donor_memory(env, server):
    calls = calls_of("conflict", env, server, donor=SEED + 1)
    methods = [c.method for c in calls]
    snap, restore = methods.index("Snapshot"), methods.index("Restore")
    assert methods[:snap].count("Observe") == 4 and snap < restore < methods.index("Act")
    assert "Observe" not in methods[restore : methods.index("Act")]  # no target prefix


@pytest.mark.parametrize("window, frames", [("prefix_pre", 2), ("prefix_post", 2), ("prefix_all", 4)])
def test_prefix_windows_write_only_the_window(env, server, window, frames):
    calls = calls_of(window, env, server)
    assert len(demo_observes(calls)) == frames
    acts = [c for c in calls if c.method == "Act"]
    assert acts and not any(c.wrote for c in acts)


def test_privileged_view_writes_nothing(env, server):
    calls = calls_of("view", env, server)
    assert demo_observes(calls) == [] and not any(c.wrote for c in calls)
    assert [c.method for c in calls if c.method != "Metadata"][:2] == ["Reset", "Act"]


def execution_calls(calls: list[CallRecord]) -> list[CallRecord]:
    """Act and Observe calls from the (last) episode's first Act on."""
    last_reset = max(i for i, c in enumerate(calls) if c.method == "Reset")
    first_act = next(i for i, c in enumerate(calls) if i > last_reset and c.method == "Act")
    return [c for c in calls[first_act:] if c.method in ("Act", "Observe")]


def test_no_exec_writes_writes_the_prefix_schedule_only(env, server):
    normal, off = calls_of("normal", env, server), calls_of("no_exec_writes", env, server)
    assert [c.wrote for c in demo_observes(off)] == [True] * 4  # prefix frames 8, 24, 40, 56
    written = [c.method for c in execution_calls(normal) if c.wrote]
    assert "Act" in written and "Observe" in written  # the Act-committed and midpoint writes ...
    acts = [c for c in execution_calls(off) if c.method == "Act"]
    assert acts and not any(c.wrote for c in acts)  # ... are gone, and no midpoint Observe is sent
    assert [c.method for c in execution_calls(off)] == ["Act"] * len(acts)
    # the same writes as the evaluator-chosen window over all prefix frames: the same episode
    window = calls_of("prefix_all", env, server)
    episode = [(c.method, c.wrote) for c in off if c.method != "Metadata"]
    assert [(c.method, c.wrote) for c in window if c.method != "Metadata"] == episode


def _memory(snapshot: bytes) -> dict[str, np.ndarray]:
    return {k: v for k, v in safetensors.numpy.load(snapshot).items() if k.startswith("layers.")}


@pytest.mark.parametrize("task", ["VideoUnmask", "ButtonUnmask"])
def test_no_exec_writes_leaves_the_memory_as_the_prefix_made_it(task, server):
    """Through the server: 33 act steps (Acts at 0 and 32, the midpoint Observe at 16) change the
    memory under the normal schedule and leave it bit-identical under execution=False."""
    env = make(task, image_size=64)
    try:
        changed = {}
        for execution in (True, False):
            with T2MemClient(server.address("grpc")) as client:
                obs, info = env.reset(SEED, "easy-continuous")
                client.reset(prompt=obs["prompt"], schedule=WriteSchedule(execution=execution), noise_seed=3)
                client.observe_demo(info["demo"])
                before = _memory(client.snapshot().data)
                for _ in range(33):
                    obs, *_ = env.step(client.act(obs))
                after = _memory(client.snapshot().data)
                client.end()
            assert before.keys() == after.keys() and before
            changed[execution] = any(not np.array_equal(before[k], after[k]) for k in before)
        assert changed == {True: True, False: False}
    finally:
        env.close()


def test_every_task_has_its_conditions():
    from t2mem_client.tasks import TASKS

    assert default_conditions("VideoUnmask") == VIDEO_UNMASK_DEFAULT == CONDITIONS[:7]
    for name in TASKS:
        defined = task_conditions(name)
        assert {"normal", "no_writes", "no_exec_writes"} <= set(defined)
        task_env = make(name, render=False)
        _, info = task_env.reset(0)
        task_env.close()
        assert ("empty" in defined) == ("prefix_all" in defined) == bool(info["demo"])  # a prefix
        assert ("conflict" in defined) == (name == "VideoUnmask")
        assert set(default_conditions(name)) <= set(defined)
