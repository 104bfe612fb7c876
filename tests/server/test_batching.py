"""The scheduler's queue: distinct episodes per batch, arrival order per episode, bounds, delay."""

from __future__ import annotations

import threading
import time

import pytest

from t2mem_server.batching import BatchQueue, QueueClosed, QueueFull


def _queue(limit: int = 100) -> BatchQueue[tuple[str, int]]:
    return BatchQueue(limit, key=lambda item: item[0])


def test_one_request_per_episode_per_batch_in_arrival_order():
    q = _queue()
    for item in [("a", 0), ("a", 1), ("b", 0), ("a", 2), ("c", 0), ("b", 1)]:
        q.put(item)
    assert q.take(8, 0.0) == [("a", 0), ("b", 0), ("c", 0)]
    assert q.take(8, 0.0) == [("a", 1), ("b", 1)]
    assert q.take(8, 0.0) == [("a", 2)]
    assert len(q) == 0


def test_max_batch_takes_the_oldest_episodes_first():
    q = _queue()
    for ep in "abcde":
        q.put((ep, 0))
    assert [ep for ep, _ in q.take(3, 0.0)] == ["a", "b", "c"]
    assert [ep for ep, _ in q.take(3, 0.0)] == ["d", "e"]


def test_full_queue_refuses_and_keeps_what_it_holds():
    q = _queue(limit=2)
    q.put(("a", 0))
    q.put(("b", 0))
    with pytest.raises(QueueFull) as err:
        q.put(("c", 0))
    assert (err.value.depth, err.value.limit) == (2, 2)
    assert q.take(8, 0.0) == [("a", 0), ("b", 0)]
    assert q.put(("c", 0)) == 1


def test_close_drains_then_ends():
    q = _queue()
    q.put(("a", 0))
    q.put(("a", 1))
    q.close()
    with pytest.raises(QueueClosed):
        q.put(("b", 0))
    assert q.take(8, 0.0) == [("a", 0)]
    assert q.take(8, 0.0) == [("a", 1)]
    assert q.take(8, 0.0) is None


def test_idle_timeout_returns_empty():
    assert _queue().take(8, 0.0, idle_timeout_s=0.01) == []


def test_zero_delay_does_not_wait_for_more():
    q = _queue()
    q.put(("a", 0))
    started = time.monotonic()
    assert q.take(8, 0.0) == [("a", 0)]
    assert time.monotonic() - started < 0.05


def test_delay_collects_episodes_arriving_in_the_window():
    q = _queue()
    q.put(("a", 0))

    def late() -> None:
        time.sleep(0.02)
        q.put(("b", 0))
        q.put(("b", 1))  # same episode: waits for the next batch
        q.put(("c", 0))

    threading.Thread(target=late).start()
    started = time.monotonic()
    batch = q.take(3, 2.0)
    assert batch == [("a", 0), ("b", 0), ("c", 0)]
    assert time.monotonic() - started < 1.0  # full batch: no need to wait out the delay
    assert q.take(3, 0.0) == [("b", 1)]


def test_delay_is_bounded():
    q = _queue()
    q.put(("a", 0))
    started = time.monotonic()
    assert q.take(4, 0.05) == [("a", 0)]
    assert 0.04 <= time.monotonic() - started < 1.0


def _back_to_back(q: BatchQueue[tuple[str, int]], keys: str, step: int) -> None:
    """One round of ``keys`` sent, batched and answered, each sent again at once (fast returns)."""
    for k in keys:
        q.put((k, step))
    assert [k for k, _ in q.take(8, 0.0)] == list(keys)
    q.answered(keys)


def test_keys_that_come_back_at_once_are_waited_for():
    q = BatchQueue(100, key=lambda item: item[0], return_wait_s=5.0)
    _back_to_back(q, "ab", 0)  # first answers: nothing known about their returns yet
    _back_to_back(q, "ab", 1)  # both came back at once: expected from now on
    q.put(("a", 2))
    threading.Timer(0.05, q.put, args=(("b", 2),)).start()
    started = time.monotonic()
    assert q.take(8, 0.0) == [("a", 2), ("b", 2)]  # a waited for b instead of a batch of its own
    assert time.monotonic() - started < 4.0  # until b came, not the whole wait


def test_a_key_already_queued_when_answered_returns_fast():
    q = BatchQueue(100, key=lambda item: item[0], return_wait_s=5.0)
    _back_to_back(q, "ab", 0)
    q.put(("a", 1))
    q.put(("b", 1))
    q.take(8, 0.0)
    q.put(("b", 2))  # b's next request arrives before its answer is marked
    q.answered("ab")
    q.put(("a", 2))  # a came back fast after its answer
    assert q.take(8, 0.0) == [("b", 2), ("a", 2)]
    q.answered("ab")
    q.put(("a", 3))
    threading.Timer(0.05, q.put, args=(("b", 3),)).start()
    assert q.take(8, 0.0) == [("a", 3), ("b", 3)]  # b is expected too


def test_a_key_that_came_back_late_is_not_waited_for():
    q = BatchQueue(100, key=lambda item: item[0], return_wait_s=1.0)
    _back_to_back(q, "ab", 0)
    q.put(("a", 1))
    time.sleep(1.1)  # b comes back after the wait: a robot executing its chunk first
    q.put(("b", 1))
    assert [k for k, _ in q.take(8, 0.0)] == ["a", "b"]
    q.answered("ab")
    q.put(("a", 2))
    started = time.monotonic()
    assert q.take(8, 0.0) == [("a", 2)]
    assert time.monotonic() - started < 0.9  # b is not expected: no wait


def test_a_lone_key_and_a_key_that_never_comes_back_bound_the_wait():
    q = BatchQueue(100, key=lambda item: item[0], return_wait_s=5.0)
    _back_to_back(q, "a", 0)
    _back_to_back(q, "a", 1)
    q.put(("a", 2))
    started = time.monotonic()
    assert q.take(8, 0.0) == [("a", 2)]  # nothing else expected
    assert time.monotonic() - started < 4.0
    q = BatchQueue(100, key=lambda item: item[0], return_wait_s=0.2)
    _back_to_back(q, "ab", 0)
    _back_to_back(q, "ab", 1)
    q.put(("a", 2))  # b never sends again (its episode ended elsewhere)
    started = time.monotonic()
    assert q.take(8, 0.0) == [("a", 2)]
    assert 0.15 <= time.monotonic() - started < 4.0
    q.put(("a", 3))
    assert q.take(8, 0.0) == [("a", 3)]  # b no longer expected after one missed wait


def test_return_wait_is_checked():
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="return_wait_s: expected >= 0"):
            BatchQueue(10, key=str, return_wait_s=bad)
