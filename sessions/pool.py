"""The device tier: a preallocated pool of state slots on the model's device.

Storage is one allocation holding four field blocks ``[L,S,...]`` (w1 [L,S,H,d,h], b1 [L,S,H,h],
w2 [L,S,H,h,d], b2 [L,S,H,d]), so each layer's field is one contiguous ``[S, ...]`` tensor and one
episode's state is four strided slices ``block[:, slot]``. An episode on the device tier owns one
slot index.

Which calls copy:

* ``view``, ``range_view``, ``slot_blocks``, ``fields``,
  ``Staging.row_blocks``                                      zero-copy views.
* ``Staging.gather(slots)``                                    copies the slots into the staging buffers.
* ``Staging.scatter(slots, states)``                           copies states into the slots (index_copy_).
* ``copy_to_host``, ``copy_from_host``, ``load``, ``load_blocks``  one copy of one episode's state.

``copy_to_host`` / ``copy_from_host`` copy on the current stream and wait for it (a plain,
blocking move, e.g. for a benchmark); the store moves states through ``t2mem_sessions.transfer``
instead, which on CUDA neither blocks the caller nor queues behind other episodes' compute.

The pool does no locking: the store decides who may touch which slot.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from t2mem.memory import FastState
from t2mem_sessions.errors import InvalidArgument
from t2mem_sessions.spec import StateSpec
from t2mem_sessions.transfer import copy_blocks


class SlotPool:
    """``slots`` episode states on ``spec.device``, zero-initialised at construction."""

    def __init__(self, spec: StateSpec, slots: int) -> None:
        if slots < 1:
            raise InvalidArgument("slots", "at least 1 device slot", slots)
        self.spec = spec
        self.slots = slots
        self._cuda = spec.device.type == "cuda"
        self._backing = torch.zeros(slots * spec.numel, dtype=spec.dtype, device=spec.device)
        self._blocks = _carve(self._backing, spec, slots)
        self.fields: list[FastState] = _layers(self._blocks)  # per layer: fields [S,...], contiguous
        self._views: list[list[FastState] | None] = [None] * slots

    @property
    def nbytes(self) -> int:
        return self._backing.numel() * self._backing.element_size()

    # -- zero-copy views -----------------------------------------------------------------------

    def view(self, slot: int) -> list[FastState]:
        """Slot ``slot`` as one ``FastState`` per layer with batch 1 (cached views, no copy)."""
        views = self._views[slot]
        if views is None:
            views = self.range_view(slot, slot + 1)
            self._views[slot] = views
        return views

    def range_view(self, start: int, stop: int) -> list[FastState]:
        """Consecutive slots ``start..stop-1`` as one ``FastState`` per layer with batch ``stop - start``."""
        if not 0 <= start < stop <= self.slots:
            raise InvalidArgument("slot range", f"0 <= start < stop <= {self.slots}", (start, stop))
        return [state.map(lambda t: t[start:stop]) for state in self.fields]

    def slot_blocks(self, slot: int) -> FastState:
        """One slot as four strided field blocks ``[L,...]`` (no copy): what a tier move copies."""
        return self._blocks.map(lambda t: t[:, slot])

    # -- single-episode copies -----------------------------------------------------------------

    def load(self, slot: int, states: Sequence[FastState]) -> None:
        """Copy a state (a ``FastState`` per layer, fields ``[1,...]``, any device) into ``slot``."""
        for dst, src in zip(self.view(slot), states):
            for d, s in zip(dst, src):
                d.copy_(s)

    def load_blocks(self, slot: int, blocks: FastState) -> None:
        """Copy field blocks ``[L,...]`` (any device) into ``slot``, e.g. W0 for a reset."""
        copy_blocks(self.slot_blocks(slot), blocks, non_blocking=False)

    def copy_to_host(self, slot: int, host: FastState) -> None:
        """Copy ``slot`` into host field blocks ``[L,...]``; returns when the host copy is complete."""
        copy_blocks(host, self.slot_blocks(slot), non_blocking=self._cuda)
        self._wait()

    def copy_from_host(self, slot: int, host: FastState) -> None:
        """Copy host field blocks ``[L,...]`` into ``slot``; returns when the host buffer may be reused."""
        copy_blocks(self.slot_blocks(slot), host, non_blocking=self._cuda)
        self._wait()

    def _wait(self) -> None:
        """On CUDA, wait for the copies just enqueued on the current stream (and what precedes them)."""
        if self._cuda:
            done = torch.cuda.Event()
            done.record()
            done.synchronize()


class Staging:
    """Reusable ``[capacity, ...]`` buffers for batched gather/scatter. One per worker thread."""

    def __init__(self, pool: SlotPool, capacity: int) -> None:
        if capacity < 1:
            raise InvalidArgument("capacity", "a staging batch of at least 1", capacity)
        self.pool = pool
        self.capacity = capacity
        spec = pool.spec
        self._blocks = _carve(
            torch.zeros(capacity * spec.numel, dtype=spec.dtype, device=spec.device), spec, capacity
        )
        self._buffers = _layers(self._blocks)
        self._index = torch.zeros(capacity, dtype=torch.long, device=spec.device)

    def gather(self, slots: Sequence[int]) -> list[FastState]:
        """Copy the given slots into the staging buffers; returns views with batch ``len(slots)``.

        The views stay valid until the next ``gather`` on this staging object.
        """
        index = self._load_index(slots, unique=False)
        batch = len(slots)
        out = []
        for src, buf in zip(self.pool.fields, self._buffers):
            out.append(FastState(*(torch.index_select(s, 0, index, out=b[:batch]) for s, b in zip(src, buf))))
        return out

    def row_blocks(self, row: int) -> FastState:
        """Staging row ``row`` as four strided field blocks ``[L,...]`` (no copy)."""
        if not 0 <= row < self.capacity:
            raise InvalidArgument("row", f"a staging row in [0, {self.capacity})", row)
        return self._blocks.map(lambda t: t[:, row])

    def scatter(self, slots: Sequence[int], states: Sequence[FastState]) -> None:
        """Copy ``states`` (fields ``[len(slots),...]``) into the given (distinct) slots with index_copy_."""
        self.pool.spec.check_states(states, batch=len(slots))
        index = self._load_index(slots, unique=True)
        for dst, src in zip(self.pool.fields, states):
            for d, s in zip(dst, src):
                d.index_copy_(0, index, s)

    def _load_index(self, slots: Sequence[int], *, unique: bool) -> torch.Tensor:
        batch = len(slots)
        if not 1 <= batch <= self.capacity:
            raise InvalidArgument("slots", f"1 to {self.capacity} slot indices", batch)
        if any(not 0 <= s < self.pool.slots for s in slots):
            raise InvalidArgument("slots", f"indices in [0, {self.pool.slots})", list(slots))
        if unique and len(set(slots)) != batch:
            raise InvalidArgument("slots", "distinct slot indices for a scatter", list(slots))
        index = self._index[:batch]
        index.copy_(torch.as_tensor(slots, dtype=torch.long))
        return index


def contiguous_range(slots: Sequence[int]) -> tuple[int, int] | None:
    """``(start, stop)`` when ``slots`` are consecutive ascending indices (use ``range_view``), else None."""
    if not slots:
        return None
    start = slots[0]
    for offset, slot in enumerate(slots):
        if slot != start + offset:
            return None
    return start, start + len(slots)


def _carve(backing: torch.Tensor, spec: StateSpec, count: int) -> FastState:
    """Four field blocks ``[L, count, ...]`` laid out back to back in ``backing`` (no copy)."""
    blocks, offset = [], 0
    for shape, numel in zip(spec.field_shapes(), spec.field_numels()):
        size = spec.layers * count * numel
        blocks.append(backing[offset : offset + size].view(spec.layers, count, *shape))
        offset += size
    return FastState(*blocks)


def _layers(blocks: FastState) -> list[FastState]:
    """Per-layer ``FastState`` of contiguous ``[count, ...]`` fields from ``[L, count, ...]`` blocks."""
    return [FastState(*(block[layer] for block in blocks)) for layer in range(blocks.w1.shape[0])]
