"""The intervention protocols, checked call by call against a live server (random tiny policy)."""

from __future__ import annotations

import pytest

from client.sdk import CallRecord, T2MemClient
from client.tasks import make
from evaluation.conditions import conflicting_donors, prefix_window, run_condition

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
