"""The background lane against the live ``tiny`` server over both transports: exactly-once when
the replies of background writes are cut, errors of background writes on the next call, steps in
order under a pipelined prefix, and the paper's write schedule under latency-hiding replans.

Final states are compared bit for bit (every fast-state tensor of a snapshot) with a clean,
synchronous run of the same observations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from safetensors.numpy import load as load_safetensors

from t2mem_client import CallRecord, EpisodeNotFound, InvalidArgument, RetryPolicy, T2MemClient, WrongStep

MakeClient = Callable[..., T2MemClient]
PROMPT = "lift the cup hiding the red cube"
RETRY = RetryPolicy(retries=5, base_s=0.02, max_s=0.2)


@pytest.fixture(scope="module")
def observations() -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    return [
        {
            "images": {cam: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for cam in ("front", "wrist")},
            "state": rng.standard_normal(5).astype(np.float32),
            "prompt": PROMPT,
        }
        for _ in range(5)
    ]


def fast_state(client: T2MemClient) -> dict[str, np.ndarray]:
    tensors = load_safetensors(client.snapshot().data)
    tensors.pop("reply", None)
    return tensors


def same_state(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def episode(
    client: T2MemClient,
    observations: list[dict[str, Any]],
    ticks: int = 40,
    after_reset: Callable[[], None] | None = None,
) -> list[np.ndarray]:
    """A 48-frame prefix (frames 8, 24, 40 observed at stride 16) and ``ticks`` act steps with
    fixed noise, then the lane waited for; returns the actions."""
    client.reset(prompt=PROMPT, noise_seed=5)
    if after_reset is not None:
        after_reset()
    demo = [observations[i % len(observations)] for i in range(48)]  # frames 8, 24, 40 at stride 16
    client.observe_demo(demo)
    actions = [client.act(observations[t % len(observations)]) for t in range(ticks)]
    client.wait()
    return actions


def clean_run(make_client: MakeClient, transport: str, observations: list[dict[str, Any]]) -> T2MemClient:
    """The reference: every call in the foreground, no cuts."""
    client = make_client(transport)
    client.reset(prompt=PROMPT, noise_seed=5)
    for i in (8, 24, 40):
        client.observe(observations[i % len(observations)])
    for t in range(40):
        if t % 32 == 0:
            client.infer(observations[t % len(observations)], write=True, noise_seed=5 + t)
        elif t % 16 == 0:
            client.observe(observations[t % len(observations)])
    return client


def test_cut_replies_of_background_writes_are_retried_once_and_leave_the_clean_state(
    make_client: MakeClient, proxy: Any, transport: str, observations: list[dict[str, Any]]
) -> None:
    records: list[CallRecord] = []

    def rearm(record: CallRecord) -> None:  # cut the reply of every step (0 .. 5) once
        records.append(record)
        if record.step is not None and record.step < 5 and record.attempts > 1:
            proxy.armed.set()

    address = f"127.0.0.1:{proxy.port}"
    client = make_client(transport, address=address, retry_policy=RETRY, on_call=rearm)
    assert client.metadata.write_stride == 16  # fetched before any cut
    # 3 prefix Observes (steps 0-2), Act at t = 0 (3), Observe at 16 (4), Act at 32 (5).
    episode(client, observations, after_reset=proxy.armed.set)

    stepped = [r for r in records if r.step is not None]
    assert [(r.step, r.method, r.background) for r in stepped] == [
        (0, "Observe", True), (1, "Observe", True), (2, "Observe", True),
        (3, "Act", False), (4, "Observe", True), (5, "Act", False),
    ]  # fmt: skip
    assert proxy.cuts == 6 and all(r.attempts > 1 and r.replayed for r in stepped)
    reference = clean_run(make_client, transport, observations)
    assert client.snapshot().next_step == reference.snapshot().next_step == 6
    cut_state = fast_state(client)
    assert same_state(cut_state, fast_state(reference))
    reference.observe(observations[0])  # one more write shows: a double write would have differed
    assert not same_state(cut_state, fast_state(reference))


def test_cut_replies_under_latency_hiding_replans_leave_the_clean_state(
    make_client: MakeClient, proxy: Any, transport: str, observations: list[dict[str, Any]]
) -> None:
    records: list[CallRecord] = []

    def rearm(record: CallRecord) -> None:  # cut the reply of every step (0 .. 6) once
        records.append(record)
        if record.step is not None and record.step < 6 and record.attempts > 1:
            proxy.armed.set()

    address = f"127.0.0.1:{proxy.port}"
    client = make_client(transport, address=address, retry_policy=RETRY, on_call=rearm, replan_lead=5)
    assert client.metadata.write_stride == 16
    # Prefix (0-2), Act at t = 0 (3), Observe at 16 (4), the chunk of 32 asked at 27 (5), the write of 32 (6).
    episode(client, observations, after_reset=proxy.armed.set)

    stepped = [r for r in records if r.step is not None]
    assert [(r.step, r.method, r.background) for r in stepped] == [
        (0, "Observe", True), (1, "Observe", True), (2, "Observe", True), (3, "Act", False),
        (4, "Observe", True), (5, "Act", True), (6, "Observe", True),
    ]  # fmt: skip
    assert proxy.cuts == 7 and all(r.attempts > 1 and r.replayed for r in stepped)
    assert client.snapshot().next_step == 7
    reference = clean_run(make_client, transport, observations)  # the same writes, synchronously
    assert same_state(fast_state(client), fast_state(reference))


def test_pipelined_prefix_keeps_the_steps_in_order(
    make_client: MakeClient, transport: str, observations: list[dict[str, Any]]
) -> None:
    records: list[CallRecord] = []
    client = make_client(transport, on_call=records.append, max_in_flight=3)
    client.reset(prompt=PROMPT)
    frames = [observations[i % len(observations)] for i in range(16 * 12)]
    assert len(client.observe_demo(frames)) == 12
    client.wait()
    observes = [r for r in records if r.method == "Observe"]
    assert [r.step for r in observes] == list(range(12))
    assert all(r.background and r.attempts == 1 and not r.replayed and r.wrote for r in observes)

    sequential = make_client(transport)
    sequential.reset(prompt=PROMPT)
    for i in range(8, 16 * 12, 16):
        sequential.observe(frames[i])
    assert client.snapshot().next_step == sequential.snapshot().next_step == 12
    assert same_state(fast_state(client), fast_state(sequential))


def test_replan_lead_writes_the_same_observations_as_the_synchronous_protocol(
    make_client: MakeClient, transport: str, observations: list[dict[str, Any]]
) -> None:
    records: list[CallRecord] = []
    ahead = make_client(transport, replan_lead=5, on_call=records.append)
    actions = episode(ahead, observations, ticks=70)
    synchronous = make_client(transport)
    reference = episode(synchronous, observations, ticks=70)
    # Writes of steps 0, 16, 32, 48, 64 either way (an Observe at a boundary instead of the Act's
    # write), so the memories are equal; the chunks of 32 and 64 were requested at 27 and 59.
    assert same_state(fast_state(ahead), fast_state(synchronous))
    acts = [r for r in records if r.method == "Act"]
    assert [(r.wrote, r.background) for r in acts] == [(True, False), (False, True), (False, True)]
    np.testing.assert_array_equal(np.stack(actions[:32]), np.stack(reference[:32]))  # the same first chunk


def test_a_background_write_refused_by_the_server_surfaces_on_the_next_call(
    make_client: MakeClient, transport: str, observations: list[dict[str, Any]]
) -> None:
    client = make_client(transport)
    client.reset(prompt=PROMPT)
    for _ in range(16):
        client.act(observations[0])
    other = make_client(transport)  # another loop takes steps 1 and 2 of the same episode
    other.episode_id, other.next_step = client.episode_id, 1
    other.observe(observations[1])
    other.observe(observations[2])
    client.act(observations[3])  # t = 16: its Observe of step 1 goes out in the background
    with pytest.raises(WrongStep) as info:
        for _ in range(17, 33):
            client.act(observations[0])  # raised by t = 32 at the latest (the boundary waits)
    assert info.value.details["expected"] == 3 and client.next_step == 1
    other.episode_id = None  # (the episode is ended once, by the fixture)

    with pytest.raises(InvalidArgument, match="observation.images"):
        client.act({**observations[0], "images": {"front": observations[0]["images"]["front"]}})
    assert client.pending == 0  # bad input is refused at once, in the foreground: nothing queued


def test_a_bad_observation_on_a_tick_served_from_the_chunk_is_refused_and_changes_nothing(
    make_client: MakeClient, transport: str, observations: list[dict[str, Any]]
) -> None:
    client = make_client(transport)
    client.reset(prompt=PROMPT, noise_seed=5)
    client.act(observations[0])  # t = 0: the chunk's Act
    client.act(observations[1])  # t = 1: from the chunk, no call
    before = (client.t, client.next_step, client.pending)
    nan_state = {**observations[2], "state": np.full_like(observations[2]["state"], np.nan)}
    one_camera = {**observations[2], "images": {"front": observations[2]["images"]["front"]}}
    for bad, field in ((nan_state, "observation.state"), (one_camera, "observation.images")):
        with pytest.raises(InvalidArgument, match=field):
            client.act(bad)  # t = 2 sends nothing, yet the observation is checked
        assert (client.t, client.next_step, client.pending) == before
    reference = make_client(transport)
    reference.reset(prompt=PROMPT, noise_seed=5)
    expected = [reference.act(observations[i]) for i in range(3)]
    np.testing.assert_array_equal(client.act(observations[2]), expected[2])  # the tick goes on


def test_an_episode_ended_elsewhere_surfaces_as_not_found(
    make_client: MakeClient, transport: str, observations: list[dict[str, Any]]
) -> None:
    client = make_client(transport)
    client.reset(prompt=PROMPT)
    for _ in range(16):
        client.act(observations[0])
    other = make_client(transport)
    other.episode_id = client.episode_id
    other.end()
    client.act(observations[1])  # t = 16: the Observe fails in the background
    with pytest.raises(EpisodeNotFound, match="episode_id"):
        for _ in range(17, 33):
            client.act(observations[0])
    assert client.next_step == 1 and client.t <= 32
