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
