"""Host buffers: the chunk plan within a budget (pinned = power-of-two chunks) and buffer reuse."""

from __future__ import annotations

from t2mem_sessions.host import CHUNK_TARGET_BYTES, HostPool, plan_chunks

REFERENCE_BYTES = 38_117_376
GIB = 1 << 30


def test_unpinned_plan_fills_the_budget_exactly():
    chunks = plan_chunks(REFERENCE_BYTES, 16 * GIB, pinned=False)
    assert sum(chunks) == 16 * GIB // REFERENCE_BYTES
    assert all(n * REFERENCE_BYTES <= CHUNK_TARGET_BYTES for n in chunks)


def test_pinned_plan_uses_power_of_two_chunks_within_the_budget():
    chunks = plan_chunks(REFERENCE_BYTES, 16 * GIB, pinned=True)
    assert chunks == [28] * 16  # 1 GiB chunks hold 28 states each
    small = plan_chunks(REFERENCE_BYTES, 100 * 2**20, pinned=True)
    assert small == [1]  # a 64 MiB chunk; the 36 MiB left cannot hold a power-of-two chunk >= one state


def test_pool_reuses_buffers_and_allocates_chunk_by_chunk(spec):
    pool = HostPool(spec, [2, 1], pinned=False)
    assert pool.capacity == 3 and pool.allocated_bytes == 0
    first = pool.acquire()
    assert pool.allocated_bytes == 2 * spec.nbytes
    first.blocks.w1[0].fill_(3.0)
    assert first.flat[0] == 3.0 and len(first.bytes) == spec.nbytes
    pool.release(first)
    again = pool.acquire()
    assert again.flat.data_ptr() == first.flat.data_ptr()
    second, third = pool.acquire(), pool.acquire()
    assert pool.in_use == 3 and pool.allocated_bytes == 3 * spec.nbytes
    assert len({b.flat.data_ptr() for b in (again, second, third)}) == 3


def test_preallocated_chunks_are_all_handed_out(spec):
    pool = HostPool(spec, [2, 3], pinned=False)
    pool.preallocate()
    assert pool.allocated_bytes == 5 * spec.nbytes
    buffers = [pool.acquire() for _ in range(5)]
    assert len({b.flat.data_ptr() for b in buffers}) == 5
    assert pool.allocated_bytes == 5 * spec.nbytes  # nothing allocated after startup
