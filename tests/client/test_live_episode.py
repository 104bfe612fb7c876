"""The SDK against a live ``tiny`` server over both transports: whole episodes, the act/observe
cadence as the server counts it, the chunk's actions, and the write interventions."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from safetensors.numpy import load as load_safetensors

from t2mem_client import CallRecord, T2MemClient, WriteSchedule, run_episode
from t2mem_client.schedule import Horizons, plan_step

MakeClient = Callable[..., T2MemClient]
TRANSPORTS = ("grpc", "http")


@pytest.fixture(scope="module")
def env() -> Iterator[Any]:
    from t2mem_client.tasks import make

    env = make("VideoUnmask", image_size=64)  # the tiny model's camera size
    yield env
    env.close()


def fast_state(client: T2MemClient) -> dict[str, np.ndarray]:
    """The episode's fast-state tensors from a snapshot (the cached reply left out)."""
    tensors = load_safetensors(client.snapshot().data)
    tensors.pop("reply", None)
    return tensors


def same_state(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def steps(records: list[CallRecord]) -> list[tuple[str, int | None]]:
    return [(r.method, r.step) for r in records if r.method in ("Act", "Observe")]


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_whole_episode_follows_the_protocol(env: Any, make_client: MakeClient, transport: str) -> None:
    result = run_episode(env, make_client(transport), seed=0)

    assert result.prefix_frames == 66  # VideoUnmask easy
    assert result.prefix_observed == 4  # prefix frames 8, 24, 40, 56 at stride 16
    assert 1 <= result.steps <= 80 and result.reason  # 80: the easy step limit
    expected = [("Observe", i) for i in range(4)]
    for t in range(result.steps):
        plan = plan_step(t, Horizons(64, 32, 16))
        if plan.replan or plan.write:
            expected.append(("Act" if plan.replan else "Observe", len(expected)))
    records = list(result.calls)
    assert steps(records) == expected
    assert records[0].method == "Reset" and records[-1].method == "End"
    stepped = [r for r in records if r.step is not None]
    assert all(r.wrote and not r.replayed and r.attempts == 1 for r in stepped)
    assert len(result.latencies_ms("Act")) == sum(m == "Act" for m, _ in expected)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_act_executes_the_chunk_and_the_server_counts_each_call(
    env: Any, make_client: MakeClient, transport: str
) -> None:
    obs, _ = env.reset(seed=1)
    records: list[CallRecord] = []
    client = make_client(transport, on_call=records.append)
    client.reset(prompt=obs["prompt"], noise_seed=7)
    actions = [client.act(obs) for _ in range(70)]

    # Acts at control steps 0, 32, 64 with their writes; Observes of steps 16 and 48.
    assert steps(records) == [("Act", 0), ("Observe", 1), ("Act", 2), ("Observe", 3), ("Act", 4)]
    assert all(r.wrote for r in records if r.step is not None)
    assert client.snapshot().next_step == client.next_step == 5

    reference = make_client(transport)
    reference.reset(prompt=obs["prompt"])
    chunk = reference.infer(obs, write=False, noise_seed=7)  # same W0, observation and noise
    assert chunk.shape == (64, 5) and chunk.dtype == np.float32
    np.testing.assert_allclose(np.stack(actions[:32]), chunk[:32], rtol=1e-6, atol=1e-6)
    assert not np.allclose(actions[32], chunk[32])  # step 32 replans


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_disabled_writes_keep_the_initial_state(env: Any, make_client: MakeClient, transport: str) -> None:
    obs, info = env.reset(seed=2)
    fresh = make_client(transport)
    fresh.reset(prompt=obs["prompt"])
    w0 = fast_state(fresh)

    records: list[CallRecord] = []
    client = make_client(transport, on_call=records.append)
    client.reset(prompt=obs["prompt"], disable_writes=True)
    client.observe_demo(info["demo"])
    for _ in range(20):
        client.act(obs)
    client.wait()  # the Observe of step 16 went to the background lane
    # The cadence is unchanged (4 prefix frames, Act at 0, Observe at 16); nothing is written.
    assert [m for m, _ in steps(records)] == ["Observe"] * 4 + ["Act", "Observe"]
    assert not any(r.wrote for r in records)
    assert same_state(fast_state(client), w0)

    writing = make_client(transport)
    writing.reset(prompt=obs["prompt"])
    writing.observe_demo(info["demo"])
    assert not same_state(fast_state(writing), w0)  # the same calls with writes do change it
    assert writing.set_writes(False) is False
    assert writing.observe(obs).wrote is False


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_write_window_schedule(env: Any, make_client: MakeClient, transport: str) -> None:
    obs, info = env.reset(seed=3)
    records: list[CallRecord] = []
    client = make_client(transport, on_call=records.append)
    client.reset(prompt=obs["prompt"], schedule=WriteSchedule.window(2, 31, 4, execution=False))
    assert client.observe_demo(info["demo"]) == [2, 6, 10, 14, 18, 22, 26, 30]
    for _ in range(40):
        client.act(obs)
    stepped = [r for r in records if r.step is not None]
    assert [(r.method, r.wrote) for r in stepped] == [("Observe", True)] * 8 + [("Act", False)] * 2


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_donor_memory_replaces_only_the_state(env: Any, make_client: MakeClient, transport: str) -> None:
    obs, info = env.reset(seed=4)
    donor = make_client(transport)
    donor.reset(prompt=obs["prompt"])
    donor.observe_demo(info["demo"])
    target = make_client(transport)
    target.reset(prompt=obs["prompt"])
    target.act(obs)
    reply = target.restore(donor.snapshot().data, keep_step=True)
    assert reply.next_step == target.next_step == 1  # the target's own step count stays
    assert same_state(fast_state(target), fast_state(donor))
    target.act(obs)  # the episode goes on from its own step
