"""Write-through of a replica's episodes to the fleet's shared store, leases and restore-on-miss.

``Replication`` is the engine's ``Replica`` hook (``t2mem_server.hooks``), given to it at
construction; the engine calls in at these points (all but ``admitted`` from its worker thread,
which owns the session store):

* ``admitted(episode)`` (event loop, before a call is queued): waits until the episode's last
  committed step is stored, at most ``ReplicationConfig.store_wait_s`` (then ``overloaded``:
  retry later; the step stays queued for the store). So an episode's next call never runs before
  the state it follows is durable, exactly as it never runs before the Act's deferred write landed.
* ``before_call(call, episode)``: the lease. An episode this replica holds at a current epoch
  runs at once (one round trip). Otherwise the replica takes the lease and restores the stored
  state (restore-on-miss; counted); a held copy whose lease another replica took is dropped first
  (a lease loss; counted). Reset and Restore take the lease without reading the stored state. A
  stored state that cannot be restored fails the call ``state_unusable`` (every call but Reset,
  Restore and End, until one of them replaces it). Then backpressure (below).
* ``step_answered(episode, step)``: an Observe/Act reply is about to be sent; its store is due
  (every ``every``-th step) and the episode's next call waits for it.
* ``writing(episode, write)``: an Act's deferred write is about to run (``AnnouncedWrite``); a
  due step's record is encoded and sent ahead (``SharedStore.stage``) by the stager thread while
  the write runs, so the store's share of the critical path is the commit (one small script),
  not the record's 2.25 MiB.
* ``wrote(episode, keys, values, path)``: the step's memory write landed; its bindings are kept
  for the step's record.
* ``after_steps(episodes)``: the batch's sessions are released; each due episode's record (or
  snapshot) is queued here (worker thread, off the reply path) and written by the writer thread,
  fenced by the lease epoch.
* ``changed(call, episode, then)``: a call that changes the episode from outside the robot loop
  ran (Reset, Restore, SetWrites: ``store_then``; End: ``delete_then``); it is answered by
  ``then`` once stored.
* ``drop_moved()``: the worker is idle (see Expiry below).

``drain`` (after the worker stopped) stores every episode with unstored steps (and a full
snapshot of every episode with a write log), and waits.

What a step stores: write-through proportional to the step. With a ``WriteReplay`` (the server's
default) and ``every == 1``, a committed step appends one write record to the episode's log in
the store (``t2mem_sessions.writelog``: its bindings K, V, 2.25 MiB at the reference size, and its
protocol data), and every ``snapshot_every`` records a full snapshot (36.35 MiB) is written off
the critical path by the compactor thread: the worker only copies the state out
(``SessionStore.stage_snapshot``); the compactor waits for the last record it covers, computes
the tag and stores it, fenced and ordered by sequence number (``t2mem_server.shared_store``), and
the records it covers leave the log. Restore = the base + a replay of the log
(``t2mem_server.write_replay``), bit for bit where the recorded kernel runs. A Reset stores a
reset record (W0 and the protocol data, a few hundred bytes), Restore and SetWrites a full
snapshot. Without a replay, or with ``every > 1``, every stored step is a full snapshot.

Backpressure: when the store cannot keep up, nothing is lost and nothing is silently unstored.
A call that would add to the store (Observe, Act, Reset, Restore, SetWrites) is refused
``overloaded`` (before it runs: nothing changes) while more than ``max_backlog_bytes`` wait to
be written, or while the episode's log holds ``max_log`` records (``2 × snapshot_every``: its
snapshots are not being stored); an episode's next call waits at most ``store_wait_s`` for its
last step's store, then ``overloaded`` (``t2mem_fleet_backpressure_total{reason}``). A write the
store refuses or fails (after ``write_retries`` retries) is never skipped over: the episode's
next call fails ``unavailable`` and the replica stores its whole state again (a snapshot covering
every record), which the retried call waits for.

Expiry, when the session store has an idle TTL (``--idle-ttl-s``): every store, and every call's
lease check (``SharedStore.touch``), sets the episode's keys to live the TTL plus
``ReplicationConfig.key_margin_s``, so an abandoned episode's state leaves the store. When the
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
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from prometheus_client import CollectorRegistry, Counter, Histogram
from redis.exceptions import RedisError

from t2mem_protos.errors import ErrorCode, protocol_error
from t2mem_server.hooks import AnnouncedWrite
from t2mem_server.shared_store import KeyTTL, Lease, LeaseLost, LogGap, SharedStore
from t2mem_sessions import Expired, NotFound, SessionStore, SnapshotMismatch
from t2mem_sessions.snapshot import StagedSnapshot
from t2mem_sessions.writelog import encode_reset, encode_step

if TYPE_CHECKING:
    from t2mem_server.write_replay import WriteReplay

log = logging.getLogger("t2mem.server.replication")

STORE_BUCKETS_S = (0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)

# How much longer than the idle TTL an episode's keys live after their last refresh. The keys must
# outlive the episode on its owner until the owner's tombstone lands: the owner expires it within
# one idle sweep (1 s) of the TTL when its worker is idle, later behind a long batch, and the
# tombstone waits in the writer's queue behind pending writes (a 36 MiB snapshot to a remote
# store: tens of ms; a backlog of them under load: seconds). 30 s covers these with room;
# within it, a restore elsewhere answers "expired" by the stored state's own idle time anyway.
KEY_MARGIN_S = 30.0
SNAPSHOT_EVERY = 32  # records between full snapshots (README "Serving a fleet": why 32)
MAX_COMPACTIONS = 2  # snapshots staged for the compactor at once (each one state's bytes)
_MIB = 1 << 20
STORE_CALLS = frozenset({"observe", "act", "reset", "restore", "set_writes"})  # calls that store

Then = Callable[[BaseException | None], None]


@dataclass(frozen=True)
class ReplicationConfig:
    every: int = 1  # store every N-th committed step of an episode (and always on drain)
    key_margin_s: float = KEY_MARGIN_S  # the keys' TTL beyond the idle TTL (with an idle TTL)
    snapshot_every: int = SNAPSHOT_EVERY  # write records between full snapshots (the log's length)
    max_backlog_bytes: int = 512 * _MIB  # bytes waiting for the store before calls are refused
    store_wait_s: float = 10.0  # an episode's next call waits this long for its last store
    write_retries: int = 3  # retries of a failed store write (0.1, 0.2, 0.4 s apart)
    store_timeout_s: float = 10.0  # the longest one store command may take
    replay_threads: int | None = None  # a restore's replay threads (None: every usable CPU)

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"store_every: expected an integer >= 1, got {self.every}")
        if not self.key_margin_s > 0:
            raise ValueError(f"key_margin_s: expected > 0 s, got {self.key_margin_s}")
        if self.snapshot_every < 1:
            raise ValueError(f"snapshot_every: expected an integer >= 1, got {self.snapshot_every}")
        if self.max_backlog_bytes < 1:
            raise ValueError(f"max_backlog_bytes: expected >= 1, got {self.max_backlog_bytes}")
        for name in ("store_wait_s", "store_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0 s, got {getattr(self, name)}")
        if self.write_retries < 0:
            raise ValueError(f"write_retries: expected >= 0, got {self.write_retries}")

    @property
    def max_log(self) -> int:
        """Records an episode's log may hold before its steps are refused (its snapshots lag)."""
        return 2 * self.snapshot_every


@dataclass
class _Step:
    """A committed step's record, encoded (copy and hash) by the writer thread."""

    next_step: int
    reply: bytes | None
    writes_enabled: bool
    path: str = "none"
    keys: Sequence[torch.Tensor] | None = None
    values: Sequence[torch.Tensor] | None = None


def _same_step(staged: _Step, step: _Step) -> bool:
    """Whether a staged record is the committed step's: the same protocol data and write path,
    and a write that landed (its bindings are the ones ``wrote`` reported, the same tensors)."""
    return step.keys is not None and (staged.next_step, staged.reply, staged.writes_enabled, staged.path) == (
        step.next_step,
        step.reply,
        step.writes_enabled,
        step.path,
    )


@dataclass(eq=False)
class _Job:
    episode_id: str
    epoch: int
    kind: str  # "base" (a snapshot or reset record), "record", "delete", "expire", "touch"
    done: concurrent.futures.Future[None]
    seq: int = 0  # base / record: its sequence number (0: a base after everything stored)
    base: bytes | bytearray | StagedSnapshot | None = None
    step: _Step | None = None
    nbytes: int = 0  # counted in the backlog until written
    then: Then | None = None
    steps: int = 0  # committed steps this job stores (for the per-step figures)
    started: float = field(default_factory=time.perf_counter)  # when the worker began storing it
    staged: concurrent.futures.Future[tuple[bytearray, bool]] | None = None  # record: sent ahead
    after: concurrent.futures.Future[None] | None = None  # compaction: the last record it covers
    label: str = "snapshot"  # a base's kind in t2mem_fleet_store_bytes: snapshot, reset


class Replication:
    def __init__(
        self,
        shared: SharedStore,
        store: SessionStore,
        config: ReplicationConfig,
        registry: CollectorRegistry | None = None,
        replay: WriteReplay | None = None,
    ) -> None:
        self.shared = shared
        self.store = store
        self.config = config
        self.replay = replay
        self.logged = replay is not None and config.every == 1  # else: every stored step a snapshot
        ttl = store.config.idle_ttl_s
        self.key_ttl: KeyTTL | None = (  # None: the session store never expires; nor do the keys
            None if ttl is None else KeyTTL.of(ttl, config.key_margin_s, store.config.expired_retention_ttls)
        )
        self._key = store.config.snapshot_key
        self._init_state()
        self._declare_metrics(registry)
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._compactions: queue.Queue[_Job | None] = queue.Queue()
        self._writer = threading.Thread(target=self._write_loop, name="t2mem-store-writer", daemon=True)
        self._compactor = threading.Thread(
            target=self._compact_loop, name="t2mem-store-compactor", daemon=True
        )
        self._stager = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="t2mem-store-stager")
        self._writer.start()
        self._compactor.start()

    def _init_state(self) -> None:
        # worker thread
        self._epochs: dict[str, int] = {}  # episode -> lease epoch held
        self._seq: dict[str, int] = {}  # episode -> sequence number of its last record / base queued
        self._bindings: dict[str, tuple[Sequence[torch.Tensor], Sequence[torch.Tensor], str]] = {}
        self._due: set[str] = set()  # answered steps whose store is to be queued
        self._dirty: set[str] = set()  # committed steps not stored (every > 1)
        self._touch: set[str] = set()  # answered steps not due: their keys' TTL is refreshed
        self._staged: dict[str, tuple[int, _Step, concurrent.futures.Future[tuple[bytearray, bool]]]] = {}
        # shared with the writer and compactor threads (under _lock)
        self._lock = threading.Lock()
        self._pending: dict[str, concurrent.futures.Future[None]] = {}  # episode -> its last store
        self._based: dict[str, int] = {}  # episode -> sequence number of its stored base
        self._failed: dict[str, str] = {}  # episode -> why its last store failed
        self._compacting: set[str] = set()
        self._backlog = 0  # bytes queued, not yet written

    def _declare_metrics(self, registry: CollectorRegistry | None) -> None:
        def counter(name: str, text: str, labels: Sequence[str] = ()) -> Counter:
            return Counter(name, text, labels, registry=registry)

        self.restores = counter("t2mem_fleet_restores", "Episodes restored from the shared store")
        self.lease_losses = counter(
            "t2mem_fleet_lease_losses", "Held episodes whose lease another replica took"
        )
        self.expirations = counter(
            "t2mem_fleet_expirations",
            "Idle episodes this replica expired and marked expired in the shared store",
        )
        self.store_errors = counter("t2mem_fleet_store_errors", "Writes to the shared store that failed")
        self.unusable = counter(
            "t2mem_fleet_unusable", "Restores refused: the stored state could not be used"
        )
        self.store_bytes = counter(
            "t2mem_fleet_store_bytes", "Bytes written to the shared store, by kind", ["kind"]
        )  # kind: record, snapshot, reset
        self.stored_steps = counter(
            "t2mem_fleet_stored_steps", "Committed steps stored (a record or a snapshot)"
        )
        self.compactions = counter("t2mem_fleet_compactions", "Full snapshots stored by the compactor")
        self.replayed = counter("t2mem_fleet_replayed_records", "Write records replayed by restores")
        self.committed_staged = counter(
            "t2mem_fleet_staged_records", "Act records sent during their write and committed after it"
        )
        self.backpressure = counter(
            "t2mem_fleet_backpressure",
            "Calls refused overloaded: the store does not keep up, by reason",
            ["reason"],
        )  # reason: backlog, log, wait
        self._declare_histograms(registry)

    def _declare_histograms(self, registry: CollectorRegistry | None) -> None:
        def histogram(name: str, text: str) -> Histogram:
            return Histogram(name, text, buckets=STORE_BUCKETS_S, registry=registry)

        self.write_seconds = histogram("t2mem_fleet_store_write_seconds", "Time of one store write (fenced)")
        self.export_seconds = histogram(
            "t2mem_fleet_snapshot_export_seconds", "Worker time to export or stage one snapshot"
        )
        self.wait_seconds = histogram(
            "t2mem_fleet_store_wait_seconds",
            "Per stored step: from the worker queuing its store to the store being written "
            "(what the episode's next call waits)",
        )
        self.replay_seconds = histogram("t2mem_fleet_restore_seconds", "Time to rebuild one restored state")

    # -- event loop --------------------------------------------------------------------------

    async def admitted(self, episode_id: str) -> None:
        """Return once the episode's last due store is done (at once when none is pending); past
        ``store_wait_s``, ``overloaded`` (the store stays queued; a retry waits for it again)."""
        with self._lock:
            pending = self._pending.get(episode_id)
        if pending is None or pending.done():
            return
        try:
            await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(pending)), self.config.store_wait_s)
        except asyncio.TimeoutError:
            self.backpressure.labels("wait").inc()
            raise protocol_error(
                ErrorCode.OVERLOADED,
                f"store: expected the episode's last step stored within {self.config.store_wait_s:g} s, "
                "it is still waiting for the store; retry later",
                retry_after_s=1,
                field="store",
            ) from None

    # -- worker thread: ownership ------------------------------------------------------------

    def before_call(self, call: str, episode_id: str) -> None:
        """Own the episode before ``call`` touches it, and check the store keeps up (see the
        module docstring). An unreachable store fails the call ``unavailable`` (retried by clients
        and the balancer)."""
        try:
            self._restore_failed(episode_id)
            self._own(call, episode_id)
        except RedisError as exc:
            self.store_errors.inc()
            raise protocol_error(
                ErrorCode.UNAVAILABLE, f"store: expected the shared store to answer, got {type(exc).__name__}"
            ) from None
        if call in STORE_CALLS:
            self._check_room(episode_id)

    def _own(self, call: str, episode_id: str) -> None:
        epoch = self._epochs.get(episode_id)
        held = episode_id in self.store
        ttl = self.key_ttl
        if call in ("reset", "restore"):  # a fresh state: nothing to restore, an expiry is overwritten
            if epoch is None or not self.shared.owns(episode_id, epoch):
                self._took(episode_id, self.shared.acquire(episode_id, read=False, ttl=ttl))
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
                self._forget(episode_id)
                self._tombstone(episode_id, epoch)
            return
        self._forget(episode_id)
        lease = self.shared.acquire(episode_id, read=True, ttl=ttl)
        self._took(episode_id, lease)
        if lease.expired:  # expired on its owner (or idle past the TTL in the store): no restore
            self.store.mark_expired(episode_id)
            if call != "end":
                self._forget(episode_id)
            return
        if lease.has_base or lease.records:  # else: unknown everywhere; the call fails "not found"
            self._restore(call, episode_id, lease)

    def _took(self, episode_id: str, lease: Lease) -> None:
        self._epochs[episode_id] = lease.epoch
        self._seq[episode_id] = lease.seq
        with self._lock:
            self._based[episode_id] = lease.base_seq

    def _forget(self, episode_id: str) -> None:
        """The replica no longer holds the episode's lease (its local bookkeeping goes)."""
        self._epochs.pop(episode_id, None)
        self._seq.pop(episode_id, None)
        self._bindings.pop(episode_id, None)
        with self._lock:
            self._based.pop(episode_id, None)

    def _restore(self, call: str, episode_id: str, lease: Lease) -> None:
        """The stored base (and log) into the session store; ``state_unusable`` if refused. The
        log's records are read while the ones before them replay (``SharedStore.log_records``)."""
        started = time.perf_counter()
        try:
            self._import_stored(episode_id, lease)
        except LeaseLost:
            self._forget(episode_id)
            raise protocol_error(
                ErrorCode.UNAVAILABLE,
                f"store: another replica took the lease of episode {episode_id!r} during its restore; retry",
                field="store",
                call=call,
            ) from None
        except SnapshotMismatch as exc:
            self.unusable.inc()
            log.warning("episode %r: stored state unusable: %s", episode_id, exc.message)
            reason = exc.message.removeprefix("data: ")
            raise protocol_error(
                ErrorCode.STATE_UNUSABLE,
                f"store: the stored state of episode {episode_id!r} cannot be restored ({reason}); "
                "Reset the episode (or Restore a snapshot of it) to go on",
                field="store",
                call=call,
            ) from None
        self.replay_seconds.observe(time.perf_counter() - started)
        self.restores.inc()

    def _import_stored(self, episode_id: str, lease: Lease) -> None:
        """Read the base, replay the log on it, import the result (``SnapshotMismatch`` if
        refused, ``LeaseLost`` if another replica took the lease meanwhile)."""
        base = self.shared.base(episode_id)
        if base is None:
            raise SnapshotMismatch([("base", "a stored snapshot before the write log", None)])
        if self.replay is not None:
            records = self.shared.log_records(episode_id, lease)
            snapshot = self.replay.rebuild(
                self.store.spec, base, records, key=self._key, check_reply=self.store.reply_check
            )
            self._still_owned(episode_id, lease)
            self.store.import_decoded(episode_id, snapshot)
            self.replayed.inc(lease.records)
        elif lease.records:
            raise SnapshotMismatch([("log", "no write records (this replica replays none)", lease.records)])
        else:
            self._still_owned(episode_id, lease)
            self.store.import_snapshot(episode_id, base)

    def _still_owned(self, episode_id: str, lease: Lease) -> None:
        """``LeaseLost`` unless ``lease`` is still current: what was read is then its own."""
        if not self.shared.owns(episode_id, lease.epoch):
            raise LeaseLost(episode_id, lease.epoch)

    def _expired_here(self, episode_id: str) -> bool:
        """Whether the session store answers ``Expired`` for the episode (it holds no state)."""
        try:
            self.store.tier_of(episode_id)
        except Expired:
            return True
        except NotFound:
            return False
        return False

    def _restore_failed(self, episode_id: str) -> None:
        """The episode's last store failed: queue its whole state again (a base covering every
        record) and fail this call ``unavailable``; its retry waits for that store."""
        with self._lock:
            reason = self._failed.pop(episode_id, None)
        if reason is None or episode_id not in self._epochs or episode_id not in self.store:
            return
        done: concurrent.futures.Future[None] = concurrent.futures.Future()
        with self._lock:
            self._pending[episode_id] = done
        self._queue_base(episode_id, done, None, "snapshot")
        raise protocol_error(
            ErrorCode.UNAVAILABLE,
            f"store: expected the episode's last step stored, the store failed ({reason}); "
            "storing its state again, retry",
            retry_after_s=0.5,
            field="store",
        )

    def _check_room(self, episode_id: str) -> None:
        """Backpressure: ``overloaded`` while the store does not keep up (module docstring)."""
        with self._lock:
            backlog = self._backlog
        limit = self.config.max_backlog_bytes
        if backlog > limit:
            self.backpressure.labels("backlog").inc()
            raise protocol_error(
                ErrorCode.OVERLOADED,
                f"store: expected at most {limit / _MIB:g} MiB waiting to be written, got "
                f"{backlog / _MIB:.1f} MiB; retry later",
                retry_after_s=1,
                field="store",
            )
        if not self.logged or episode_id not in self._seq:
            return
        records = self._log_length(episode_id)
        if records >= self.config.snapshot_every:
            self._compact(episode_id)
        if records >= self.config.max_log:
            self.backpressure.labels("log").inc()
            raise protocol_error(
                ErrorCode.OVERLOADED,
                f"store: expected at most {self.config.max_log} write records of the episode before its "
                f"snapshot is stored, got {records}; retry later",
                retry_after_s=1,
                field="store",
            )

    def _log_length(self, episode_id: str) -> int:
        with self._lock:
            based = self._based.get(episode_id, 0)
        return self._seq.get(episode_id, 0) - based

    def _tombstone(self, episode_id: str, epoch: int) -> None:
        """Queue the expired episode's tombstone (behind its pending write); its next call waits."""
        if self.key_ttl is None:
            return
        self._dirty.discard(episode_id)
        self._touch.discard(episode_id)
        done: concurrent.futures.Future[None] = concurrent.futures.Future()
        with self._lock:
            self._pending[episode_id] = done
        self._put(_Job(episode_id, epoch, "expire", done))

    def drop_moved(self) -> int:
        """Drop the held episodes whose lease another replica took (idle worker; one HGET each), so
        their slots are free before the episodes' next call would find them stale; the ones the
        session store expired are marked expired in the shared store. Returns how many were dropped."""
        dropped = 0
        for ep, epoch in list(self._epochs.items()):
            try:
                if ep not in self.store:  # expired here (or ended): forget the lease
                    self._forget(ep)
                    if self._expired_here(ep):
                        self._tombstone(ep, epoch)
                    continue
                if self.shared.owns(ep, epoch):
                    continue
                self.store.end(ep)
            except Exception as exc:  # the store is unreachable, or the episode just ended
                log.debug("episode %r: not dropped: %s", ep, exc)
                continue
            self._forget(ep)
            self.lease_losses.inc()
            dropped += 1
        return dropped

    # -- worker thread: stores ---------------------------------------------------------------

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

    def writing(self, episode_id: str, write: AnnouncedWrite) -> None:
        """An Act's write is about to run: if its step's store is due, the step's record goes to
        the store now, staged, on the stager thread. The step's record job commits it
        (``after_steps``) if the step is committed as announced."""
        if not self.logged or episode_id not in self._due or (epoch := self._epochs.get(episode_id)) is None:
            return
        cached = write.reply if isinstance(write.reply, bytes) else None
        step = _Step(write.next_step, cached, write.writes_enabled, write.path, write.keys, write.values)
        seq = self._seq.get(episode_id, 0) + 1
        self._staged[episode_id] = (seq, step, self._stager.submit(self._stage, episode_id, epoch, seq, step))

    def _stage(self, episode_id: str, epoch: int, seq: int, step: _Step) -> tuple[bytearray, bool]:
        """Stager thread: the record encoded and sent ahead; (its bytes, whether it was staged)."""
        record = self._encode(step)
        try:
            self.shared.stage(episode_id, epoch, seq, record)
        except RedisError as exc:  # the commit appends the record itself
            log.debug("episode %r: record %d not staged: %s", episode_id, seq, exc)
            return record, False
        self.store_bytes.labels("record").inc(len(record))
        return record, True

    def _encode(self, step: _Step) -> bytearray:
        """The step's write record (its bindings copied and tagged: ``t2mem_sessions.writelog``)."""
        assert self.replay is not None
        return encode_step(
            self.store.spec, self.replay.writer, step.next_step, step.reply, step.writes_enabled, step.path,
            step.keys, step.values, key=self._key,
        )  # fmt: skip

    def wrote(
        self, episode_id: str, keys: Sequence[torch.Tensor], values: Sequence[torch.Tensor], path: str
    ) -> None:
        """The step's write landed: keep its bindings for its record (``after_steps``)."""
        if self.logged:
            self._bindings[episode_id] = (keys, values, path)

    def after_steps(self, episode_ids: Iterable[str]) -> None:
        """Queue the store of each due episode among ``episode_ids`` (sessions released)."""
        for ep in dict.fromkeys(episode_ids):
            bindings = self._bindings.pop(ep, None)
            if ep in self._touch:  # not stored this step: its keys' TTL starts again after it
                self._touch.discard(ep)
                if (epoch := self._epochs.get(ep)) is not None:
                    self._put(_Job(ep, epoch, "touch", concurrent.futures.Future()))
            if ep not in self._due:
                continue
            self._due.discard(ep)
            with self._lock:
                done = self._pending[ep]
            if self.logged:
                self._queue_record(ep, done, bindings)
            else:
                self._queue_base(ep, done, None, "snapshot", steps=1)

    def changed(self, call: str, episode_id: str, then: Then) -> None:
        """A call changed the episode from outside the robot loop: forget it in the store (End) or
        store it now (Reset, Restore, SetWrites); ``then(error)`` once done."""
        if call == "end":
            self.delete_then(episode_id, then)
        else:
            self.store_then(episode_id, then, "reset" if call == "reset" and self.replay else "snapshot")

    def store_then(self, episode_id: str, then: Then, kind: str = "snapshot") -> None:
        """Store the episode now (a control call changed it; ``kind`` ``reset``: its state is W0);
        ``then(error)`` once written."""
        done: concurrent.futures.Future[None] = concurrent.futures.Future()
        with self._lock:
            self._pending[episode_id] = done
        self._queue_base(episode_id, done, then, kind)

    def delete_then(self, episode_id: str, then: Then) -> None:
        """The episode ended: forget it in the store; ``then(error)`` once done."""
        epoch = self._epochs.get(episode_id)
        self._forget(episode_id)
        self._dirty.discard(episode_id)
        self._touch.discard(episode_id)
        if epoch is None:
            then(None)
            return
        done: concurrent.futures.Future[None] = concurrent.futures.Future()
        with self._lock:
            self._pending[episode_id] = done
        self._put(_Job(episode_id, epoch, "delete", done, then=then))

    def _epoch_of(self, episode_id: str) -> int:
        epoch = self._epochs.get(episode_id)
        if epoch is None:  # held without a lease (not through before_call): take one
            self._took(episode_id, self.shared.acquire(episode_id, read=False, ttl=self.key_ttl))
            epoch = self._epochs[episode_id]
        return epoch

    def _queue_record(
        self,
        episode_id: str,
        done: concurrent.futures.Future[None],
        bindings: tuple[Sequence[torch.Tensor], Sequence[torch.Tensor], str] | None,
    ) -> None:
        """The step's record for the writer (encoded there, or committed there if staged as this
        step is: ``writing``), then a compaction if one is due."""
        started = time.perf_counter()
        staged = self._staged.pop(episode_id, None)
        try:
            with self.store.use(episode_id) as session:
                reply = session.cached_reply if isinstance(session.cached_reply, bytes) else None
                step = _Step(session.next_step, reply, session.writes_enabled)
            epoch = self._epoch_of(episode_id)
        except Exception as exc:  # the episode is gone (ended, expired), or the store is down
            log.debug("episode %r: no record stored: %s", episode_id, exc)
            done.set_result(None)
            return
        nbytes = len(reply or b"")
        if bindings is not None:
            step.keys, step.values, step.path = bindings
            nbytes += sum(k.numel() * k.element_size() * 2 for k in step.keys)
        seq = self._seq[episode_id] = self._seq.get(episode_id, 0) + 1
        job = _Job(episode_id, epoch, "record", done, seq, step=step, nbytes=nbytes, steps=1, started=started)
        if staged is not None and staged[0] == seq and _same_step(staged[1], step):
            job.staged = staged[2]
        self._put(job)
        if self._log_length(episode_id) >= self.config.snapshot_every:
            self._compact(episode_id)

    def _queue_base(
        self,
        episode_id: str,
        done: concurrent.futures.Future[None],
        then: Then | None,
        kind: str,
        steps: int = 0,
    ) -> None:
        """A base covering everything stored so far (a snapshot, or a reset record) for the writer."""
        started = time.perf_counter()
        try:
            if kind == "reset":
                assert self.replay is not None
                with self.store.use(episode_id) as session:
                    reply = session.cached_reply if isinstance(session.cached_reply, bytes) else None
                    base: bytearray | StagedSnapshot = encode_reset(
                        self.store.spec, self.replay.writer, session.next_step, reply, session.writes_enabled,
                        key=self._key, principal=session.owner,
                    )  # fmt: skip
            else:
                base = self.store.stage_snapshot(episode_id)
                self.export_seconds.observe(time.perf_counter() - started)
            epoch = self._epoch_of(episode_id)
        except Exception as exc:  # the episode is gone (ended, expired): nothing to store
            done.set_result(None)
            if then is not None:
                then(exc)
            return
        nbytes = base.nbytes if isinstance(base, StagedSnapshot) else len(base)
        seq = self._seq[episode_id] = self._seq.get(episode_id, 0) + 1
        self._dirty.discard(episode_id)
        job = _Job(episode_id, epoch, "base", done, seq, base, nbytes=nbytes, then=then, steps=steps)
        job.started, job.label = started, kind
        self._put(job)

    def _compact(self, episode_id: str) -> None:
        """Stage a full snapshot of the episode for the compactor, if it has room (else later)."""
        with self._lock:
            if episode_id in self._compacting or len(self._compacting) >= MAX_COMPACTIONS:
                return
            self._compacting.add(episode_id)
            after = self._pending.get(episode_id)
        started = time.perf_counter()
        try:
            staged = self.store.stage_snapshot(episode_id)
            epoch = self._epochs[episode_id]
        except Exception as exc:
            log.debug("episode %r: no snapshot staged: %s", episode_id, exc)
            with self._lock:
                self._compacting.discard(episode_id)
            return
        self.export_seconds.observe(time.perf_counter() - started)
        job = _Job(episode_id, epoch, "base", concurrent.futures.Future(), self._seq[episode_id], staged)
        job.nbytes, job.after = staged.nbytes, after
        with self._lock:
            self._backlog += job.nbytes
        self._compactions.put(job)

    def _put(self, job: _Job) -> None:
        with self._lock:
            self._backlog += job.nbytes
        self._jobs.put(job)

    # -- writer and compactor threads --------------------------------------------------------

    def _write_loop(self) -> None:
        while (job := self._jobs.get()) is not None:
            error: BaseException | None = None
            try:
                self._retrying(job, self._write)
            except LeaseLost as exc:
                self.lease_losses.inc()
                error = exc
            except Exception as exc:  # never skipped over: the episode's next call stores it again
                self.store_errors.inc()
                log.warning("episode %r: store write failed: %s", job.episode_id, exc)
                error = exc
                if job.kind in ("record", "base"):
                    with self._lock:
                        self._failed[job.episode_id] = f"{type(exc).__name__}: {exc}"
            self._settle(job)
            if job.then is not None:
                job.then(error)

    def _retrying(self, job: _Job, write: Callable[[_Job], Any]) -> Any:
        """``write(job)``, again after a failure of the store (not a fence), ``write_retries`` times."""
        for attempt in range(self.config.write_retries + 1):
            try:
                return write(job)
            except RedisError:
                if attempt == self.config.write_retries:
                    raise
                time.sleep(0.1 * 2**attempt)
        return None

    def _write(self, job: _Job) -> None:
        ep, ttl = job.episode_id, self.key_ttl
        if job.kind == "delete":
            self.shared.delete(ep, job.epoch)
        elif job.kind == "expire":
            assert ttl is not None
            if self.shared.expire(ep, job.epoch, ttl):
                self.expirations.inc()
        elif job.kind == "touch":
            self.shared.touch(ep, job.epoch, ttl)
        elif job.kind == "record":
            assert job.step is not None and self.replay is not None
            s = job.step
            if job.staged is not None and self._commit_staged(job):
                return
            if not isinstance(job.base, bytearray):  # encoded once (a retry sends the same bytes)
                job.base = self._encode(s)
                job.step.keys = job.step.values = None  # the bindings are free to go
            started = time.perf_counter()
            try:
                self.shared.append(ep, job.epoch, job.seq, job.base, ttl)
            except LogGap as gap:
                if gap.expected != job.seq + 1:  # else: it is there (an earlier try timed out after it)
                    raise
            self.write_seconds.observe(time.perf_counter() - started)
            self.store_bytes.labels("record").inc(len(job.base))
        else:
            self._write_base(job)

    def _commit_staged(self, job: _Job) -> bool:
        """A staged record committed (True); False: it was not staged, ``job.base`` holds its
        bytes for an append."""
        assert job.staged is not None and job.step is not None
        record, staged = job.staged.result()
        job.base, job.step.keys, job.step.values = record, None, None
        if not staged:
            job.staged = None
            return False
        started = time.perf_counter()
        try:
            committed = self.shared.commit_staged(job.episode_id, job.epoch, job.seq, self.key_ttl)
        except LogGap as gap:
            if gap.expected != job.seq + 1:  # else: it is there (an earlier try timed out after it)
                raise
            committed = True
        self.write_seconds.observe(time.perf_counter() - started)
        job.staged = None  # a retry appends the bytes
        if committed:
            self.committed_staged.inc()
        return committed

    def _write_base(self, job: _Job) -> bool:
        if isinstance(job.base, StagedSnapshot):
            job.base = job.base.seal()
        assert job.base is not None
        started = time.perf_counter()
        stored = self.shared.put_base(job.episode_id, job.epoch, job.base, job.seq, self.key_ttl)
        self.write_seconds.observe(time.perf_counter() - started)
        if stored:
            self.store_bytes.labels(job.label).inc(len(job.base))
            with self._lock:
                if self._epochs.get(job.episode_id) == job.epoch:
                    self._based[job.episode_id] = max(self._based.get(job.episode_id, 0), job.seq)
        return stored

    def _settle(self, job: _Job) -> None:
        with self._lock:
            self._backlog -= job.nbytes
        if job.steps:
            self.stored_steps.inc(job.steps)
            self.wait_seconds.observe(time.perf_counter() - job.started)
        job.done.set_result(None)

    def _compact_loop(self) -> None:
        while (job := self._compactions.get()) is not None:
            try:
                if job.after is not None:
                    job.after.result()  # the last record it covers is written (or failed)
                if self._retrying(job, self._write_base):
                    self.compactions.inc()
            except LeaseLost:
                pass  # the episode moved: its new owner stores it
            except Exception as exc:  # nothing is lost: the log still holds every record
                self.store_errors.inc()
                log.warning("episode %r: snapshot not stored: %s", job.episode_id, exc)
            finally:
                with self._lock:
                    self._compacting.discard(job.episode_id)
                self._settle(job)

    # -- shutdown ----------------------------------------------------------------------------

    def drain(self) -> int:
        """Store every episode with unstored steps, and a full snapshot of every episode with a
        write log; wait for every write; returns how many had unstored steps. Call after the
        engine's worker stopped (this thread then owns the store)."""
        dirty = sorted(self._dirty)
        logged = sorted(ep for ep in self._epochs if ep not in self._dirty and self._log_length(ep) > 0)
        for ep in dirty + logged:
            if ep in self.store:
                self._queue_base(ep, concurrent.futures.Future(), None, "snapshot")
        self._compactions.put(None)
        self._compactor.join()
        self._jobs.put(None)
        self._writer.join()
        self._stager.shutdown()
        return len(dirty)
