"""Threads: a stress test through all tiers against a serial reference, per-episode FIFO order,
reset / end while a request is in flight, parallel episodes, and re-entrant use."""

from __future__ import annotations

import random
import threading
import time

import pytest

from t2mem.memory import FastState
from t2mem_sessions import InvalidArgument, NotFound, StepKind

EPISODES = 32
THREADS = 6  # <= device slots, so a request always finds an idle episode to evict
OPS_PER_EPISODE = 150
OP_WEIGHTS = {"write": 6, "retry": 1, "reset": 1, "snapshot": 1, "restore": 1}


def _write(state: list[FastState], episode: int, step: int) -> list[FastState]:
    """The deterministic 'model': a new state from the old one, the episode and the step."""
    shift = ((episode * 131 + step * 7) % 17) / 16.0
    return [layer.map(lambda t: t * 0.75 + shift) for layer in state]


def _script(episode: int) -> list[str]:
    rng = random.Random(episode)
    return rng.choices(list(OP_WEIGHTS), weights=list(OP_WEIGHTS.values()), k=OPS_PER_EPISODE)


def _serial_reference(episode: int, init: list[FastState]):
    """(state, next_step) after the episode's script, computed without the store."""
    state = [layer.map(lambda t: t.clone()) for layer in init]
    step, saved = 0, None
    for op in _script(episode):
        if op == "write":
            state, step = _write(state, episode, step), step + 1
        elif op == "reset":
            state, step = [layer.map(lambda t: t.clone()) for layer in init], 0
        elif op == "snapshot":
            saved = ([layer.map(lambda t: t.clone()) for layer in state], step)
        elif op == "restore" and saved is not None:
            state, step = [layer.map(lambda t: t.clone()) for layer in saved[0]], saved[1]
    return state, step


def _run_op(store, op: str, episode: int, saved: dict) -> None:
    name = f"ep{episode}"
    if op == "write":
        with store.use(name) as session:
            step = session.next_step
            assert session.classify(step) is StepKind.NEW
            session.commit(step, f"{name}:{step}".encode(), _write(session.state, episode, step))
    elif op == "retry":
        with store.use(name) as session:
            if session.has_reply:
                last = session.next_step - 1
                assert session.classify(last) is StepKind.REPEAT
                assert session.cached_reply == f"{name}:{last}".encode()
    elif op == "reset":
        store.reset(name)
    elif op == "snapshot":
        saved[episode] = store.export_snapshot(name)
    elif op == "restore" and episode in saved:
        store.import_snapshot(name, saved[episode])


def test_threaded_stress_matches_the_serial_reference(make_store, init, read_state, states_equal):
    store = make_store(device=THREADS, host=THREADS, disk=EPISODES)
    for episode in range(EPISODES):
        store.reset(f"ep{episode}")
    errors: list[BaseException] = []

    def worker(index: int) -> None:
        mine = [e for e in range(EPISODES) if e % THREADS == index]
        queues = {e: _script(e) for e in mine}
        saved: dict[int, bytes] = {}
        rng = random.Random(1000 + index)
        try:
            while queues:
                episode = rng.choice(sorted(queues))
                _run_op(store, queues[episode].pop(0), episode, saved)
                if not queues[episode]:
                    del queues[episode]
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(THREADS)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not errors, errors
    moves = store.stats()["moves"]
    assert min(moves[k] for k in ("device->host", "host->device", "host->disk", "disk->host")) > 50, moves
    for episode in range(EPISODES):
        expected_state, expected_step = _serial_reference(episode, init)
        assert states_equal(read_state(store, f"ep{episode}"), expected_state), episode
        with store.use(f"ep{episode}") as session:
            assert session.next_step == expected_step


def test_one_episode_from_many_threads_is_mutually_exclusive(make_store, fill):
    store = make_store(device=2)
    fill(store, "shared", 0.0)
    per_thread, workers = 50, 4

    def worker() -> None:
        for _ in range(per_thread):
            with store.use("shared") as session:  # read-modify-write: an overlap would lose an update
                step = session.next_step
                session.commit(step, b"", [layer.map(lambda t: t + 1.0) for layer in session.state])

    threads = [threading.Thread(target=worker) for _ in range(workers)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    with store.use("shared") as session:
        assert session.next_step == 1 + per_thread * workers
        assert all(bool((t == per_thread * workers).all()) for layer in session.state for t in layer)


def _wait_for_waiters(store, episode_id: str, count: int) -> None:
    """Block until ``count`` callers queue behind the holder of ``episode_id`` (white-box)."""
    deadline = time.monotonic() + 10
    while len(store._entries[episode_id].waiters) < count:
        assert time.monotonic() < deadline, "callers did not queue"
        time.sleep(0.001)


def test_holders_of_one_episode_are_served_in_arrival_order(make_store):
    store = make_store(device=2)
    store.reset("e")
    order: list[int] = []
    release = threading.Event()

    def request(index: int) -> None:
        with store.use("e"):
            order.append(index)

    with store.use("e"):
        threads = []
        for index in range(5):
            thread = threading.Thread(target=request, args=(index,))
            thread.start()
            _wait_for_waiters(store, "e", index + 1)
            threads.append(thread)
        release.set()
    for thread in threads:
        thread.join(timeout=10)
    assert order == [0, 1, 2, 3, 4]


def test_reset_waits_for_the_in_flight_request_then_applies(make_store, init, read_state, states_equal):
    store = make_store(device=2)
    store.reset("e")
    resetter = threading.Thread(target=store.reset, args=("e",))
    with store.use("e") as session:
        resetter.start()
        _wait_for_waiters(store, "e", 1)
        session.commit(0, b"delivered", [layer.map(lambda t: t + 5.0) for layer in session.state])
        assert session.cached_reply == b"delivered"  # the in-flight request completes normally
    resetter.join(timeout=10)
    with store.use("e") as session:
        assert session.next_step == 0 and not session.has_reply
    assert states_equal(read_state(store, "e"), init)


def test_end_waits_for_the_in_flight_request_and_later_callers_get_not_found(make_store):
    store = make_store(device=2)
    store.reset("e")
    outcome: dict[str, object] = {}

    def late_request() -> None:
        try:
            with store.use("e"):
                outcome["late"] = "served"
        except NotFound as exc:
            outcome["late"] = exc

    ender = threading.Thread(target=store.end, args=("e",))
    late = threading.Thread(target=late_request)
    with store.use("e") as session:
        ender.start()
        _wait_for_waiters(store, "e", 1)
        late.start()
        _wait_for_waiters(store, "e", 2)
        session.commit(0, b"delivered")
        assert "e" in store
    ender.join(timeout=10)
    late.join(timeout=10)
    assert isinstance(outcome["late"], NotFound)
    assert "e" not in store and store.stats()["episodes"]["device"] == 0


def test_a_held_episode_does_not_block_another(make_store):
    store = make_store(device=2)
    store.reset("slow")
    store.reset("fast")
    entered, release = threading.Event(), threading.Event()

    def slow_request() -> None:
        with store.use("slow"):
            entered.set()
            release.wait(10)

    thread = threading.Thread(target=slow_request)
    thread.start()
    assert entered.wait(10)
    done = threading.Event()

    def fast_request() -> None:
        with store.use("fast"):
            done.set()

    other = threading.Thread(target=fast_request)
    other.start()
    assert done.wait(5), "a request on another episode waited for the held one"
    release.set()
    thread.join(timeout=10)
    other.join(timeout=10)


def test_reentrant_calls_are_refused_instead_of_deadlocking(make_store):
    store = make_store(device=2)
    store.reset("e")
    with store.use("e"):
        with pytest.raises(InvalidArgument, match="already using"):
            with store.use("e"):
                pass
        with pytest.raises(InvalidArgument, match="already using"):
            store.reset("e")
