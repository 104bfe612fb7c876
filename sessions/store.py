"""The session store: episode ID -> session, its fast state on one of three tiers, under budgets.

Tiers and budget (see ``t2mem_sessions.placement`` for the eviction rule): the device tier is a
preallocated slot pool; when it is full, the least recently used idle episode moves to host
memory, and from there to spill files on disk. ``store.use(episode_id)`` brings an episode back
to the device tier, bit-exact. A busy episode is never moved. When no room can be made, a typed
``ResourceExhausted`` names the tier, its capacity and how many episodes are busy. A state is
never reset or recomputed behind the caller's back: it is freed only by ``end``, by a TTL expiry
(the next use raises ``Expired``), or overwritten by ``reset`` / ``import_snapshot``.

Concurrency:

* Every operation on an episode (``use``, ``reset``, ``end``, ``export_snapshot``,
  ``import_snapshot``) first *holds* it; holders of one episode are served one at a time in
  arrival order (a FIFO hand-off), different episodes in parallel. ``use`` is the request body:
  it holds the episode, brings it to the device tier and marks it busy until the block exits.
* ``reset`` and ``end`` arriving while a request is in flight wait for it to finish, then apply;
  the in-flight request completes normally. Operations queued behind an ``end`` get ``NotFound``.
* A thread that already holds an episode and asks for it again gets ``InvalidArgument`` (instead
  of a deadlock), so do not call store methods for an episode inside its own ``use`` block. A
  thread may hold several episodes at once (a batch: nested ``use`` blocks); threads whose sets
  may overlap must enter them in one global order (e.g. sorted IDs).
* One store lock guards the bookkeeping and is never held during a copy or file I/O. A request
  on a device-resident episode takes it three times on entry and once on exit. Moves between
  tiers are serialized by a second lock (one mover at a time); requests that move nothing, and
  new or host-resident episodes that find a free slot, never take it.
* Calls block: run them in worker threads, not on an event loop.

On CUDA, tier moves are enqueued on a dedicated copy stream and do not wait (see
``t2mem_sessions.transfer``): ``use`` makes the calling thread's current stream wait for the copy
that brought the state in, and a later move of a slot waits only for the work enqueued on the
current stream up to the exit of that slot's last ``use``. Work that a request enqueued on
another stream must be synchronized with the current stream before its ``use`` block exits.

Owners (``t2mem_sessions.owners``): every operation takes an optional ``principal``. An episode
created by a principal belongs to it (``Session.owner``; a restored one as ``owners.creator``
says); a principal that may not use an episode gets ``NotFound`` exactly as for an unknown ID,
whether the episode is live or expired, and nothing changes. ``principal=None`` is the server
itself: every episode.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Any

import torch

from t2mem.memory import FastState
from t2mem_sessions.batch import Batcher
from t2mem_sessions.budget import StoreConfig, capacities
from t2mem_sessions.errors import Expired, InvalidArgument, NotFound, ResourceExhausted, StorageError
from t2mem_sessions.host import HostBuffer, HostPool
from t2mem_sessions.metrics import StoreMetrics
from t2mem_sessions.owners import Principal, creator, may_use
from t2mem_sessions.placement import MovePlan, Occupancy, Tier, plan_promotion
from t2mem_sessions.pool import SlotPool
from t2mem_sessions.session import Session
from t2mem_sessions.snapshot import (
    ReplyCheck,
    Snapshot,
    StagedSnapshot,
    decode_snapshot,
    stage_snapshot,
)
from t2mem_sessions.spec import MAX_STATE_ABS, StateSpec, in_range, largest_magnitude
from t2mem_sessions.spill import SpillDir
from t2mem_sessions.transfer import Transfers, host_key, slot_key


class _Status(Enum):
    ACTIVE = "active"
    ENDED = "ended"
    EXPIRED = "expired"


class _Entry:
    """Bookkeeping of one episode: where its state lives and who holds it (guarded by the store lock)."""

    __slots__ = ("session", "status", "tier", "slot", "host", "file", "held", "owner", "waiters")

    def __init__(self, session: Session) -> None:
        self.session = session
        self.status = _Status.ACTIVE
        self.tier: Tier | None = None  # None: no storage yet (being created)
        self.slot: int | None = None
        self.host: HostBuffer | None = None
        self.file: Path | None = None
        self.held = False
        self.owner: int | None = None  # thread ident of the holder
        self.waiters: deque[tuple[threading.Lock, int]] = deque()


class SessionStore:
    """Budgeted, tiered, thread-safe store of per-episode fast states.

    Args:
        spec: state sizes, dtype, device and the model's config fingerprint.
        init: W0, one ``FastState`` per layer with fields ``[1,...]``; the store keeps its own copy
            on the device, and reset copies that into the episode's slot.
        config: tier budgets and the idle TTL.
        clock: seconds, monotonic (injectable for tests).
        transfers: the tier-move engine (default: ``Transfers(spec.device)``: asynchronous on
            CUDA, synchronous elsewhere).
        reply_check: validates the cached reply of every imported snapshot (raises
            ``ValueError``). The store treats replies as opaque bytes; a server gives the check
            that they are replies its model could have sent (``t2mem_server.replies``).
    """

    def __init__(
        self,
        spec: StateSpec,
        init: Sequence[FastState],
        config: StoreConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        transfers: Transfers | None = None,
        reply_check: ReplyCheck | None = None,
    ) -> None:
        spec.check_states(init, batch=1, name="init")
        magnitude = float(largest_magnitude([t.detach().reshape(-1) for state in init for t in state]))
        if not in_range(magnitude):
            raise InvalidArgument("init", f"finite values within ±{MAX_STATE_ABS:g}", magnitude)
        caps = capacities(spec, config)
        self.spec = spec
        self.config = config
        self._caps = caps
        self._clock = clock
        self._init = _init_blocks(spec, init)
        self._pool = SlotPool(spec, caps.device_slots)
        self._transfers = transfers if transfers is not None else Transfers(spec.device)
        # A min-heap: the lowest free slot goes first, so batches tend to be consecutive slots.
        self._free_slots = list(range(caps.device_slots))
        self._host = HostPool(spec, list(caps.host_chunks), pinned=spec.device.type == "cuda")
        if config.preallocate_host:
            self._host.preallocate()
        self._disk = (
            SpillDir(config.spill_dir, caps.disk_capacity, spec.nbytes) if caps.disk_capacity else None
        )
        self._lock = threading.Lock()
        self._transfer = threading.Lock()
        self._entries: dict[str, _Entry] = {}
        self._lru: dict[Tier, OrderedDict[_Entry, None]] = {tier: OrderedDict() for tier in Tier}
        # episode ID -> (expiry time, its owner)
        self._expired: OrderedDict[str, tuple[float, str | None]] = OrderedDict()
        self._in_flight: dict[str, int] = {}  # episode ID -> requests admitted and not yet settled
        self._deferred_files: list[Path] = []  # spill files of episodes expired on admission
        self._reply_check = reply_check
        self._metrics = StoreMetrics()
        self._closed = False

    # =========================================================================================
    # Public API

    @contextmanager
    def use(self, episode_id: str, principal: Principal | None = None) -> Iterator[Session]:
        """Hold ``episode_id``, bring its state to the device tier and yield its session (busy until exit).

        Raises ``NotFound`` (also: not ``principal``'s), ``Expired``, ``ResourceExhausted`` (nothing
        changed in the session).
        """
        entry = self._hold_active(episode_id, create=False, principal=principal)
        try:
            self._bring_to_device(entry)
            self._transfers.ready_on_stream(slot_key(entry.slot))
            with self._lock:
                entry.session.attach(entry.slot, self._pool.view(entry.slot))
                self._lru[Tier.DEVICE].move_to_end(entry)
        except BaseException:
            self._release(entry)
            raise
        try:
            yield entry.session
        finally:
            self._release(entry)

    def reset(
        self,
        episode_id: str,
        *,
        writes_enabled: bool = True,
        keep_step: bool = False,
        principal: Principal | None = None,
    ) -> None:
        """State <- W0 (creating the episode if unknown, owned by ``principal``). Step 0 and no
        cached reply unless ``keep_step``. ``NotFound`` for another principal's episode.

        ``keep_step=True`` is the "empty memory" intervention: only the state changes.
        """
        self._overwrite(
            episode_id,
            lambda slot: self._pool.load_blocks(slot, self._init),
            keep_step,
            lambda s: s.restart(writes_enabled),
            principal=principal,
            owner=creator(principal),
        )

    def end(self, episode_id: str, principal: Principal | None = None) -> None:
        """Free the episode's state; later calls get ``NotFound``. Waits for an in-flight request.

        Ending an expired episode succeeds and forgets it. ``NotFound`` for another principal's.
        """
        try:
            entry = self._hold(episode_id, create=False, principal=principal)
        except Expired:
            with self._lock:
                self._expired.pop(episode_id, None)
            return
        doomed = None
        try:
            with self._lock:
                self._check_status_locked(entry)
                doomed = self._remove_locked(entry, _Status.ENDED)
                self._metrics.ended += 1
        except Expired:
            with self._lock:
                self._expired.pop(episode_id, None)
        finally:
            self._release(entry)
        self._release_file(doomed)

    def export_snapshot(self, episode_id: str, principal: Principal | None = None) -> bytes:
        """Safetensors bytes of the episode's state, next step, cached reply (if bytes), flags and
        owner (``principal`` metadata)."""
        return bytes(self.stage_snapshot(episode_id, principal).seal())

    def stage_snapshot(self, episode_id: str, principal: Principal | None = None) -> StagedSnapshot:
        """``export_snapshot`` up to its hash pass: the state copied out now, the tag computed by
        ``StagedSnapshot.seal`` (on any thread). Its bytes are the ones ``export_snapshot`` gives."""
        with self.use(episode_id, principal) as session:
            reply = session.cached_reply if isinstance(session.cached_reply, bytes) else None
            return stage_snapshot(
                self.spec,
                session.state,
                session.next_step,
                reply,
                session.writes_enabled,
                key=self.config.snapshot_key,
                principal=session.owner,
            )

    @property
    def reply_check(self) -> ReplyCheck | None:
        """The check every imported snapshot's cached reply passes (given at construction)."""
        return self._reply_check

    def import_snapshot(
        self, episode_id: str, data: bytes, *, keep_step: bool = False, principal: Principal | None = None
    ) -> None:
        """Load a snapshot into ``episode_id`` (created if unknown); a refused one changes nothing.

        A created episode's owner is ``owners.creator(principal, the snapshot's principal)``; an
        existing one keeps its owner (``NotFound`` when it is another principal's).

        ``keep_step=False`` also takes the snapshot's next step, reply and flags (migration);
        ``keep_step=True`` replaces only the state (donor-memory intervention). The whole snapshot
        is validated first (``t2mem_sessions.snapshot.decode_snapshot``: structure, integrity tag with
        ``config.snapshot_key``, finite values, bookkeeping, the reply through the store's
        ``reply_check``): a refusal raises ``SnapshotMismatch`` before the episode is held, so
        its state, step, reply, flags, tier and idle time stay as they were.
        """
        snapshot = decode_snapshot(
            self.spec, data, key=self.config.snapshot_key, check_reply=self._reply_check
        )
        self.import_decoded(episode_id, snapshot, keep_step=keep_step, principal=principal)

    def import_decoded(
        self,
        episode_id: str,
        snapshot: Snapshot,
        *,
        keep_step: bool = False,
        principal: Principal | None = None,
    ) -> None:
        """``import_snapshot`` of a snapshot already decoded and checked (``decode_snapshot``, or a
        fleet replica's state rebuilt from its stored base and write log); owners as there."""
        self._overwrite(
            episode_id,
            lambda slot: self._pool.load(slot, snapshot.states),
            keep_step,
            lambda s: s.restore(snapshot.next_step, snapshot.reply, snapshot.writes_enabled),
            principal=principal,
            owner=creator(principal, snapshot.principal),
        )

    def request_started(self, episode_id: str) -> None:
        """A request of ``episode_id`` was admitted (queued): it does not count as idle until
        ``request_finished``. Non-blocking (bookkeeping under the store lock; no I/O), so an event
        loop may call it. An episode already idle past the TTL expires now, before its request
        runs, exactly as if the request had found it on arrival.
        """
        with self._lock:
            count = self._in_flight.get(episode_id, 0)
            if count == 0:
                entry = self._entries.get(episode_id)
                now = self._clock()
                if entry is not None and not entry.held and self._is_stale(entry, now):
                    doomed = self._expire_locked(entry)
                    if doomed is not None:
                        self._deferred_files.append(doomed)  # unlinked by the next sweep
            self._in_flight[episode_id] = count + 1

    def request_finished(self, episode_id: str) -> None:
        """The request admitted by ``request_started`` was answered (or abandoned): when it was the
        episode's last one in flight, its idle time starts now. Non-blocking."""
        with self._lock:
            count = self._in_flight.get(episode_id, 0) - 1
            if count > 0:
                self._in_flight[episode_id] = count
                return
            self._in_flight.pop(episode_id, None)
            entry = self._entries.get(episode_id)
            if entry is not None and entry.status is _Status.ACTIVE:
                entry.session.last_used_at = self._clock()
                if entry.tier is not None:
                    self._lru[entry.tier].move_to_end(entry)

    def expire_idle(self) -> int:
        """Expire every episode idle longer than the TTL now (frees storage); returns how many."""
        with self._lock:
            before = self._metrics.expirations
            doomed = self._sweep_locked(self._clock())
            expired = self._metrics.expirations - before
        for path in doomed:
            self._release_file(path)
        return expired

    def mark_expired(self, episode_id: str) -> None:
        """Answer ``Expired`` for ``episode_id`` as if it had expired here (it expired elsewhere:
        a fleet replica learns it from the shared store). An episode held here is left alone; the
        marker is kept and forgotten like this store's own (``reset`` / ``end`` clear it)."""
        with self._lock:
            if episode_id in self._entries:
                return
            self._expired.pop(episode_id, None)
            self._expired[episode_id] = (self._clock(), None)
            while len(self._expired) > self.config.max_expired_ids:
                self._expired.popitem(last=False)

    def tier_of(self, episode_id: str) -> Tier | None:
        """Where the episode's state lives now (None while it is being created)."""
        with self._lock:
            entry = self._entries.get(episode_id)
            if entry is None:
                raise self._missing_locked(episode_id, None)
            return entry.tier

    def __contains__(self, episode_id: object) -> bool:
        with self._lock:
            return episode_id in self._entries

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    @property
    def pool(self) -> SlotPool:
        """The device slot pool (zero-copy views by slot index; see ``Session.slot``)."""
        return self._pool

    def batcher(self, capacity: int) -> Batcher:
        """Gathers the states of batches of up to ``capacity`` held sessions and commits them back
        (preallocated staging; one per worker thread). See ``t2mem_sessions.batch``."""
        return Batcher(self._pool, capacity)

    def stats(self) -> dict[str, Any]:
        """Episodes and bytes per tier, capacities, busy count, moves, restore latency, expirations."""
        nbytes = self.spec.nbytes
        caps = self._caps
        with self._lock:
            counts = {tier.value: len(self._lru[tier]) for tier in Tier}
            busy = sum(entry.held for entry in self._entries.values())
            out = {
                "episodes": {**counts, "total": len(self._entries), "expired_markers": len(self._expired)},
                "busy": busy,
                "bytes": {tier: n * nbytes for tier, n in counts.items()},
                "capacity": {
                    "device": {"episodes": caps.device_slots, "bytes": caps.device_slots * nbytes},
                    "host": {"episodes": caps.host_capacity, "bytes": caps.host_capacity * nbytes},
                    "disk": {"episodes": caps.disk_capacity, "bytes": caps.disk_capacity * nbytes},
                },
                "allocated_bytes": {
                    "device_pool": self._pool.nbytes,
                    "host_pool": self._host.allocated_bytes,
                    "disk_files": counts["disk"] * nbytes,
                },
                "episode_bytes": nbytes,
                **self._metrics.snapshot(),
            }
        return out

    def close(self) -> None:
        """Drop every episode and remove the spill directory. The store is unusable afterwards."""
        with self._lock:
            self._closed = True
            self._entries.clear()
            for lru in self._lru.values():
                lru.clear()
            self._transfers.synchronize()  # no copy in flight into or out of a buffer freed here
            self._host.close()
        if self._disk is not None:
            self._disk.close()

    def __enter__(self) -> SessionStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # =========================================================================================
    # Holding an episode (FIFO hand-off per episode)

    def _hold(
        self,
        episode_id: str,
        *,
        create: bool,
        principal: Principal | None = None,
        owner: str | None = None,
    ) -> _Entry:
        """Become the episode's holder (waiting behind earlier holders). Creates it when asked
        (owned by ``owner``). ``NotFound`` when ``principal`` may not use it."""
        if not isinstance(episode_id, str) or not episode_id:
            raise InvalidArgument("episode_id", "a non-empty string", episode_id)
        me = threading.get_ident()
        with self._lock:
            if self._closed:
                raise InvalidArgument("store", "an open store", "a closed store")
            entry = self._entries.get(episode_id)
            if entry is None:
                if not create:
                    raise self._missing_locked(episode_id, principal)
                return self._create_locked(episode_id, me, owner)
            if not may_use(principal, entry.session.owner):
                raise NotFound(episode_id)
            if not entry.held:
                entry.held, entry.owner = True, me
                return entry
            if entry.owner == me:
                raise InvalidArgument("episode_id", "an episode this thread is not already using", episode_id)
            turn = threading.Lock()
            turn.acquire()
            entry.waiters.append((turn, me))
        turn.acquire()  # released by the previous holder, who made us the owner
        return entry

    def _hold_active(
        self,
        episode_id: str,
        *,
        create: bool,
        principal: Principal | None = None,
        owner: str | None = None,
    ) -> _Entry:
        """Hold a live entry: raises NotFound / Expired, or (``create``) replaces a dead one."""
        while True:
            entry = self._hold(episode_id, create=create, principal=principal, owner=owner)
            doomed = None
            try:
                with self._lock:
                    if entry.status is _Status.ACTIVE and self._is_stale(entry, self._clock()):
                        doomed = self._expire_locked(entry)
                    if entry.status is _Status.ACTIVE:
                        return entry
                    if not create:
                        self._check_status_locked(entry)
            except BaseException:
                self._release(entry)
                raise
            finally:
                self._release_file(doomed)
            self._release(entry)  # a dead entry and create=True: look the ID up again

    def _release(self, entry: _Entry) -> None:
        """Stop holding: note the last use and hand the episode to the next waiter, if any."""
        if entry.tier is Tier.DEVICE and entry.slot is not None:  # stable while we hold it
            self._transfers.used(slot_key(entry.slot))  # a later move of the slot waits for this
        with self._lock:
            entry.session.detach()
            entry.session.last_used_at = self._clock()
            if entry.status is _Status.ACTIVE and entry.tier is not None:
                self._lru[entry.tier].move_to_end(entry)
            self._unhold_locked(entry)

    @staticmethod
    def _unhold_locked(entry: _Entry) -> None:
        if entry.waiters:
            turn, owner = entry.waiters.popleft()
            entry.owner = owner
            turn.release()
        else:
            entry.held, entry.owner = False, None

    def _create_locked(self, episode_id: str, holder: int, owner: str | None) -> _Entry:
        entry = _Entry(Session(episode_id, self.spec, self._clock()))
        entry.session.owner = owner
        entry.held, entry.owner = True, holder
        self._entries[episode_id] = entry
        self._expired.pop(episode_id, None)
        return entry

    def _missing_locked(self, episode_id: str, principal: Principal | None) -> Exception:
        marker = self._expired.get(episode_id)
        if marker is not None and may_use(principal, marker[1]):
            return Expired(episode_id, self.config.idle_ttl_s or 0.0)
        return NotFound(episode_id)

    def _check_status_locked(self, entry: _Entry) -> None:
        if entry.status is _Status.ENDED:
            raise NotFound(entry.session.episode_id)
        if entry.status is _Status.EXPIRED:
            raise Expired(entry.session.episode_id, self.config.idle_ttl_s or 0.0)

    # =========================================================================================
    # Overwrites (reset, import)

    def _overwrite(
        self,
        episode_id: str,
        write_state: Callable[[int], None],
        keep_step: bool,
        set_protocol: Callable[[Session], None],
        *,
        principal: Principal | None,
        owner: str | None,
    ) -> None:
        """Hold (or create, owned by ``owner``) the episode, bring it to the device,
        ``write_state(slot)``, set its protocol. ``NotFound`` when ``principal`` may not use it."""
        entry = self._hold_active(episode_id, create=True, principal=principal, owner=owner)
        created = entry.tier is None
        try:
            try:
                self._bring_to_device(entry)
            except StorageError as exc:
                if not exc.operation == "spill read":
                    raise
                # Its spill file cannot be read back, and the state is being replaced anyway.
                self._bring_to_device(entry, keep_state=False)
            self._transfers.ready_on_stream(slot_key(entry.slot))
            write_state(entry.slot)
            entry.session.pending_error = None  # it was about the state just replaced
            if created or not keep_step:
                set_protocol(entry.session)
        except BaseException:
            if created:
                with self._lock:
                    self._remove_locked(entry, _Status.ENDED)
            raise
        finally:
            self._release(entry)
        if created:
            with self._lock:
                self._metrics.created += 1

    # =========================================================================================
    # Moves between tiers

    def _bring_to_device(self, entry: _Entry, *, keep_state: bool = True) -> None:
        """Give the held entry a device slot holding its state (any content for a new entry, or
        without ``keep_state``: the caller overwrites it and its spill file is not read)."""
        source = entry.tier
        if source is Tier.DEVICE:
            return
        started = time.perf_counter()
        if source is Tier.DISK or not self._place_in_free_slot(entry):
            with self._transfer:
                self._promote(entry, keep_state)
        if source is not None:
            with self._lock:
                self._metrics.record_restore(source.value, time.perf_counter() - started)

    def _place_in_free_slot(self, entry: _Entry) -> bool:
        """Fast path without the transfer lock: a free slot and no file to read."""
        with self._lock:
            if not self._free_slots:
                return False
            slot = heapq.heappop(self._free_slots)
        try:
            if entry.host is not None:
                self._copy_host_to_slot(entry.host, slot)
            old_file = self._commit_on_device(entry, slot, staged=None)
        except BaseException:
            with self._lock:
                heapq.heappush(self._free_slots, slot)
            raise
        self._release_file(old_file)
        return True

    def _promote(self, entry: _Entry, keep_state: bool = True) -> None:
        """Make room (planned from counts, victims held up front), then move the entry in.

        Called with the transfer lock held.
        """
        source = entry.tier
        doomed: list[Path] = []
        try:
            with self._lock:
                doomed = self._sweep_locked(self._clock())
                plan = self._plan_locked(source)
                slot = None if plan.evict_device else heapq.heappop(self._free_slots)
                victim = self._take_lru_idle_locked(Tier.DEVICE) if plan.evict_device else None
                demoted = self._take_lru_idle_locked(Tier.HOST) if plan.demote_host else None
        finally:
            for path in doomed:
                self._release_file(path)
        staged = None
        try:
            if source is Tier.DISK and keep_state:
                staged = self._read_from_disk(entry)
            if demoted is not None:
                self._move_host_to_disk(demoted)
            if victim is not None:
                slot = self._move_device_to_host(victim)
            source_buffer = staged or entry.host
            if source_buffer is not None:
                self._copy_host_to_slot(source_buffer, slot)
            old_file = self._commit_on_device(entry, slot, staged)
        except BaseException:
            with self._lock:
                if staged is not None:
                    self._host.release(staged)
                if slot is not None:
                    heapq.heappush(self._free_slots, slot)
            raise
        finally:
            with self._lock:
                for taken in (victim, demoted):
                    if taken is not None:
                        self._unhold_locked(taken)
        self._release_file(old_file)

    def _plan_locked(self, source: Tier | None) -> MovePlan:
        try:
            return plan_promotion(source, self._occupancy_locked())
        except ResourceExhausted as exc:
            self._metrics.exhausted[exc.tier] += 1
            raise

    def _commit_on_device(self, entry: _Entry, slot: int, staged: HostBuffer | None) -> Path | None:
        """The state is in ``slot``: record that, free its host buffer; returns its old spill file."""
        with self._lock:
            old_file = entry.file
            if entry.host is not None:
                self._host.release(entry.host)
            if staged is not None:
                self._host.release(staged)
            if entry.tier is not None:
                del self._lru[entry.tier][entry]
            entry.tier, entry.slot, entry.host, entry.file = Tier.DEVICE, slot, None, None
            self._lru[Tier.DEVICE][entry] = None
        return old_file

    def _read_from_disk(self, entry: _Entry) -> HostBuffer:
        with self._lock:
            staged = self._host.acquire()
        started = time.perf_counter()
        try:
            self._transfers.ready_on_host(host_key(staged))  # a copy may still read or write it
            self._disk.read_into(entry.file, staged)
        except BaseException:
            with self._lock:
                self._host.release(staged)
            raise
        with self._lock:
            self._metrics.record_move("disk", "host", time.perf_counter() - started)
        return staged

    def _move_host_to_disk(self, entry: _Entry) -> None:
        started = time.perf_counter()
        try:
            self._transfers.ready_on_host(host_key(entry.host))  # its copy from the device
            path = self._disk.write(entry.host)
        except ResourceExhausted:  # the file system filled up before the disk budget did
            with self._lock:
                self._metrics.exhausted["disk"] += 1
            raise
        with self._lock:
            self._host.release(entry.host)
            entry.host, entry.file = None, path
            self._retier_locked(entry, Tier.DISK)
            self._metrics.record_move("host", "disk", time.perf_counter() - started)

    def _move_device_to_host(self, entry: _Entry) -> int:
        """Copy the entry's slot to a host buffer; returns the slot, now free for the caller."""
        with self._lock:
            buffer = self._host.acquire()
        started = time.perf_counter()
        try:
            self._transfers.copy(
                buffer.blocks,
                self._pool.slot_blocks(entry.slot),
                dst_key=host_key(buffer),
                src_key=slot_key(entry.slot),
            )
        except BaseException:
            with self._lock:
                self._host.release(buffer)
            raise
        with self._lock:
            slot = entry.slot
            entry.slot, entry.host = None, buffer
            self._retier_locked(entry, Tier.HOST)
            self._metrics.record_move("device", "host", time.perf_counter() - started)
        return slot

    def _copy_host_to_slot(self, buffer: HostBuffer, slot: int) -> None:
        started = time.perf_counter()
        self._transfers.copy(
            self._pool.slot_blocks(slot), buffer.blocks, dst_key=slot_key(slot), src_key=host_key(buffer)
        )
        with self._lock:
            self._metrics.record_move("host", "device", time.perf_counter() - started)

    def _retier_locked(self, entry: _Entry, tier: Tier) -> None:
        del self._lru[entry.tier][entry]
        entry.tier = tier
        self._lru[tier][entry] = None

    def _take_lru_idle_locked(self, tier: Tier) -> _Entry:
        """Hold the least recently used idle entry of ``tier`` (the plan guarantees there is one),
        preferring one with no request queued: a queued episode is about to be brought back."""
        chosen = None
        for entry in self._lru[tier]:
            if not entry.held:
                if entry.session.episode_id not in self._in_flight:
                    chosen = entry
                    break
                chosen = chosen or entry
        if chosen is None:
            raise AssertionError(f"no idle entry on the {tier.value} tier despite the plan")
        chosen.held, chosen.owner = True, threading.get_ident()
        return chosen

    def _occupancy_locked(self) -> Occupancy:
        device, host, disk = (self._lru[t] for t in (Tier.DEVICE, Tier.HOST, Tier.DISK))
        return Occupancy(
            free_slots=len(self._free_slots),
            device_slots=self._caps.device_slots,
            device_busy=sum(e.held for e in device),
            host_count=len(host),
            host_capacity=self._caps.host_capacity,
            host_busy=sum(e.held for e in host),
            disk_count=len(disk),
            disk_capacity=self._caps.disk_capacity,
            episode_bytes=self.spec.nbytes,
        )

    # =========================================================================================
    # Freeing storage (end, expiry)

    def _remove_locked(self, entry: _Entry, status: _Status) -> Path | None:
        """Free the entry's storage and forget it; returns a spill file for the caller to unlink."""
        doomed = entry.file
        if entry.slot is not None:
            heapq.heappush(self._free_slots, entry.slot)
        if entry.host is not None:
            self._host.release(entry.host)
        if entry.tier is not None:
            del self._lru[entry.tier][entry]
        entry.tier, entry.slot, entry.host, entry.file = None, None, None, None
        entry.status = status
        if self._entries.get(entry.session.episode_id) is entry:
            del self._entries[entry.session.episode_id]
        return doomed

    def _release_file(self, path: Path | None) -> None:
        if path is not None:
            self._disk.release(path)

    def _is_stale(self, entry: _Entry, now: float) -> bool:
        """Idle past the TTL: no request in flight or queued, none since ``last_used_at``."""
        ttl = self.config.idle_ttl_s
        return (
            ttl is not None
            and entry.session.episode_id not in self._in_flight
            and now - entry.session.last_used_at > ttl
        )

    def _expire_locked(self, entry: _Entry) -> Path | None:
        doomed = self._remove_locked(entry, _Status.EXPIRED)
        episode_id = entry.session.episode_id
        self._expired.pop(episode_id, None)
        self._expired[episode_id] = (self._clock(), entry.session.owner)
        while len(self._expired) > self.config.max_expired_ids:
            self._expired.popitem(last=False)  # the oldest marker goes first
        self._metrics.expirations += 1
        return doomed

    def _sweep_locked(self, now: float) -> list[Path]:
        """Expire idle entries past the TTL (oldest first per tier); forget markers older than
        ``expired_retention_ttls`` TTLs. Returns the spill files to release (outside the lock)."""
        doomed: list[Path | None] = [*self._deferred_files]
        self._deferred_files.clear()
        ttl = self.config.idle_ttl_s
        if ttl is None:
            return [path for path in doomed if path is not None]
        for lru in self._lru.values():
            stale = []
            for entry in lru:
                if entry.held or entry.session.episode_id in self._in_flight:
                    continue
                if not self._is_stale(entry, now):
                    break
                stale.append(entry)
            doomed.extend(self._expire_locked(entry) for entry in stale)
        retention = ttl * self.config.expired_retention_ttls
        while self._expired and now - next(iter(self._expired.values()))[0] > retention:
            self._expired.popitem(last=False)
        return [path for path in doomed if path is not None]


def _init_blocks(spec: StateSpec, init: Sequence[FastState]) -> FastState:
    """A device copy of W0 as field blocks ``[L,...]`` (one allocation), so a reset is four copies."""
    flat = torch.empty(spec.numel, dtype=spec.dtype, device=spec.device)
    blocks = spec.flat_blocks(flat)
    for layer, state in enumerate(init):
        for block, tensor in zip(blocks, state):
            block[layer].copy_(tensor[0])
    return blocks
