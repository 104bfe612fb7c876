"""A replica's write-through when the store is slow, fails, or holds an unusable state: in process,
``Replication`` over a real ``SessionStore`` of the tiny model, driven in the engine's order, on an
embedded Redis or Valkey reached through a proxy that can slow or cut the connection.

* Slow: calls are refused ``overloaded`` (an episode's next call past its wait; any storing call
  while the backlog is over its bound) before they change anything, and once the store catches up
  every committed step is in it: the state rebuilt from the store is the served one, bit for bit.
* Failing: a write the store failed is not skipped; the episode's next call is ``unavailable``
  and the replica stores its whole state again, which the retry waits for.
* Unusable: a damaged record answers ``state_unusable`` (not ``invalid_argument``) on every call
  until a Reset replaces the state.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
import torch
from prometheus_client import CollectorRegistry

from t2mem.kernels import dispatch
from t2mem.testing import tiny_policy
from t2mem_protos.errors import ErrorCode, Overloaded, StateUnusable, Unavailable
from t2mem_server.engine import Engine
from t2mem_server.hooks import AnnouncedWrite
from t2mem_server.replication import Replication, ReplicationConfig
from t2mem_server.shared_store import SERVERS, SharedStore, start_embedded
from t2mem_server.write_replay import WriteReplay
from t2mem_sessions import SessionStore, StoreConfig


class Proxy:
    """TCP on loopback to the store's unix socket; ``rate`` (bytes/s, None: unlimited) throttles
    what the replica sends, ``cut()`` closes every connection and refuses new ones until ``mend()``."""

    def __init__(self, socket_path: str) -> None:
        self.socket_path, self.rate, self.refusing = socket_path, None, False
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.2)
        self.url = f"redis://127.0.0.1:{self._server.getsockname()[1]}/0"
        self._open: list[socket.socket] = []
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:  # closed by close()
                return
            if self.refusing:
                client.close()
                continue
            upstream = socket.socket(socket.AF_UNIX)
            upstream.connect(self.socket_path)
            self._open += [client, upstream]
            threading.Thread(target=self._pump, args=(client, upstream, True), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, throttled: bool) -> None:
        try:
            while chunk := src.recv(4096):
                if throttled and self.rate:
                    time.sleep(len(chunk) / self.rate)
                dst.sendall(chunk)
        except OSError:
            pass
        for s in (src, dst):
            s.close()

    def cut(self) -> None:
        self.refusing = True
        for s in self._open:
            s.close()
        self._open.clear()

    def mend(self) -> None:
        self.refusing = False

    def close(self) -> None:
        self._stop.set()
        self.cut()
        self._server.close()


@pytest.fixture(scope="module")
def policy():
    torch.set_num_threads(1)
    policy = tiny_policy(0)
    policy.plan_writes("off", max_batch=1)
    return policy


@pytest.fixture(params=SERVERS)
def store_proxy(request, tmp_path: Path) -> Iterator[Proxy]:
    server, url = start_embedded(str(tmp_path / "store.db"), request.param)
    proxy = Proxy(url.removeprefix("unix://"))
    yield proxy
    proxy.close()
    server.shutdown()


class Replica:
    """One replica's session store and write-through, driven as the engine drives them."""

    def __init__(self, policy, url: str, name: str, **config) -> None:
        self.policy = policy
        self.spec = Engine.state_spec(policy)
        self.store = SessionStore(self.spec, policy.init_states(), StoreConfig(max_sessions=8))
        self.registry = CollectorRegistry()
        self.replay = WriteReplay(policy)
        self.replication = Replication(
            SharedStore(url, name, timeout_s=5.0),
            self.store,
            ReplicationConfig(**config),
            registry=self.registry,
            replay=self.replay,
        )
        self.generator = torch.Generator().manual_seed(11)

    def metric(self, name: str, **labels: str) -> float:
        return self.registry.get_sample_value(name, labels) or 0.0

    def admit(self, episode_id: str) -> None:
        asyncio.run(self.replication.admitted(episode_id))

    def reset(self, episode_id: str) -> None:
        self.admit(episode_id)
        self.replication.before_call("reset", episode_id)
        self.store.reset(episode_id)
        done = threading.Event()
        self.replication.store_then(episode_id, lambda _: done.set(), "reset")
        assert done.wait(30)

    def step(self, episode_id: str, act: bool = False, announced: bytes | None = None) -> None:
        """One Observe as the step runner serves it: a real write (K, V drawn here) in place.
        ``act``: an Act's order instead: answered, the write announced (with the reply
        ``announced``, default the one committed), then written and committed."""
        self.admit(episode_id)
        self.replication.before_call("act" if act else "observe", episode_id)
        with self.store.use(episode_id) as session:
            step, states = session.next_step, session.state
            shape = (1, self.spec.heads, self.policy.cfg.memory.num_tokens, self.spec.head_dim)
            keys = [torch.randn(shape, generator=self.generator) for _ in states]
            values = [torch.randn(shape, generator=self.generator) for _ in states]
            path = self.policy.write_path(states, keys)
            reply = f"reply {step}".encode()
            if act:
                self.replication.step_answered(episode_id, step)
                write = AnnouncedWrite(step + 1, announced or reply, True, keys, values, path)
                self.replication.writing(episode_id, write)
            rho = [m.rho for m in self.policy.interface.memory]
            with torch.no_grad():
                dispatch.write_in_place(
                    self.policy.write_plan, states, self.policy.init_states(), keys, values, rho,
                    adaptive=True, mask=None,
                )  # fmt: skip
            session.commit(step, reply)
        if not act:
            self.replication.step_answered(episode_id, step)
        self.replication.wrote(episode_id, keys, values, path)
        self.replication.after_steps([episode_id])

    def next_step(self, episode_id: str) -> int:
        with self.store.use(episode_id) as session:
            return session.next_step

    def assert_stored(self, episode_id: str) -> None:
        """The store's base + log rebuild the served state, bit for bit."""
        self.admit(episode_id)
        stored = self.replication.shared.read(episode_id)
        rebuilt = self.replay.rebuild(self.spec, stored.base, stored.log, key=None, check_reply=None)
        with self.store.use(episode_id) as session:
            assert rebuilt.next_step == session.next_step and rebuilt.reply == session.cached_reply
            for got, served in zip(rebuilt.states, session.state):
                for a, b in zip(got, served):
                    assert torch.equal(a, b)

    def close(self) -> None:
        self.replication.drain()
        self.store.close()


def retried(call, attempts: int = 50) -> None:
    """``call()`` again after ``overloaded``, as the SDK does (here: 0.1 s apart)."""
    for _ in range(attempts - 1):
        try:
            return call()
        except Overloaded:
            time.sleep(0.1)
    return call()


def test_a_slow_store_refuses_calls_overloaded_and_loses_no_step(policy, store_proxy: Proxy) -> None:
    replica = Replica(policy, store_proxy.url, "replica-a", max_backlog_bytes=100 << 10, store_wait_s=0.3)
    episodes = ["slow-0", "slow-1", "slow-2"]
    for ep in episodes:
        replica.reset(ep)
    store_proxy.rate = 32 << 10  # 32 KiB/s: a step's record (about 64 KiB) takes 2 s to send
    replica.step("slow-0")
    with pytest.raises(Overloaded, match="store: expected the episode's last step stored within 0.3 s"):
        replica.admit("slow-0")  # its next call: the record is still on its way
    assert replica.next_step("slow-0") == 1
    replica.step("slow-1")  # another episode still goes: 64 KiB waiting, the bound is 100 KiB
    before = replica.next_step("slow-2")
    with pytest.raises(Overloaded, match="MiB waiting to be written") as refused:
        replica.step("slow-2")  # refused before it ran: nothing changed
    assert refused.value.code is ErrorCode.OVERLOADED and refused.value.retry_after_s == 1
    assert replica.next_step("slow-2") == before
    assert replica.metric("t2mem_fleet_backpressure_total", reason="wait") == 1
    assert replica.metric("t2mem_fleet_backpressure_total", reason="backlog") == 1
    store_proxy.rate = None  # the store catches up; the refused calls, retried, go through
    for ep in episodes:
        for _ in range(2):
            retried(lambda ep=ep: replica.step(ep))
    for ep in episodes:
        replica.assert_stored(ep)
    assert replica.metric("t2mem_fleet_store_errors_total") == 0
    assert replica.metric("t2mem_fleet_stored_steps_total") == 2 + 2 * len(episodes)
    replica.close()


def test_snapshots_every_k_records_leave_a_short_log(policy, store_proxy: Proxy) -> None:
    replica = Replica(policy, store_proxy.url, "replica-a", snapshot_every=3)
    replica.reset("compact")
    for _ in range(8):
        replica.step("compact")
        replica.assert_stored("compact")
    deadline = time.monotonic() + 30
    while replica.metric("t2mem_fleet_compactions_total") < 2:  # after records 3 and 6 (off the path)
        assert time.monotonic() < deadline
        time.sleep(0.05)
    stored = replica.replication.shared.read("compact")
    assert len(stored.log) < 3 and stored.seq == 9  # the Reset's base and 8 records
    assert replica.metric("t2mem_fleet_store_bytes_total", kind="snapshot") > 0
    replica.assert_stored("compact")
    replica.close()


def test_an_acts_record_sent_during_its_write_is_committed_once_and_rebuilds_the_state(
    policy, store_proxy: Proxy
) -> None:
    """An Act's record is staged while its write runs and committed after it: the log is the
    served state bit for bit, no staged record is left, and each record's bytes crossed once. A
    staged record that is not the committed step's (another reply) is not used: the step's own
    record is appended instead."""
    replica = Replica(policy, store_proxy.url, "replica-a", snapshot_every=64)
    replica.reset("staged")
    for _ in range(4):
        replica.step("staged", act=True)
        replica.admit("staged")  # the next call waits for the commit
        replica.assert_stored("staged")
    shared = replica.replication.shared
    raw = redis.Redis.from_url(store_proxy.url)
    assert replica.metric("t2mem_fleet_staged_records_total") == 4
    assert raw.keys(shared.prefix + "staged:*") == []
    stored = shared.read("staged")
    assert replica.metric("t2mem_fleet_store_bytes_total", kind="record") == sum(map(len, stored.log))
    replica.step("staged", act=True, announced=b"a reply the step was not committed with")
    replica.admit("staged")
    replica.assert_stored("staged")
    assert len(raw.keys(shared.prefix + "staged:*")) == 1  # left to expire (STAGED_MS)
    assert replica.metric("t2mem_fleet_staged_records_total") == 4
    assert shared.read("staged").seq == 6  # the Reset's base and 5 records
    replica.close()


def test_a_failed_write_is_stored_again_before_the_episode_goes_on(policy, store_proxy: Proxy) -> None:
    replica = Replica(policy, store_proxy.url, "replica-a", write_retries=1, store_wait_s=30)
    replica.reset("fails")
    replica.step("fails")
    replica.admit("fails")
    store_proxy.rate = 32 << 10  # the next record takes 2 s to send ...
    replica.step("fails")
    store_proxy.cut()  # ... and the store is gone meanwhile (and at the retry)
    replica.admit("fails")  # its store is settled: failed
    store_proxy.rate = None
    assert replica.metric("t2mem_fleet_store_errors_total") == 1
    store_proxy.mend()
    with pytest.raises(Unavailable, match="the store failed .*storing its state again, retry"):
        replica.step("fails")  # refused before it ran
    assert replica.next_step("fails") == 2
    replica.step("fails")  # the retry waits for the whole state stored again, then goes on
    replica.admit("fails")  # its record is stored
    stored = replica.replication.shared.read("fails")
    assert len(stored.log) == 1 and replica.next_step("fails") == 3  # a snapshot of step 2, record 3
    replica.assert_stored("fails")
    replica.close()


def test_an_unusable_stored_state_is_state_unusable_until_a_reset(policy, store_proxy: Proxy) -> None:
    owner = Replica(policy, store_proxy.url, "replica-a")
    other = Replica(policy, store_proxy.url, "replica-b")
    owner.reset("broken")
    owner.step("broken")
    owner.step("broken")
    owner.admit("broken")
    shared = owner.replication.shared
    log_key = shared.keys("broken")[3]
    record = bytearray(shared._redis.lindex(log_key, 1))
    record[-9] ^= 0x20  # a flipped bit in the stored record of step 1
    shared._redis.lset(log_key, 1, bytes(record))
    for _ in range(2):  # the same answer every time, naming the part and the way out
        with pytest.raises(StateUnusable) as err:
            other.step("broken")
        assert err.value.code is ErrorCode.STATE_UNUSABLE
        assert err.value.code.grpc_status.name == "DATA_LOSS" and err.value.code.http_status == 409
        assert "log[1].integrity" in err.value.message and "Reset the episode" in err.value.message
    assert other.metric("t2mem_fleet_unusable_total") == 2 and "broken" not in other.store
    other.reset("broken")  # the way out: a fresh state, stored over the broken one
    other.step("broken")
    other.assert_stored("broken")
    owner.close()
    other.close()
