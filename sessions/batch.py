"""The fast states of one batch of episodes, for the engine: gather them, run, commit them back.

``StateBatch`` hides where the states live. When the batch's slots are consecutive in the slot
pool its states are views of the slots themselves (a write in place lands in the pool and
``commit`` has nothing to do); otherwise they are gathered into preallocated staging buffers and
``commit`` copies the written rows back. Either way no state-sized buffer is allocated per batch.
"""

from __future__ import annotations

from collections.abc import Sequence

from t2mem.memory import FastState
from t2mem_sessions.pool import SlotPool, Staging, contiguous_range
from t2mem_sessions.session import Session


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

    def __len__(self) -> int:
        return len(self.slots)

    def rows(self, start: int, stop: int) -> list[FastState]:
        """Views of rows ``start:stop`` of every layer (a write into them is a write into the batch)."""
        if (start, stop) == (0, len(self.slots)):
            return self.states
        return [s.map(lambda t: t[start:stop]) for s in self.states]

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
