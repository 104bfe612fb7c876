"""The device slot pool: zero-copy views, contiguous ranges, batched gather/scatter."""

from __future__ import annotations

from contextlib import ExitStack

import pytest
import torch

from t2mem_sessions import Batcher, InvalidArgument, Session, SlotPool, Staging, contiguous_range


def _numbered(pool: SlotPool) -> None:
    """Every scalar of slot s equals s (so a gathered row says which slot it came from)."""
    for layer in pool.fields:
        for tensor in layer:
            tensor.copy_(torch.arange(pool.slots, dtype=tensor.dtype).view(-1, *([1] * (tensor.dim() - 1))))


def test_fields_are_contiguous_slot_major_tensors(spec):
    pool = SlotPool(spec, slots=5)
    assert len(pool.fields) == spec.layers
    assert all(t.is_contiguous() and t.shape[0] == 5 for layer in pool.fields for t in layer)
    assert pool.nbytes == 5 * spec.nbytes


def test_view_is_zero_copy(spec):
    pool = SlotPool(spec, slots=4)
    views = pool.view(2)
    assert tuple(views[0].w1.shape) == (1, 2, 4, 8)
    views[1].b1.fill_(5.0)
    assert bool((pool.fields[1].b1[2] == 5.0).all()) and not bool((pool.fields[1].b1[1] == 5.0).any())
    assert views[0].w1.data_ptr() == pool.fields[0].w1[2].data_ptr()
    assert pool.view(2) is views  # cached


def test_range_view_and_contiguous_range(spec):
    pool = SlotPool(spec, slots=6)
    _numbered(pool)
    assert contiguous_range([2, 3, 4]) == (2, 5)
    assert (
        contiguous_range([2, 4]) is None and contiguous_range([3, 2]) is None and contiguous_range([]) is None
    )
    batch = pool.range_view(*contiguous_range([2, 3, 4]))
    assert batch[0].w2.shape[0] == 3 and batch[0].w2.data_ptr() == pool.fields[0].w2[2].data_ptr()
    assert batch[1].b2[:, 0, 0].tolist() == [2.0, 3.0, 4.0]
    with pytest.raises(InvalidArgument, match="slot range"):
        pool.range_view(4, 7)


def test_gather_and_scatter_address_slots_by_index(spec):
    pool = SlotPool(spec, slots=6)
    _numbered(pool)
    staging = Staging(pool, capacity=4)
    gathered = staging.gather([5, 1, 3])
    assert gathered[1].w1[:, 0, 0, 0].tolist() == [5.0, 1.0, 3.0]
    first_ptr = gathered[0].w1.data_ptr()
    updated = [layer.map(lambda t: t * 10) for layer in gathered]
    staging.scatter([5, 1, 3], updated)
    assert pool.fields[0].b1[:, 0, 0].tolist() == [0.0, 10.0, 2.0, 30.0, 4.0, 50.0]
    again = staging.gather([0, 2])
    assert again[0].w1.data_ptr() == first_ptr  # the staging buffers are reused, not reallocated
    assert again[0].w1[:, 0, 0, 0].tolist() == [0.0, 2.0]


def test_scatter_refuses_duplicates_and_bad_shapes(spec):
    pool = SlotPool(spec, slots=4)
    staging = Staging(pool, capacity=4)
    states = staging.gather([0, 1])
    with pytest.raises(InvalidArgument, match="distinct"):
        staging.scatter([1, 1], states)
    with pytest.raises(InvalidArgument, match=r"states\[0\]\.w1"):
        staging.scatter([0, 1, 2], states)
    with pytest.raises(InvalidArgument, match="slots"):
        staging.gather([0, 9])
    with pytest.raises(InvalidArgument, match="1 to 4"):
        staging.gather([0, 1, 2, 3, 0])


def test_slot_blocks_are_strided_views_of_one_slot(spec):
    pool = SlotPool(spec, slots=3)
    _numbered(pool)
    blocks = pool.slot_blocks(1)
    assert [tuple(t.shape) for t in blocks] == [(2, 2, 4, 8), (2, 2, 8), (2, 2, 8, 4), (2, 2, 4)]
    assert all(bool((t == 1.0).all()) for t in blocks)
    assert blocks.w2[1].data_ptr() == pool.fields[1].w2[1].data_ptr()


def test_host_round_trip_is_bit_exact(spec):
    pool = SlotPool(spec, slots=2)
    for layer in pool.view(1):
        for tensor in layer:
            tensor.copy_(torch.randn(tensor.shape))
    original = [layer.map(lambda t: t.clone()) for layer in pool.view(1)]
    host = spec.flat_blocks(torch.empty(spec.numel))
    pool.copy_to_host(1, host)
    pool.copy_from_host(0, host)
    assert all(torch.equal(a, b) for la, lb in zip(original, pool.view(0)) for a, b in zip(la, lb))
    assert not torch.equal(pool.view(0)[0].w1, pool.view(1)[1].w1)


def test_a_batched_request_through_the_store(make_store, fill, read_state):
    """The engine's pattern: hold a batch, gather its states, write some rows in place, commit them."""
    store = make_store(device=4, host=2, disk=4)
    ids = [f"e{i}" for i in range(6)]
    for i, episode in enumerate(ids):
        fill(store, episode, float(i))
    batch = sorted(["e1", "e4", "e2"])  # e1 and e2 were evicted; use() brings them back
    written = [i for i, e in enumerate(batch) if e in ("e1", "e4")]
    batcher = store.batcher(capacity=4)
    for _ in range(2):  # the second batch finds the slots of the first
        with ExitStack() as stack:
            sessions = [stack.enter_context(store.use(e)) for e in batch]
            gathered = batcher.gather(sessions)  # [3, ...] per field
            for layer in gathered.states:
                for t in layer:
                    t[written] = t[written] * 2 + 1
            gathered.commit(written)
            for session in sessions:
                session.commit(session.next_step, b"done")
    for i, episode in enumerate(ids):
        expected = (2.0 * i + 1) * 2 + 1 if episode in ("e1", "e4") else float(i)
        assert all(bool((t == expected).all()) for layer in read_state(store, episode) for t in layer), (
            episode
        )


def test_a_lone_episodes_batch_is_its_slot_and_a_write_lands_there(make_store, fill, read_state):
    """One episode (a lone robot): the batch is its slot's own views, rows of the whole batch are
    those views, and a write into them is the slot's new state with nothing to commit."""
    store = make_store(device=4, host=2, disk=4)
    fill(store, "solo", 3.0)
    batcher = store.batcher(capacity=4)
    with store.use("solo") as session:
        batch = batcher.gather([session])
        assert batch.in_pool and batch.rows(0, 1) is batch.states
        for layer in batch.rows(0, 1):
            for t in layer:
                t.mul_(2)  # in place, as the engine's writes are
        batch.commit([0])
        session.commit(session.next_step, b"done")
    assert all(bool((t == 6.0).all()) for layer in read_state(store, "solo") for t in layer)


def _sessions(pool: SlotPool, slots: list[int]) -> list[Session]:
    out = []
    for slot in slots:
        session = Session(f"e{slot}", pool.spec, 0.0)
        session.attach(slot, pool.view(slot))
        out.append(session)
    return out


@pytest.mark.parametrize(("slots", "in_pool"), [([1, 2, 3], True), ([4, 0, 2], False)])
def test_a_batch_keeps_undoes_and_measures_its_rows(spec, slots, in_pool):
    """A write in place (in the pool) or into the staged copies (not committed) is undone exactly;
    each row's largest magnitude is measured (NaN for a NaN)."""
    pool = SlotPool(spec, slots=5)
    _numbered(pool)
    before = pool.fields[1].w2.clone()
    batch = Batcher(pool, capacity=3).gather(_sessions(pool, slots))
    assert batch.in_pool is in_pool
    batch.keep([0, 2])
    for layer in batch.states:  # the "write": rows 0 and 2 of every field
        for tensor in layer:
            tensor[0].fill_(float("nan"))
            tensor[2].mul_(-3.0)
    assert batch.magnitudes([0, 1, 2])[1:] == [float(slots[1]), 3.0 * slots[2]]
    assert batch.magnitudes([0])[0] != batch.magnitudes([0])[0]  # NaN
    batch.undo([0, 2])
    batch.commit([1])  # row 1 was not written: nothing to store
    assert torch.equal(pool.fields[1].w2, before)  # the slots are as they were
    if in_pool:  # the batch is the slots themselves
        assert batch.magnitudes([0, 1, 2]) == [float(s) for s in slots]
        with pytest.raises(ValueError, match="row 1: expected a row kept before its write"):
            batch.undo([1])
