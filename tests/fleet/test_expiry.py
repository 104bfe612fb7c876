"""Idle expiry in a fleet: two real replicas (``t2mem-serve --store --idle-ttl-s``) on one embedded
Redis, called directly (no balancer), so each call lands on the replica the test names.

An episode's keys carry a TTL that every store refreshes; an episode idle past the TTL on its
owner answers ``expired`` on the other replica too (no restore), exactly as the owner itself (the
single-server answer); Reset starts it again; End of an expired episode forgets it; an episode
whose keys are gone from the store is ``not_found``."""

from __future__ import annotations

import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import redis

from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_protos import wire
from t2mem_protos.errors import EpisodeExpired, EpisodeNotFound
from t2mem_server.replication import KEY_MARGIN_S
from t2mem_server.shared_store import SharedStore, Stored, start_embedded

TTL_S = 2.0
KEY_MS = round((TTL_S + KEY_MARGIN_S) * 1e3)


class Fleet:
    def __init__(self, url: str, a: LocalServer, b: LocalServer) -> None:
        self.url, self.a, self.b = url, a, b
        self.shared = SharedStore(url, "test-reader")
        self.redis = redis.Redis.from_url(url)

    def pttl(self, episode_id: str) -> list[int]:
        """Remaining TTL (ms) of the lease, state, tombstone and log keys (-1: none, -2: no key)."""
        return [self.redis.pttl(key) for key in self.shared.keys(episode_id)]

    def wait_expired(self, episode_id: str, timeout_s: float = 60.0) -> None:
        """Until the owner's idle sweep has left the episode's tombstone in the store."""
        deadline = time.monotonic() + timeout_s
        while not self.shared.is_expired(episode_id):
            assert time.monotonic() < deadline, f"{episode_id}: no tombstone after {timeout_s:g} s"
            time.sleep(0.1)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    redis_server, url = start_embedded(str(Path(tmp_path_factory.mktemp("redis")) / "store.db"))
    common = ["--threads", "1", "--store", url, "--idle-ttl-s", str(TTL_S)]
    try:
        with (
            LocalServer.start(args=[*common, "--replica-id", "replica-a"]) as a,
            LocalServer.start(args=[*common, "--replica-id", "replica-b"]) as b,
        ):
            yield Fleet(url, a, b)
    finally:
        redis_server.shutdown()


def observation(client: T2MemClient, seed: int) -> dict[str, Any]:
    meta = client.metadata
    size, dim = meta.cameras[0].height, meta.proprio_dim
    return {
        "images": {
            c.name: np.full((size, size, 3), seed + 7 * i, np.uint8) for i, c in enumerate(meta.cameras)
        },
        "state": np.zeros(dim, np.float32),
        "prompt": "pick the cup",
    }


def attach(address: str, episode_id: str, next_step: int) -> T2MemClient:
    """A client of another replica that goes on with the episode (as after a balancer moved it)."""
    client = T2MemClient(address)
    client.episode_id, client.next_step = episode_id, next_step
    return client


def restores(server: LocalServer) -> float:
    with urllib.request.urlopen(f"{server.http_address}/metrics", timeout=10) as reply:
        text = reply.read().decode()
    (line,) = [x for x in text.splitlines() if x.startswith("t2mem_fleet_restores_total ")]
    return float(line.split()[1])


def test_write_through_sets_the_keys_ttl_and_every_store_refreshes_it(fleet: Fleet) -> None:
    client = T2MemClient(fleet.a.grpc_address)
    obs = observation(client, 1)
    episode = client.reset("exp-ttl")
    lease_ms, state_ms, marker_ms, log_ms = fleet.pttl(episode)
    assert 0 < lease_ms <= KEY_MS and 0 < state_ms <= KEY_MS and marker_ms == log_ms == -2
    for key in fleet.shared.keys(episode)[:2]:
        fleet.redis.persist(key)  # no TTL now: only the next store can set one again
    client.infer(obs, write=True, noise_seed=1)
    client.snapshot()  # admitted once the Act's write-through (its write record) is stored
    assert len(fleet.shared.read(episode).log) == 1
    lease_ms, state_ms, _, log_ms = fleet.pttl(episode)
    assert 0 < lease_ms <= KEY_MS and 0 < state_ms <= KEY_MS and 0 < log_ms <= KEY_MS
    client.end()
    assert fleet.pttl(episode) == [-2, -2, -2, -2]  # End deletes every key
    client.close()


def test_an_idle_episode_expires_on_every_replica_and_reset_starts_it_again(fleet: Fleet) -> None:
    owner = T2MemClient(fleet.a.grpc_address)
    obs = observation(owner, 2)
    episode = owner.reset("exp-idle")
    owner.observe(obs)
    owner.infer(obs, write=True, noise_seed=2)
    assert fleet.shared.stored(episode) is not None
    restored_before = restores(fleet.b)
    fleet.wait_expired(episode)  # replica-a's sweep expired it, idle past the TTL
    assert fleet.shared.read(episode) == Stored(None, 1, ())  # the state left the store with it
    other = attach(fleet.b.grpc_address, episode, owner.next_step)
    with pytest.raises(EpisodeExpired) as elsewhere:
        other.observe(obs)  # replica-b does not hold it: restore-on-miss finds the tombstone
    with pytest.raises(EpisodeExpired) as here:
        owner.observe(obs)  # the owner's own answer: what a single server says
    assert elsewhere.value.message == here.value.message
    assert repr(episode) in here.value.message and f"{TTL_S:g} s idle" in here.value.message
    body = {"episode_id": episode, "step": owner.next_step, "observation": obs}
    reply = httpx.post(
        f"{fleet.b.http_address}/v1/observe",
        content=wire.packb(body),
        headers={"content-type": "application/msgpack"},
        timeout=60,
    )
    assert reply.status_code == 410 and reply.json()["error"]["code"] == "expired"
    assert restores(fleet.b) == restored_before  # nothing was restored
    other.episode_id = None  # not ended first: the Reset is of the expired episode
    assert other.reset(episode) == episode  # Reset of the expired episode: a fresh one, on replica-b
    assert other.next_step == 0
    other.observe(obs)
    data = other.snapshot().data
    assert not fleet.shared.is_expired(episode) and len(fleet.shared.read(episode).log) == 1
    owner.next_step = other.next_step
    assert owner.snapshot().data == data  # replica-a restores the fresh episode, its old expiry gone
    owner.end()
    assert fleet.pttl(episode) == [-2, -2, -2, -2]
    owner.close()
    other.episode_id = None
    other.close()


def test_end_of_an_expired_episode_forgets_it_and_gone_keys_are_not_found(fleet: Fleet) -> None:
    owner = T2MemClient(fleet.a.grpc_address)
    obs = observation(owner, 3)
    expired = owner.reset("exp-end")
    gone = T2MemClient(fleet.a.grpc_address)
    gone.reset("exp-gone")
    gone.observe(obs)
    fleet.redis.delete(*fleet.shared.keys("exp-gone"))  # as when Redis expired its keys, no tombstone
    elsewhere = attach(fleet.b.grpc_address, "exp-gone", gone.next_step)
    with pytest.raises(EpisodeNotFound):
        elsewhere.observe(obs)  # what a single server answers once it forgot the episode
    fleet.wait_expired(expired)
    other = attach(fleet.b.grpc_address, expired, owner.next_step)
    other.end()  # ending an expired episode succeeds, as on a single server, and forgets it
    assert fleet.pttl(expired) == [-2, -2, -2, -2]
    with pytest.raises(EpisodeNotFound):
        attach(fleet.b.grpc_address, expired, 0).observe(obs)
    for client in (owner, gone, elsewhere, other):
        client.episode_id = None
        client.close()
