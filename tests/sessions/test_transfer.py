"""Tier moves (``t2mem_sessions.transfer``): bit-exact copies, what a later use waits for, the
pending-event bookkeeping, and a CPU path that touches no CUDA stream or event.

The asynchronous (CUDA) path is checked here with ``FakeCuda``, a stand-in for ``torch.cuda``'s
streams and events at the one boundary that cannot run on this machine (no GPU): it logs every
stream wait, event record and host synchronize, and its copies run synchronously on the CPU. It
checks which waits are issued, not that a GPU honours them; ``test_cuda_move_overlaps_compute``
runs the real thing, on a CUDA device only.
"""

from __future__ import annotations

import contextlib
import itertools

import pytest
import torch

from t2mem.memory import FastState
from t2mem_sessions import SessionStore, StoreConfig, Tier
from t2mem_sessions.host import HostPool
from t2mem_sessions.pool import SlotPool
from t2mem_sessions.transfer import Transfers, host_key, slot_key


class FakeEvent:
    _ids = itertools.count()

    def __init__(self, log: list) -> None:
        self.id = next(self._ids)
        self.log = log
        self.done = False  # the test decides when the "GPU" finished it

    def record(self, stream: FakeStream) -> None:
        self.log.append(("record", stream.name, self.id))

    def query(self) -> bool:
        return self.done

    def synchronize(self) -> None:
        self.log.append(("sync", self.id))
        self.done = True


class FakeStream:
    def __init__(self, name: str, log: list) -> None:
        self.name = name
        self.log = log

    def wait_event(self, event: FakeEvent) -> None:
        self.log.append(("wait", self.name, event.id))


class FakeCuda:
    """Streams and events that log (see the module docstring): a boundary that needs a GPU."""

    def __init__(self) -> None:
        self.log: list[tuple] = []
        self.events: dict[int, FakeEvent] = {}
        self.compute = FakeStream("compute", self.log)

    def new_stream(self) -> FakeStream:
        return FakeStream("copy", self.log)

    def new_event(self) -> FakeEvent:
        event = FakeEvent(self.log)
        self.events[event.id] = event
        return event

    def current_stream(self) -> FakeStream:
        return self.compute

    @contextlib.contextmanager
    def on_stream(self, stream: FakeStream):
        self.log.append(("enter", stream.name))
        yield
        self.log.append(("exit", stream.name))

    def records(self, stream: str) -> list[int]:
        return [e[2] for e in self.log if e[0] == "record" and e[1] == stream]

    def waits(self, stream: str) -> list[int]:
        return [e[2] for e in self.log if e[0] == "wait" and e[1] == stream]


def _random_blocks(spec, seed: int) -> FastState:
    """One state as field blocks ``[L,...]`` with NaN payloads, signed zeros and infinities."""
    generator = torch.Generator().manual_seed(seed)
    flat = torch.randn(spec.numel, generator=generator, dtype=spec.dtype)  # [numel] FP32
    flat[:6] = torch.tensor([0.0, -0.0, float("inf"), -float("inf"), 1e-45, float("nan")])
    return spec.flat_blocks(flat)


def _bits_equal(a: FastState, b: FastState) -> bool:
    return all(
        torch.equal(x.reshape(-1).view(torch.int32), y.reshape(-1).view(torch.int32)) for x, y in zip(a, b)
    )


def _blocks_of(pool: SlotPool, slot: int) -> FastState:
    return pool.slot_blocks(slot).map(lambda t: t.clone())


@pytest.fixture
def no_cuda(monkeypatch):
    """Every torch.cuda stream, event and synchronize entry point raises (a GPU boundary)."""

    def refuse(*_args, **_kwargs):
        raise AssertionError("the CPU path called into torch.cuda")

    for name in ("Stream", "Event", "current_stream", "stream", "synchronize", "default_stream"):
        monkeypatch.setattr(torch.cuda, name, refuse)


# -- the synchronous (CPU) path -------------------------------------------------------------------


def test_cpu_moves_are_bit_exact_and_synchronous(spec, no_cuda):
    pool = SlotPool(spec, 2)
    host = HostPool(spec, [2], pinned=False)
    transfers = Transfers(spec.device)
    assert not transfers.asynchronous and transfers.stream is None
    original = _random_blocks(spec, 1)
    pool.load_blocks(0, original)
    buffer = host.acquire()
    transfers.copy(buffer.blocks, pool.slot_blocks(0), dst_key=host_key(buffer), src_key=slot_key(0))
    pool.load_blocks(0, _random_blocks(spec, 2))  # the source is reused at once: the copy is complete
    assert _bits_equal(buffer.blocks, original)
    transfers.copy(pool.slot_blocks(1), buffer.blocks, dst_key=slot_key(1), src_key=host_key(buffer))
    buffer.flat.fill_(7.0)  # so is the host buffer
    transfers.ready_on_stream(slot_key(1))
    transfers.ready_on_host(host_key(buffer))
    transfers.used(slot_key(1))
    transfers.synchronize()
    assert _bits_equal(_blocks_of(pool, 1), original)
    assert transfers.pending_count() == 0


def test_cpu_store_moves_through_every_tier_without_cuda_calls(spec, init, tmp_path, no_cuda):
    config = StoreConfig(
        max_sessions=1, host_bytes=2 * spec.nbytes, disk_bytes=4 * spec.nbytes, spill_dir=tmp_path
    )
    store = SessionStore(spec, init, config)
    try:
        originals = {}
        for i in range(4):  # device 1, host 1: two of them end on disk
            episode = f"e{i}"
            store.reset(episode)
            with store.use(episode) as session:
                for layer, state in enumerate(session.state):
                    for f, tensor in enumerate(state):
                        tensor.copy_(torch.full_like(tensor, float(i) + layer / 10 + f / 100))
                originals[episode] = [s.map(lambda t: t.clone()) for s in session.state]
        assert {store.tier_of(e) for e in originals} == {Tier.DEVICE, Tier.HOST, Tier.DISK}
        for episode, expected in originals.items():
            with store.use(episode) as session:
                assert all(_bits_equal(a, b) for a, b in zip(session.state, expected))
        assert store._transfers.pending_count() == 0
    finally:
        store.close()


# -- the asynchronous path, against FakeCuda --------------------------------------------------------


def test_async_copy_goes_on_the_copy_stream_with_one_event_for_both_buffers(spec):
    cuda = FakeCuda()
    pool = SlotPool(spec, 1)
    host = HostPool(spec, [1], pinned=False)
    transfers = Transfers(spec.device, backend=cuda)
    assert transfers.asynchronous
    original = _random_blocks(spec, 3)
    pool.load_blocks(0, original)
    buffer = host.acquire()
    transfers.copy(buffer.blocks, pool.slot_blocks(0), dst_key=host_key(buffer), src_key=slot_key(0))
    assert cuda.log == [("enter", "copy"), ("exit", "copy"), ("record", "copy", cuda.records("copy")[0])]
    event = transfers.pending(host_key(buffer))
    assert event is not None and transfers.pending(slot_key(0)) is event
    assert _bits_equal(buffer.blocks, original)  # bit-exact (the fake copies synchronously)


def test_a_use_after_a_move_waits_on_the_moves_event_only(spec):
    cuda = FakeCuda()
    pool = SlotPool(spec, 1)
    host = HostPool(spec, [1], pinned=False)
    transfers = Transfers(spec.device, backend=cuda)
    original = _random_blocks(spec, 4)
    buffer = host.acquire()
    buffer.flat.copy_(torch.cat([t.reshape(-1) for t in original]))
    transfers.copy(pool.slot_blocks(0), buffer.blocks, dst_key=slot_key(0), src_key=host_key(buffer))
    (moved,) = cuda.records("copy")
    transfers.ready_on_stream(slot_key(0))  # e.g. a batch is about to gather the slot
    assert cuda.waits("compute") == [moved]
    assert not any(e[0] == "sync" for e in cuda.log)  # the host never waited
    assert _bits_equal(_blocks_of(pool, 0), original)


def test_freeing_the_source_waits_for_the_copy_then_clears_it(spec):
    cuda = FakeCuda()
    pool = SlotPool(spec, 1)
    host = HostPool(spec, [1], pinned=False)
    transfers = Transfers(spec.device, backend=cuda)
    original = _random_blocks(spec, 5)
    buffer = host.acquire()
    buffer.flat.copy_(torch.cat([t.reshape(-1) for t in original]))
    transfers.copy(pool.slot_blocks(0), buffer.blocks, dst_key=slot_key(0), src_key=host_key(buffer))
    (moved,) = cuda.records("copy")
    host.release(buffer)
    reused = host.acquire()  # the same buffer, about to be written by the CPU (a spill read)
    assert host_key(reused) == host_key(buffer)
    transfers.ready_on_host(host_key(reused))
    assert cuda.log[-1] == ("sync", moved)
    assert transfers.pending(host_key(reused)) is None
    reused.flat.fill_(-1.0)
    assert _bits_equal(_blocks_of(pool, 0), original)
    assert transfers.pending(slot_key(0)) is not None  # the slot's own wait is still to come


def test_a_further_move_of_a_buffer_waits_for_its_last_use_not_for_the_whole_stream(spec):
    cuda = FakeCuda()
    pool = SlotPool(spec, 1)
    host = HostPool(spec, [2], pinned=False)
    transfers = Transfers(spec.device, backend=cuda)
    first, second = host.acquire(), host.acquire()
    transfers.copy(pool.slot_blocks(0), first.blocks, dst_key=slot_key(0), src_key=host_key(first))
    (restored,) = cuda.records("copy")
    transfers.ready_on_stream(slot_key(0))
    transfers.used(slot_key(0))  # a request's compute on the slot ends here
    (released,) = cuda.records("compute")
    assert cuda.waits("compute") == [restored, restored]  # ready_on_stream, then used
    transfers.copy(second.blocks, pool.slot_blocks(0), dst_key=host_key(second), src_key=slot_key(0))
    assert cuda.waits("copy") == [released]  # the slot's last use; the new buffer had nothing pending
    evicted = cuda.records("copy")[1]
    assert transfers.pending(slot_key(0)) is transfers.pending(host_key(second))
    assert transfers.pending(slot_key(0)).id == evicted


def test_completed_events_are_dropped_instead_of_waited_on(spec):
    cuda = FakeCuda()
    pool = SlotPool(spec, 1)
    host = HostPool(spec, [1], pinned=False)
    transfers = Transfers(spec.device, backend=cuda)
    buffer = host.acquire()
    transfers.copy(pool.slot_blocks(0), buffer.blocks, dst_key=slot_key(0), src_key=host_key(buffer))
    cuda.events[cuda.records("copy")[0]].done = True
    transfers.ready_on_stream(slot_key(0))
    transfers.ready_on_host(host_key(buffer))
    assert cuda.waits("compute") == [] and not any(e[0] == "sync" for e in cuda.log)
    assert transfers.pending_count() == 0


def test_synchronize_waits_once_per_event_and_forgets_them(spec):
    cuda = FakeCuda()
    pool = SlotPool(spec, 2)
    host = HostPool(spec, [2], pinned=False)
    transfers = Transfers(spec.device, backend=cuda)
    a, b = host.acquire(), host.acquire()
    transfers.copy(a.blocks, pool.slot_blocks(0), dst_key=host_key(a), src_key=slot_key(0))
    transfers.copy(b.blocks, pool.slot_blocks(1), dst_key=host_key(b), src_key=slot_key(1))
    assert transfers.pending_count() == 4
    transfers.synchronize()
    assert sorted(e[1] for e in cuda.log if e[0] == "sync") == sorted(cuda.records("copy"))
    assert transfers.pending_count() == 0


# -- the store's waits, against FakeCuda ------------------------------------------------------------


def _fake_store(spec, init, tmp_path, *, device: int, host: int, disk: int = 0):
    cuda = FakeCuda()
    config = StoreConfig(
        max_sessions=device,
        host_bytes=(host + 1) * spec.nbytes,
        disk_bytes=disk * spec.nbytes,
        spill_dir=tmp_path if disk else None,
    )
    return cuda, SessionStore(spec, init, config, transfers=Transfers(spec.device, backend=cuda))


def _fill(store: SessionStore, episode: str, value: float) -> None:
    store.reset(episode)
    with store.use(episode) as session:
        for state in session.state:
            for tensor in state:
                tensor.fill_(value)


def test_store_eviction_and_restore_order_the_copies_after_the_work_they_depend_on(spec, init, tmp_path):
    cuda, store = _fake_store(spec, init, tmp_path, device=1, host=2)
    try:
        _fill(store, "e0", 1.0)
        e0_released = cuda.records("compute")[-1]  # the end of e0's last use
        mark = len(cuda.log)
        _fill(store, "e1", 2.0)  # e0: device -> host, then e1 is reset in the same slot
        log = cuda.log[mark:]
        evict = log.index(("enter", "copy"))
        assert ("wait", "copy", e0_released) in log[:evict]  # the copy reads e0's finished state
        evicted = next(e[2] for e in log if e[0] == "record" and e[1] == "copy")
        first_compute_wait = next(i for i, e in enumerate(log) if e[:2] == ("wait", "compute"))
        assert log[first_compute_wait] == ("wait", "compute", evicted)  # W0 lands after the copy
        assert first_compute_wait > evict

        mark = len(cuda.log)
        with store.use("e0") as session:  # e1 -> host, e0 -> device
            log = cuda.log[mark:]
            restored = cuda.records("copy")[-1]
            assert log[-1] == ("wait", "compute", restored)  # the request waits for the restore
            assert not any(e[0] == "sync" for e in log)  # and the host for nothing
            assert all(float(t.min()) == float(t.max()) == 1.0 for s in session.state for t in s)
        with store.use("e1") as session:
            assert all(float(t.min()) == float(t.max()) == 2.0 for s in session.state for t in s)
    finally:
        store.close()
    assert store._transfers.pending_count() == 0  # close waited for everything


def test_store_spill_write_waits_for_the_copy_into_its_host_buffer(spec, init, tmp_path):
    cuda, store = _fake_store(spec, init, tmp_path, device=1, host=1, disk=4)
    try:
        _fill(store, "e0", 1.0)
        _fill(store, "e1", 2.0)  # e0 -> host
        e0_on_host = cuda.records("copy")[-1]
        _fill(store, "e2", 3.0)  # e0 -> disk (needs the finished copy), e1 -> host
        assert store.tier_of("e0") is Tier.DISK
        assert ("sync", e0_on_host) in cuda.log
        for episode, value in (("e0", 1.0), ("e1", 2.0), ("e2", 3.0)):
            with store.use(episode) as session:
                assert all(float(t.min()) == float(t.max()) == value for s in session.state for t in s)
        # One outstanding event at most per slot and per host buffer, however many moves ran.
        assert store._transfers.pending_count() <= 1 + 2
    finally:
        store.close()


def test_store_spill_read_waits_until_its_host_buffer_is_no_longer_read_by_a_copy(spec, init, tmp_path):
    cuda, store = _fake_store(spec, init, tmp_path, device=1, host=1, disk=4)
    try:
        for i in range(3):
            _fill(store, f"e{i}", float(i))  # e0 on disk, e1 on host, e2 on the device
        with store.use("e1"):  # e1's host buffer -> the slot, then that buffer is free
            pass
        restored = cuda.records("copy")[-1]
        mark = len(cuda.log)
        with store.use("e0") as session:  # read from disk into the most recently freed buffer
            assert ("sync", restored) in cuda.log[mark:]
            assert all(float(t.min()) == float(t.max()) == 0.0 for s in session.state for t in s)
    finally:
        store.close()


# -- on a CUDA device ---------------------------------------------------------------------------------


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_move_overlaps_compute(spec, init):
    """Runs only on a CUDA device (skipped elsewhere). A restore through the store is enqueued
    while a long kernel occupies the default stream: the move finishes before the kernel (it does
    not queue behind it), ``use`` returns without waiting for either, and the state reads back
    bit-exact."""
    device = torch.device("cuda")
    cuda_spec = type(spec)(
        spec.layers, spec.heads, spec.head_dim, spec.hidden, fingerprint="x", device=device
    )
    w0 = [s.map(lambda t: t.to(device)) for s in init]
    config = StoreConfig(max_sessions=1, host_bytes=3 * cuda_spec.nbytes)
    store = SessionStore(cuda_spec, w0, config)
    try:
        _fill(store, "e0", 1.0)
        _fill(store, "e1", 2.0)  # e0 on the host tier
        torch.cuda.synchronize()
        torch.cuda._sleep(1 << 31)  # [default stream] a long compute, enqueued before the move
        compute_done = torch.cuda.Event()
        compute_done.record()
        with store.use("e0") as session:  # e1 -> host, e0 -> device on the copy stream
            assert not compute_done.query()  # use returned while the compute still runs
            moved = store._transfers.pending(slot_key(session.slot))  # None: already complete
            if moved is not None:
                moved.synchronize()
            assert not compute_done.query()  # the move finished first
            values = [t.cpu() for s in session.state for t in s]  # after the compute (stream order)
        assert all(float(t.min()) == float(t.max()) == 1.0 for t in values)
        with store.use("e1") as session:
            assert all(float(t.min()) == float(t.max()) == 2.0 for s in session.state for t in s)
    finally:
        store.close()
