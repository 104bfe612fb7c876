"""Write-through of a replica's episodes to the fleet's shared store, leases and restore-on-miss.

``Replication`` is the engine's ``Replica`` hook (``t2mem_server.hooks``), given to it at
construction; the engine calls in at these points (all but ``admitted`` from its worker thread,
which owns the session store):

* ``admitted(episode)`` (event loop, before a call is queued): waits until the episode's last
  committed step is stored. So an episode's next call never runs before the state it follows is
  durable, exactly as it never runs before the Act's deferred write landed.
* ``before_call(call, episode)``: the lease. An episode this replica holds at a current epoch
  runs at once (one HGET). Otherwise the replica takes the lease and restores the stored snapshot
  (restore-on-miss; counted); a held copy whose lease another replica took is dropped first
  (a lease loss; counted). Reset and Restore take the lease without reading the stored state.
* ``step_answered(episode, step)``: an Observe/Act reply is about to be sent; its store is due
  (every ``every``-th step) and the episode's next call waits for it.
* ``after_steps(episodes)``: the batch's sessions are released; each due episode's snapshot is
  exported here (worker thread, off the reply path) and written by the writer thread, fenced by
  the lease epoch.
* ``changed(call, episode, then)``: a call that changes the episode from outside the robot loop
  ran (Reset, Restore, SetWrites: ``store_then``; End: ``delete_then``); it is answered by
  ``then`` once stored.
* ``drop_moved()``: the worker is idle (see Expiry below).

``drain`` (after the worker stopped) stores every episode with unstored steps and waits.

Expiry, when the session store has an idle TTL (``--idle-ttl-s``): every store, and every call's
lease check (``SharedStore.touch``), sets the episode's keys to live the TTL plus
``ReplicationConfig.key_margin_s``, so an abandoned episode's snapshot leaves the store. When the
session store expires an episode this replica holds (its idle sweep, seen by ``drop_moved``, or
on a call's admission, seen by ``before_call``), the replica replaces the stored state by a
tombstone (``SharedStore.expire``, queued behind the episode's pending write, fenced by its
epoch); the episode's next call waits for it. A replica whose restore-on-miss finds the tombstone
marks the episode expired in its own session store, which then answers exactly as a single
server does: ``expired`` to every call but Reset and Restore (a fresh episode) and End (succeeds
and forgets it fleet-wide); after the tombstone's retention, or once the keys expired without
one, ``not_found``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Histogram
from redis.exceptions import RedisError

from t2mem_protos.errors import ErrorCode, protocol_error
from t2mem_server.shared_store import KeyTTL, LeaseLost, SharedStore
from t2mem_sessions import Expired, NotFound, SessionStore

log = logging.getLogger("t2mem.server.replication")

STORE_BUCKETS_S = (0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)

# How much longer than the idle TTL an episode's keys live after their last refresh. The keys must
# outlive the episode on its owner until the owner's tombstone lands: the owner expires it within
# one idle sweep (1 s) of the TTL when its worker is idle, later behind a long batch, and the
# tombstone waits in the writer's queue behind pending snapshot writes (a 36 MiB write to a
# remote Redis: tens of ms; a backlog of them under load: seconds). 30 s covers these with room;
# within it, a restore elsewhere answers "expired" by the stored state's own idle time anyway.
KEY_MARGIN_S = 30.0


@dataclass(frozen=True)
class ReplicationConfig:
    every: int = 1  # store every N-th committed step of an episode (and always on drain)
    key_margin_s: float = KEY_MARGIN_S  # the keys' TTL beyond the idle TTL (with an idle TTL)

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"store_every: expected an integer >= 1, got {self.every}")
        if not self.key_margin_s > 0:
            raise ValueError(f"key_margin_s: expected > 0 s, got {self.key_margin_s}")


@dataclass(eq=False)
class _Job:
    episode_id: str
    epoch: int
    kind: str  # "put" (snapshot), "delete" (End), "expire" (tombstone), "touch" (TTL refresh)
    done: concurrent.futures.Future[None]
    snapshot: bytes | None = None
    then: Callable[[BaseException | None], None] | None = None


class Replication:
    def __init__(
        self,
        shared: SharedStore,
        store: SessionStore,
        config: ReplicationConfig,
        registry: CollectorRegistry | None = None,
    ) -> None:
        self.shared = shared
        self.store = store
        self.config = config
        ttl = store.config.idle_ttl_s
        self.key_ttl: KeyTTL | None = (  # None: the session store never expires; nor do the keys
            None if ttl is None else KeyTTL.of(ttl, config.key_margin_s, store.config.expired_retention_ttls)
        )
        self._epochs: dict[str, int] = {}  # episode -> lease epoch held (worker thread)
        self._pending: dict[str, concurrent.futures.Future[None]] = {}  # episode -> its store
        self._due: set[str] = set()  # answered steps whose snapshot is to be exported
        self._dirty: set[str] = set()  # committed steps not stored (every > 1)
        self._touch: set[str] = set()  # answered steps not due: their keys' TTL is refreshed
        self._lock = threading.Lock()
        self._declare_metrics(registry)
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._writer = threading.Thread(target=self._write_loop, name="t2mem-store-writer", daemon=True)
        self._writer.start()

    def _declare_metrics(self, registry: CollectorRegistry | None) -> None:
        self.restores = Counter(
            "t2mem_fleet_restores", "Episodes restored from the shared store", registry=registry
        )
        self.lease_losses = Counter(
            "t2mem_fleet_lease_losses", "Held episodes whose lease another replica took", registry=registry
        )
        self.expirations = Counter(
            "t2mem_fleet_expirations",
            "Idle episodes this replica expired and marked expired in the shared store",
            registry=registry,
        )
        self.store_errors = Counter(
            "t2mem_fleet_store_errors", "Writes to the shared store that failed", registry=registry
        )
        self.write_seconds = Histogram(
            "t2mem_fleet_store_write_seconds",
            "Time to store one snapshot (fenced write)",
            buckets=STORE_BUCKETS_S,
            registry=registry,
        )
        self.export_seconds = Histogram(
            "t2mem_fleet_snapshot_export_seconds",
            "Time to export one snapshot in the worker",
            buckets=STORE_BUCKETS_S,
            registry=registry,
        )

    # -- event loop --------------------------------------------------------------------------

    async def admitted(self, episode_id: str) -> None:
        """Return once the episode's last due store is done (at once when none is pending)."""
        with self._lock:
            pending = self._pending.get(episode_id)
        if pending is not None and not pending.done():
            await asyncio.wrap_future(pending)

    # -- worker thread -----------------------------------------------------------------------

    def before_call(self, call: str, episode_id: str) -> None:
        """Own the episode before ``call`` touches it (see the module docstring). An unreachable
        store fails the call ``unavailable`` (retried by clients and the balancer)."""
        try:
            self._own(call, episode_id)
        except RedisError as exc:
            self.store_errors.inc()
            raise protocol_error(
                ErrorCode.UNAVAILABLE, f"store: expected the shared store to answer, got {type(exc).__name__}"
            ) from None

    def _own(self, call: str, episode_id: str) -> None:
        epoch = self._epochs.get(episode_id)
        held = episode_id in self.store
        ttl = self.key_ttl
        if call in ("reset", "restore"):  # a fresh state: nothing to restore, an expiry is overwritten
            if epoch is None or not self.shared.owns(episode_id, epoch):
                self._epochs[episode_id] = self.shared.acquire(episode_id, read=False, ttl=ttl).epoch
            return
        if held and epoch is not None:
            if self.shared.touch(episode_id, epoch, ttl):
                return
            self.lease_losses.inc()
            log.info("episode %r: lease epoch %d taken over; dropping the local copy", episode_id, epoch)
        if held:
            self.store.end(episode_id)
        elif epoch is not None and self._expired_here(episode_id):
            # Expired here (on this call's admission, or by a sweep drop_moved has not seen): the
            # session store answers "expired"; End keeps the epoch, so its delete forgets the keys.
            if call != "end":
                self._epochs.pop(episode_id)
                self._tombstone(episode_id, epoch)
            return
        self._epochs.pop(episode_id, None)
        lease = self.shared.acquire(episode_id, read=True, ttl=ttl)
        self._epochs[episode_id] = lease.epoch
        if lease.expired:  # expired on its owner (or idle past the TTL in the store): no restore
            self.store.mark_expired(episode_id)
            if call != "end":
                self._epochs.pop(episode_id)
            return
        if lease.state is not None:  # else: unknown everywhere; the call fails "not found"
            self.store.import_snapshot(episode_id, lease.state)
            self.restores.inc()

    def _expired_here(self, episode_id: str) -> bool:
        """Whether the session store answers ``Expired`` for the episode (it holds no state)."""
        try:
            self.store.tier_of(episode_id)
        except Expired:
            return True
        except NotFound:
            return False
        return False

    def _tombstone(self, episode_id: str, epoch: int) -> None:
        """Queue the expired episode's tombstone (behind its pending write); its next call waits."""
        if self.key_ttl is None:
            return
        self._dirty.discard(episode_id)
        self._touch.discard(episode_id)
        done: concurrent.futures.Future[None] = concurrent.futures.Future()
        with self._lock:
            self._pending[episode_id] = done
        self._jobs.put(_Job(episode_id, epoch, "expire", done))

    def drop_moved(self) -> int:
        """Drop the held episodes whose lease another replica took (idle worker; one HGET each), so
        their slots are free before the episodes' next call would find them stale; the ones the
        session store expired are marked expired in the shared store. Returns how many were dropped."""
        dropped = 0
        for ep, epoch in list(self._epochs.items()):
            try:
                if ep not in self.store:  # expired here (or ended): forget the lease
                    self._epochs.pop(ep, None)
                    if self._expired_here(ep):
                        self._tombstone(ep, epoch)
                    continue
                if self.shared.owns(ep, epoch):
                    continue
                self.store.end(ep)
            except Exception as exc:  # the store is unreachable, or the episode just ended
                log.debug("episode %r: not dropped: %s", ep, exc)
                continue
            self._epochs.pop(ep, None)
            self.lease_losses.inc()
            dropped += 1
        return dropped

    def step_answered(self, episode_id: str, step: int) -> None:
        """Observe/Act of ``step`` answered: hold the episode's next call if its store is due."""
        if (step + 1) % self.config.every:
            self._dirty.add(episode_id)
            if self.key_ttl is not None:
                self._touch.add(episode_id)
            return
        self._due.add(episode_id)
        with self._lock:
            self._pending[episode_id] = concurrent.futures.Future()

    def after_steps(self, episode_ids: Iterable[str]) -> None:
        """Export and queue the due episodes among ``episode_ids`` (sessions released)."""
        for ep in dict.fromkeys(episode_ids):
            if ep in self._touch:  # not stored this step: its keys' TTL starts again after it
                self._touch.discard(ep)
                if (epoch := self._epochs.get(ep)) is not None:
                    self._jobs.put(_Job(ep, epoch, "touch", concurrent.futures.Future()))
            if ep not in self._due:
                continue
            self._due.discard(ep)
            with self._lock:
                done = self._pending[ep]
            self._queue(ep, done, None)

    def changed(self, call: str, episode_id: str, then: Callable[[BaseException | None], None]) -> None:
        """A call changed the episode from outside the robot loop: forget it in the store (End) or
        store it now (Reset, Restore, SetWrites); ``then(error)`` once done."""
        if call == "end":
            self.delete_then(episode_id, then)
        else:
            self.store_then(episode_id, then)

    def store_then(self, episode_id: str, then: Callable[[BaseException | None], None]) -> None:
        """Store the episode now (a control call changed it); ``then(error)`` once written."""
        done: concurrent.futures.Future[None] = concurrent.futures.Future()
        with self._lock:
            self._pending[episode_id] = done
        self._queue(episode_id, done, then)

    def delete_then(self, episode_id: str, then: Callable[[BaseException | None], None]) -> None:
        """The episode ended: forget it in the store; ``then(error)`` once done."""
        epoch = self._epochs.pop(episode_id, None)
        self._dirty.discard(episode_id)
        self._touch.discard(episode_id)
        if epoch is None:
            then(None)
            return
        done: concurrent.futures.Future[None] = concurrent.futures.Future()
        with self._lock:
            self._pending[episode_id] = done
        self._jobs.put(_Job(episode_id, epoch, "delete", done, then=then))

    def _queue(
        self,
        episode_id: str,
        done: concurrent.futures.Future[None],
        then: Callable[[BaseException | None], None] | None,
    ) -> None:
        epoch = self._epochs.get(episode_id)
        try:
            started = time.perf_counter()
            snapshot = self.store.export_snapshot(episode_id)
            self.export_seconds.observe(time.perf_counter() - started)
        except Exception as exc:  # the episode is gone (ended, expired): nothing to store
            done.set_result(None)
            if then is not None:
                then(exc)
            return
        if epoch is None:
            epoch = self._epochs[episode_id] = self.shared.acquire(
                episode_id, read=False, ttl=self.key_ttl
            ).epoch
        self._dirty.discard(episode_id)
        self._jobs.put(_Job(episode_id, epoch, "put", done, snapshot, then))

    # -- writer thread -----------------------------------------------------------------------

    def _write_loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            error: BaseException | None = None
            try:
                if job.kind == "delete":
                    self.shared.delete(job.episode_id, job.epoch)
                elif job.kind == "expire":
                    assert self.key_ttl is not None
                    if self.shared.expire(job.episode_id, job.epoch, self.key_ttl):
                        self.expirations.inc()
                elif job.kind == "touch":
                    self.shared.touch(job.episode_id, job.epoch, self.key_ttl)
                else:
                    assert job.snapshot is not None
                    self.write_seconds.observe(
                        self.shared.put(job.episode_id, job.epoch, job.snapshot, self.key_ttl)
                    )
            except LeaseLost as exc:
                self.lease_losses.inc()
                error = exc
            except Exception as exc:  # the store is unreachable: the episode goes on, unstored
                self.store_errors.inc()
                log.warning("episode %r: store write failed: %s", job.episode_id, exc)
                error = exc
            job.done.set_result(None)
            if job.then is not None:
                job.then(error)

    # -- shutdown ----------------------------------------------------------------------------

    def drain(self) -> int:
        """Store every episode with unstored steps, wait for every write; returns how many were
        stored here. Call after the engine's worker stopped (this thread then owns the store)."""
        dirty = sorted(self._dirty)
        for ep in dirty:
            self._queue(ep, concurrent.futures.Future(), None)
        self._jobs.put(None)
        self._writer.join()
        return len(dirty)
