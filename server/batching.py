"""The scheduler's queue: a bounded FIFO of keyed requests, taken in batches of distinct keys.

Requests of one key (an episode) leave the queue in arrival order and never two in one batch;
``take`` forms a batch from the oldest request of each key, up to ``max_batch`` keys, waiting at
most ``max_delay_s`` after the first one for more keys to arrive (0: take what is there now).
``put`` never blocks: past ``limit`` waiting requests it raises ``QueueFull`` (the caller turns
that into an "overloaded" reply), after ``close`` it raises ``QueueClosed``. Thread-safe:
producers run on the event loop, the consumer is the engine's worker thread.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class QueueFull(Exception):
    def __init__(self, depth: int, limit: int) -> None:
        super().__init__(f"queue: {depth} requests waiting (limit {limit})")
        self.depth = depth
        self.limit = limit


class QueueClosed(Exception):
    """The queue accepts nothing more (the server is shutting down)."""


class BatchQueue(Generic[T]):
    def __init__(self, limit: int, key: Callable[[T], str]) -> None:
        if limit < 1:
            raise ValueError(f"limit: expected >= 1, got {limit}")
        self.limit = limit
        self._key = key
        self._items: deque[T] = deque()
        self._cond = threading.Condition()
        self._closed = False

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    @property
    def closed(self) -> bool:
        return self._closed

    def put(self, item: T) -> int:
        """Append ``item``; returns the queue depth after it. Raises ``QueueFull`` / ``QueueClosed``."""
        with self._cond:
            if self._closed:
                raise QueueClosed()
            if len(self._items) >= self.limit:
                raise QueueFull(len(self._items), self.limit)
            self._items.append(item)
            self._cond.notify()
            return len(self._items)

    def close(self) -> None:
        """Refuse new items; ``take`` still returns what is queued, then None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def take(self, max_batch: int, max_delay_s: float, idle_timeout_s: float | None = None) -> list[T] | None:
        """The next batch (oldest request per key, at most ``max_batch``), removed from the queue.

        Blocks until a request is queued. Returns [] when ``idle_timeout_s`` passes with nothing
        queued, None once the queue is closed and empty.
        """
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout=idle_timeout_s):
                return []
            if not self._items:
                return None
            deadline = time.monotonic() + max_delay_s
            while True:
                picked = self._pick(max_batch)
                left = deadline - time.monotonic()
                if len(picked) >= max_batch or left <= 0 or self._closed:
                    break
                self._cond.wait(left)
            chosen = set(map(id, picked))
            self._items = deque(item for item in self._items if id(item) not in chosen)
            return picked

    def _pick(self, max_batch: int) -> list[T]:
        seen: set[str] = set()
        picked: list[T] = []
        for item in self._items:
            k = self._key(item)
            if k in seen:
                continue
            seen.add(k)
            picked.append(item)
            if len(picked) == max_batch:
                break
        return picked
