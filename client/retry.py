"""Retries with capped exponential backoff for calls that are safe to repeat.

Every episode call carries its step number and the server answers a repeat of the last step from
its cache, so re-sending the *same* request after a lost connection or a deadline is exactly-once.
Only failures where the request did not take effect or may be repeated are retried
(``Unavailable``, ``Overloaded``, ``DeadlineExceeded``); protocol errors (a wrong step, an unknown
episode, a bad field) surface at once. A server's Retry-After hint lengthens a wait (up to
``max_s``).
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TypeVar

from t2mem_client.errors import DeadlineExceeded, Overloaded, T2MemError, Unavailable

T = TypeVar("T")

RETRYABLE: tuple[type[T2MemError], ...] = (Unavailable, Overloaded, DeadlineExceeded)


@dataclass(frozen=True)
class RetryPolicy:
    """``retries`` further attempts after the first; delays ``base_s * 2**k`` capped at ``max_s``,
    each scaled by a random factor in ``[1 - jitter, 1]``."""

    retries: int = 3
    base_s: float = 0.05
    max_s: float = 2.0
    jitter: float = 0.5

    def __post_init__(self) -> None:
        if self.retries < 0:
            raise ValueError(f"retries: expected >= 0, got {self.retries}")
        if self.base_s < 0 or self.max_s < self.base_s:
            raise ValueError(f"base_s, max_s: expected 0 <= base_s <= max_s, got {self.base_s}, {self.max_s}")
        if not 0 <= self.jitter <= 1:
            raise ValueError(f"jitter: expected a fraction in [0, 1], got {self.jitter}")

    def delays(self, rng: random.Random | None = None) -> Iterator[float]:
        """The sleep before each retry, in seconds (``retries`` values)."""
        rng = rng or random.Random()
        for k in range(self.retries):
            delay = min(self.max_s, self.base_s * 2**k)
            yield delay * (1 - self.jitter * rng.random())


def call_with_retries(
    call: Callable[[], T],
    policy: RetryPolicy,
    sleep: Callable[[float], None] = time.sleep,
    on_retry: Callable[[int, T2MemError], None] | None = None,
) -> T:
    """``call()``, repeated after a retryable error until it succeeds or the retries run out.

    ``on_retry(attempt, error)`` is told of each failure that is retried (attempt 1 = the first
    retry). The last error is raised with ``attempts`` set to the number of calls made.
    """
    delays = policy.delays()
    attempt = 0
    while True:
        try:
            return call()
        except RETRYABLE as error:
            delay = next(delays, None)
            if delay is None:
                error.attempts = attempt + 1
                raise
            attempt += 1
            if on_retry is not None:
                on_retry(attempt, error)
            sleep(min(policy.max_s, max(delay, error.retry_after_s or 0.0)))
