"""Idle expiry through ``Replication`` itself: two replicas' write-through (each over its own real
``SessionStore``, a tiny state on the CPU, with a clock the test moves) on one embedded Redis.

The engine's calls are made by hand in its order (admission, ``before_call``, the store's
operation, the store write), so both ways an owner learns of an expiry are exercised without
waiting: its idle sweep (``drop_moved``) and a call admitted after the TTL (``before_call``)."""

from __future__ import annotations

import asyncio
import concurrent.futures
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from prometheus_client import CollectorRegistry

from t2mem.memory import init_state
from t2mem_protos.errors import Unavailable
from t2mem_server.replication import Replication, ReplicationConfig
from t2mem_server.shared_store import SharedStore, start_embedded
from t2mem_sessions import Expired, NotFound, SessionStore, StateSpec, StoreConfig
from t2mem_sessions.owners import Principal

TTL_S = 5.0


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class Replica:
    """One replica's session store and write-through, driven as the engine drives them."""

    def __init__(self, url: str, name: str) -> None:
        spec = StateSpec(2, 2, 4, 8, fingerprint="cfg-fleet-expiry")
        generator = torch.Generator().manual_seed(7)
        init = [init_state(2, 4, 8, generator=generator) for _ in range(2)]
        self.clock = Clock()
        self.store = SessionStore(spec, init, StoreConfig(max_sessions=4, idle_ttl_s=TTL_S), clock=self.clock)
        self.registry = CollectorRegistry()
        self.replication = Replication(
            SharedStore(url, name), self.store, ReplicationConfig(), registry=self.registry
        )

    def metric(self, name: str) -> float:
        return self.registry.get_sample_value(name) or 0.0

    def call(self, call: str, episode_id: str, principal: Principal | None = None) -> None:
        """Admit and run one control call or step (made by ``principal``); a change is stored
        before it returns."""
        asyncio.run(self.replication.admitted(episode_id))
        self.store.request_started(episode_id)
        step = None
        try:
            self.replication.before_call(call, episode_id)
            if call == "reset":
                self.store.reset(episode_id, principal=principal)
            elif call == "end":
                self.store.end(episode_id, principal)
            else:  # a step: the session is used and its step committed
                with self.store.use(episode_id, principal) as session:
                    step = session.next_step
                    session.commit(step, b"reply")
        finally:
            self.store.request_finished(episode_id)
        done: concurrent.futures.Future[BaseException | None] = concurrent.futures.Future()
        if call == "end":
            self.replication.delete_then(episode_id, done.set_result)
        elif call == "reset":
            self.replication.store_then(episode_id, done.set_result)
        else:
            assert step is not None
            self.replication.step_answered(episode_id, step)
            self.replication.after_steps([episode_id])
            done.set_result(None)
        assert done.result(30) is None
        asyncio.run(self.replication.admitted(episode_id))

    def close(self) -> None:
        self.replication.drain()
        self.store.close()


@pytest.fixture
def replicas(tmp_path: Path) -> Iterator[tuple[Replica, Replica, SharedStore]]:
    server, url = start_embedded(str(tmp_path / "store.db"))
    a, b = Replica(url, "replica-a"), Replica(url, "replica-b")
    try:
        yield a, b, SharedStore(url, "reader")
    finally:
        a.close()
        b.close()
        server.shutdown()


def test_an_expiry_seen_by_the_owners_sweep_is_expired_on_the_other_replica(replicas) -> None:
    a, b, shared = replicas
    a.call("reset", "ep-swept")
    a.call("observe", "ep-swept")
    assert shared.stored("ep-swept") is not None
    a.clock.now += TTL_S + 1
    assert a.store.expire_idle() == 1
    a.replication.drop_moved()
    asyncio.run(a.replication.admitted("ep-swept"))  # the tombstone is written
    assert shared.is_expired("ep-swept") and shared.stored("ep-swept") is None
    assert a.metric("t2mem_fleet_expirations_total") == 1
    with pytest.raises(Expired):
        b.call("observe", "ep-swept")  # restore-on-miss: the tombstone, not the old state
    assert "ep-swept" not in b.store and b.metric("t2mem_fleet_restores_total") == 0
    b.call("reset", "ep-swept")  # a fresh episode, on either replica
    assert not shared.is_expired("ep-swept") and shared.stored("ep-swept") is not None
    a.call("observe", "ep-swept")  # replica-a restores the fresh episode despite its old expiry
    assert a.metric("t2mem_fleet_restores_total") == 1
    a.call("end", "ep-swept")
    assert shared.epoch("ep-swept") is None and shared.stored("ep-swept") is None


def test_an_expiry_on_admission_marks_the_store_and_end_elsewhere_forgets_it(replicas) -> None:
    a, b, shared = replicas
    a.call("reset", "ep-admitted")
    a.clock.now += TTL_S + 1  # no sweep ran: the next call finds it idle past the TTL
    with pytest.raises(Expired):
        a.call("observe", "ep-admitted")
    asyncio.run(a.replication.admitted("ep-admitted"))
    assert shared.is_expired("ep-admitted") and shared.stored("ep-admitted") is None
    with pytest.raises(Expired):
        b.call("set_writes", "ep-admitted")
    b.call("end", "ep-admitted")  # ending an expired episode succeeds and forgets it everywhere
    assert not shared.is_expired("ep-admitted") and shared.epoch("ep-admitted") is None
    with pytest.raises(NotFound):
        b.call("observe", "ep-admitted")


def test_a_restore_on_miss_keeps_the_owner_of_the_stored_snapshot(replicas) -> None:
    """The owner travels in the stored snapshot: on the other replica the episode is still its
    creator's, and another principal's call there is ``NotFound`` (after the restore, which
    changes nothing of the episode)."""
    a, b, shared = replicas
    alice, bob = Principal("token:aaaaaaaa"), Principal("token:bbbbbbbb")
    a.call("reset", "ep-owned", alice)
    a.call("observe", "ep-owned", alice)
    with pytest.raises(NotFound):
        b.call("observe", "ep-owned", bob)
    assert b.metric("t2mem_fleet_restores_total") == 1
    with b.store.use("ep-owned") as session:
        assert (session.owner, session.next_step) == (alice.name, 1)
    b.call("observe", "ep-owned", alice)  # its owner goes on there
    with pytest.raises(NotFound):
        b.call("end", "ep-owned", bob)
    b.call("end", "ep-owned", alice)
    assert shared.epoch("ep-owned") is None


def test_a_lease_taken_during_a_restore_fails_the_call_unavailable_and_imports_nothing(replicas) -> None:
    """A restore reads the base after taking the lease; if another replica takes it meanwhile, what
    was read may not be the newest state: the call fails ``unavailable`` (a retry restores again)."""
    a, b, shared = replicas
    a.call("reset", "ep-raced")
    a.call("observe", "ep-raced")
    read = b.replication.shared.base

    def base_then_taken(episode_id: str) -> bytes | None:
        stored = read(episode_id)
        a.replication.before_call("observe", episode_id)  # replica-a takes the lease back meanwhile
        return stored

    b.replication.shared.base = base_then_taken
    with pytest.raises(Unavailable, match="during its restore"):
        b.call("observe", "ep-raced")
    assert "ep-raced" not in b.store and b.metric("t2mem_fleet_restores_total") == 0
    b.replication.shared.base = read
    b.call("observe", "ep-raced")  # the retry restores the newest state
    with b.store.use("ep-raced") as session:
        assert session.next_step == 2
    assert b.metric("t2mem_fleet_restores_total") == 1
