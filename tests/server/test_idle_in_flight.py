"""The engine marks an episode in flight from admission until its answer: an episode whose requests
wait in a busy queue never expires, however long they wait, while an idle one does.

In-process engine on the test checkpoint with the store's clock moved by hand (no sleeps, no
timing assertions); the queue is made busy by holding an episode the worker needs.
"""

from __future__ import annotations

import asyncio

import pytest

from t2mem_protos.calls import CALLS, ResetRequest, SnapshotRequest
from t2mem_protos.messages import TIMING_FIELDS
from t2mem_server.engine import Engine, EngineConfig
from t2mem_server.metrics import ServerMetrics
from t2mem_sessions import SessionStore, StoreConfig

TTL_S = 5.0


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def engine_and_clock(reference_policy):
    clock = Clock()
    store = SessionStore(
        Engine.state_spec(reference_policy),
        reference_policy.init_states(),
        StoreConfig(max_sessions=4, idle_ttl_s=TTL_S),
        clock=clock,
    )
    engine = Engine(reference_policy, store, EngineConfig(), ServerMetrics(store))
    engine.start()
    yield engine, clock
    asyncio.run(engine.drain())
    store.close()


def _reset(engine, ep: str):
    return engine.submit(CALLS["Reset"], ResetRequest(ep), dict.fromkeys(TIMING_FIELDS, 0.0))


def _snapshot(engine, ep: str):
    return engine.submit(CALLS["Snapshot"], SnapshotRequest(ep), dict.fromkeys(TIMING_FIELDS, 0.0))


async def _code_of(call) -> str:
    try:
        await call
    except Exception as exc:  # the protocol error the front-ends would send
        return getattr(exc, "code", type(exc).__name__)
    return "ok"


def test_requests_waiting_in_a_busy_queue_keep_their_episode(engine_and_clock):
    engine, clock = engine_and_clock
    store = engine.store

    async def scenario() -> None:
        for ep in ("busy", "idle", "blocker"):
            await _reset(engine, ep)
        with store.use("blocker"):  # the worker blocks on the blocker's request: the queue backs up
            blocked = asyncio.ensure_future(_snapshot(engine, "blocker"))
            queued = asyncio.ensure_future(_snapshot(engine, "busy"))
            await asyncio.sleep(0)  # both admitted
            clock.now += 12 * TTL_S  # far longer than the TTL, waiting in the queue
            assert store.expire_idle() == 1  # the idle episode only (what the worker's sweep does)
        assert (await queued).next_step == 0  # the queued request ran on its intact episode
        await blocked
        assert await _code_of(_snapshot(engine, "idle")) == "expired"
        clock.now += TTL_S - 0.5  # idle time starts at the answer
        assert (await _snapshot(engine, "busy")).next_step == 0
        clock.now += TTL_S + 0.5
        # Idle past the TTL when the next request arrives: expired at admission, not served.
        assert await _code_of(_snapshot(engine, "busy")) == "expired"
        clock.now += 3 * TTL_S  # still recognisable as expired after more than one TTL
        store.expire_idle()
        assert await _code_of(_snapshot(engine, "busy")) == "expired"

    asyncio.run(scenario())
