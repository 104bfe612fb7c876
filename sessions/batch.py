"""The fast states of one batch of episodes, for the engine: gather them, run, commit them back.

``StateBatch`` hides where the states live. When the batch's slots are consecutive in the slot
pool its states are views of the slots themselves (a write in place lands in the pool and
``commit`` has nothing to do); otherwise they are gathered into preallocated staging buffers and
``commit`` copies the written rows back. Either way no state-sized buffer is allocated per batch.

A write is checked before it is kept: ``keep(rows)`` before an in-place write (in the pool: the
rows' states copied into the staging buffers, which a pool batch does not otherwise use; staged:
nothing, the slots still hold them), ``magnitudes(rows)`` after it (each row's largest |value|),
``undo(rows)`` for the rows refused (in the pool: copied back; staged: they are simply not
committed).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from t2mem.memory import FastState
from t2mem_sessions.pool import SlotPool, Staging, contiguous_range
from t2mem_sessions.session import Session
from t2mem_sessions.spec import largest_magnitude


class StateBatch:
    """Per-layer states ``[B, ...]`` of ``B`` held sessions, in the order given."""

    def __init__(self, pool: SlotPool, staging: Staging, sessions: Sequence[Session]) -> None:
        self.slots = [s.slot for s in sessions]
        span = contiguous_range(self.slots)
        self.in_pool = span is not None  # views of the slots: writes land in place
        if span is None:
            self.states: list[FastState] = staging.gather(self.slots)
        else:  # one slot: its cached views
            self.states = pool.view(span[0]) if len(self.slots) == 1 else pool.range_view(*span)
        self._staging = staging
        self._pool = pool
        self._kept: set[int] = set()

    def __len__(self) -> int:
        return len(self.slots)

    def rows(self, start: int, stop: int) -> list[FastState]:
        """Views of rows ``start:stop`` of every layer (a write into them is a write into the batch)."""
        if (start, stop) == (0, len(self.slots)):
            return self.states
        return [s.map(lambda t: t[start:stop]) for s in self.states]

    def row_blocks(self, row: int) -> FastState:
        """Batch row ``row`` as four strided field blocks ``[L,...]`` (its slot, or its staging row)."""
        if self.in_pool:
            return self._pool.slot_blocks(self.slots[row])
        return self._staging.row_blocks(row)

    def keep(self, rows: Sequence[int]) -> None:
        """Before an in-place write of ``rows``: keep their states for ``undo`` (in the pool: one copy
        of each row's state into its staging row; staged: nothing)."""
        if not self.in_pool:
            return
        for row in rows:
            for kept, live in zip(self._staging.row_blocks(row), self._pool.slot_blocks(self.slots[row])):
                kept.copy_(live)
            self._kept.add(row)

    def undo(self, rows: Sequence[int]) -> None:
        """Put back the states of ``rows`` as ``keep`` found them (staged rows: left uncommitted)."""
        if not self.in_pool:
            return
        for row in rows:
            if row not in self._kept:
                raise ValueError(f"row {row}: expected a row kept before its write")
            for live, kept in zip(self._pool.slot_blocks(self.slots[row]), self._staging.row_blocks(row)):
                live.copy_(kept)

    def magnitudes(self, rows: Sequence[int]) -> list[float]:
        """Each row's largest |value| (NaN when it holds a NaN), one host sync for all rows. Cost:
        one ``aminmax`` pass over each row's state (``t2mem_sessions.spec.largest_magnitude``)."""
        if not rows:
            return []
        per_row = []
        for row in rows:  # each layer's field of one row is contiguous
            chunks = [block[layer] for block in self.row_blocks(row) for layer in range(len(block))]
            per_row.append(largest_magnitude(chunks))
        return torch.stack(per_row).tolist()

    def commit(self, rows: Sequence[int]) -> None:
        """Store rows ``rows`` of the batch (written in place) into their sessions' slots. Rows left
        out must not have been changed: in the pool they are the slots themselves."""
        if self.in_pool or not rows:
            return
        rows = sorted(set(rows))
        if len(rows) == len(self.slots):
            self._staging.scatter(self.slots, self.states)
            return
        picked = [s.map(lambda t: t[rows]) for s in self.states]  # [len(rows), ...] copies
        self._staging.scatter([self.slots[i] for i in rows], picked)


class Batcher:
    """Reusable staging for batches of up to ``capacity`` episodes (one per engine worker)."""

    def __init__(self, pool: SlotPool, capacity: int) -> None:
        self._pool = pool
        self._staging = Staging(pool, capacity)

    def gather(self, sessions: Sequence[Session]) -> StateBatch:
        """The states of ``sessions`` (held with ``store.use``); valid until the next ``gather``."""
        return StateBatch(self._pool, self._staging, sessions)
