"""The scheduler's queue: a bounded FIFO of keyed requests, taken in batches of distinct keys.

Requests of one key (an episode) leave the queue in arrival order and never two in one batch;
``take`` forms a batch from the oldest request of each key, up to ``max_batch`` keys, waiting at
most ``max_delay_s`` after the first one for more keys to arrive (0: take what is there now).

Returning keys. With ``return_wait_s`` > 0 the queue also waits for the keys it expects back: a
key the consumer marked ``answered`` whose last request came back within ``return_wait_s`` of
its previous answer (a robot sending its next request as soon as it has a reply). ``take`` then
waits until every expected key is queued, the batch is full, or ``return_wait_s`` has passed
since the latest of their answers. A key that comes back later than that (a robot executing its
chunk before it asks again) is not expected, so a lone robot, or robots on a control clock, are
never waited for; robots sending back to back share full batches instead of the first of them
taking a batch of its own while the rest are still on their way.
``put`` never blocks: past ``limit`` waiting requests it raises ``QueueFull`` (the caller turns
that into an "overloaded" reply), after ``close`` it raises ``QueueClosed``. Thread-safe:
producers run on the event loop, the consumer is the engine's worker thread.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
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
    def __init__(self, limit: int, key: Callable[[T], str], return_wait_s: float = 0.0) -> None:
        if limit < 1:
            raise ValueError(f"limit: expected >= 1, got {limit}")
        if not return_wait_s >= 0:
            raise ValueError(f"return_wait_s: expected >= 0, got {return_wait_s}")
        self.limit = limit
        self.return_wait_s = return_wait_s
        self._key = key
        self._items: deque[T] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._answered: dict[str, float] = {}  # key -> when its last request was answered (monotonic)
        self._returns_fast: set[str] = set()  # keys whose last request came within return_wait_s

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
            self._note_return(self._key(item))
            self._cond.notify()
            return len(self._items)

    def answered(self, keys: Iterable[str]) -> None:
        """The consumer answered the last requests of ``keys`` now (their next ones may be expected).
        A key already queued again came back before this call: it returns fast."""
        if self.return_wait_s <= 0:
            return
        now = time.monotonic()
        with self._cond:
            queued = {self._key(item) for item in self._items}
            for k in keys:
                if k in queued:
                    self._returns_fast.add(k)
                else:
                    self._answered[k] = now

    def _note_return(self, key: str) -> None:
        answered = self._answered.pop(key, None)
        if answered is None:
            return
        if time.monotonic() - answered <= self.return_wait_s:
            self._returns_fast.add(key)
        else:
            self._returns_fast.discard(key)

    def _returns_due(self, picked: list[T]) -> float | None:
        """When waiting for the expected keys not in ``picked`` ends (monotonic), or None: none.
        A key not back within ``return_wait_s`` of its answer is no longer expected."""
        if not self._answered:
            return None
        now, queued, due = time.monotonic(), {self._key(item) for item in picked}, []
        for k, t in list(self._answered.items()):
            if t + self.return_wait_s <= now:
                del self._answered[k]
                self._returns_fast.discard(k)
            elif k in self._returns_fast and k not in queued:
                due.append(t)
        return max(due) + self.return_wait_s if due else None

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
                returns = self._returns_due(picked) if len(picked) < max_batch else None
                left = max(deadline, returns or 0.0) - time.monotonic()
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
