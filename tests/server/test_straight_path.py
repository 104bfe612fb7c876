"""One Act's path, in process on the test checkpoint, through the gRPC front-end's real handler:
at most 6 frames of server code from the front-end to the model (the coroutines awaiting the
reply on the event loop, and the worker thread's stack when the model runs); one reply object,
built once by the worker and encoded by the front-end; and the session store touched from the
worker thread only, but for the two in-flight counters the event loop keeps (the engine's stated
lock discipline)."""

from __future__ import annotations

import asyncio
import threading
import traceback
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import t2mem_server
from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import wire
from t2mem_protos.messages import ActReply
from t2mem_server import grpc_service, plan
from t2mem_server.calls import CallRunner
from t2mem_server.engine import Engine, EngineConfig
from t2mem_server.frontend import Limits
from t2mem_server.grpc_service import SERVICE_NAME, policy_handlers
from t2mem_server.metrics import ServerMetrics
from t2mem_server.observations import ObservationRules
from t2mem_server.replies import ReplyCache
from t2mem_sessions import SessionStore, StoreConfig

SERVER_DIR = Path(t2mem_server.__file__).resolve().parent
MAX_FRAMES = 6
LOOP_STORE_CALLS = {"request_started", "request_finished"}  # the event loop's bookkeeping
STORE_CALLS = (
    "use", "reset", "end", "export_snapshot", "import_snapshot", "expire_idle", "mark_expired",
    "tier_of", "request_started", "request_finished", "batcher", "stats",
)  # fmt: skip


class Context:
    """What the gRPC handler reads of a ``grpc.aio.ServicerContext``."""

    def peer(self) -> str:
        return "ipv4:127.0.0.1:1"

    def invocation_metadata(self) -> tuple:
        return ()

    async def abort(self, code, message, trailing_metadata=()) -> None:
        raise AssertionError(f"the call failed: {code} {message} {dict(trailing_metadata)}")


def _server_frame(filename: str) -> bool:
    return Path(filename).resolve().is_relative_to(SERVER_DIR)


def _awaiting(task: asyncio.Task) -> list[str]:
    """The coroutines of ``task`` awaiting, outermost first (qualified names of server code)."""
    out, coro = [], task.get_coro()
    while coro is not None and hasattr(coro, "cr_code"):
        if _server_frame(coro.cr_code.co_filename):
            out.append(coro.cr_code.co_qualname)
        coro = coro.cr_await
    return out


@pytest.fixture
def served(reference_policy, monkeypatch, one_thread):
    """A call runner on an engine of the test checkpoint; the store's calls recorded by thread."""
    replies = ReplyCache.for_model(reference_policy.cfg)
    spec = Engine.state_spec(reference_policy)
    store = SessionStore(
        spec, reference_policy.init_states(), StoreConfig(max_sessions=2), reply_check=replies.check
    )
    touched: list[tuple[str, str]] = []
    for name in STORE_CALLS:
        method = getattr(store, name)

        def recorded(*args, _method=method, _name=name, **kwargs):
            touched.append((_name, threading.current_thread().name))
            return _method(*args, **kwargs)

        monkeypatch.setattr(store, name, recorded)
    metrics = ServerMetrics(store)
    limits = Limits.for_state(16 << 20, spec.nbytes)
    engine = Engine(reference_policy, store, EngineConfig(), metrics, replies=replies, limits=limits)
    runner = CallRunner(engine, ObservationRules.for_policy(reference_policy), limits, metrics)
    yield SimpleNamespace(engine=engine, runner=runner, store=store, touched=touched, policy=reference_policy)
    asyncio.run(engine.drain())
    store.close()


def _handler(runner: CallRunner, method: str):
    details = SimpleNamespace(method=f"/{SERVICE_NAME}/{method}", invocation_metadata=())
    return policy_handlers(runner).service(details).unary_unary


def _act_request(step: int) -> bytes:
    rng = np.random.default_rng(step)
    obs = {
        "images": {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in ("front", "wrist")},
        "state": rng.normal(size=5).astype(np.float32),
        "prompt": "pick the cube",
    }
    request = pb.ActRequest(episode_id="e", step=step, write=True, noise_seed=7)
    wire.observation_to_proto(obs, request.observation)
    return request.SerializeToString()


def test_one_act_from_the_front_end_to_the_model_and_back(served, monkeypatch):
    seen: dict[str, object] = {}
    real_act = served.policy.act

    def act(*args, **kwargs):  # the model: where both stacks are read
        seen["worker"] = [f"{f.name}" for f in traceback.extract_stack() if _server_frame(f.filename)]
        seen["loop"] = _awaiting(seen["task"])
        return real_act(*args, **kwargs)

    answered, encoded = [], []
    real_answer, real_encode = plan.Work.answer, grpc_service.reply_to_proto
    monkeypatch.setattr(plan.Work, "answer", lambda w, reply: (answered.append(reply), real_answer(w, reply)))
    monkeypatch.setattr(
        grpc_service, "reply_to_proto", lambda m, r: (encoded.append(r), real_encode(m, r))[1]
    )
    monkeypatch.setattr(served.policy, "act", act)

    async def scenario() -> bytes:
        served.engine.start()
        reset = pb.ResetRequest(episode_id="e").SerializeToString()
        await _handler(served.runner, "Reset")(reset, Context())
        seen["task"] = asyncio.ensure_future(_handler(served.runner, "Act")(_act_request(0), Context()))
        return await seen["task"]

    reply = pb.ActResponse.FromString(asyncio.run(scenario()))
    assert reply.step == 0 and reply.wrote and reply.timings.total_ms > 0
    frames = seen["loop"] + seen["worker"]
    assert len(frames) <= MAX_FRAMES, frames
    assert seen["loop"][0].startswith("policy_handlers") and seen["loop"][-1] == "Engine.submit", frames
    act_replies = [r for r in answered if isinstance(r, ActReply)]
    assert len(act_replies) == 1 and encoded[-1] is act_replies[0]  # one reply object, encoded as built
    assert encoded[-1].timings["total_ms"] == reply.timings.total_ms


def test_the_store_is_touched_from_the_worker_but_for_the_loops_counters(served):
    async def scenario() -> None:
        served.engine.start()
        await _handler(served.runner, "Reset")(pb.ResetRequest(episode_id="e").SerializeToString(), Context())
        for step in (0, 0, 1):  # an Act, its repeat, the next
            await _handler(served.runner, "Act")(_act_request(step), Context())
        await _handler(served.runner, "Snapshot")(
            pb.SnapshotRequest(episode_id="e").SerializeToString(), Context()
        )
        await _handler(served.runner, "End")(pb.EndRequest(episode_id="e").SerializeToString(), Context())

    served.touched.clear()
    asyncio.run(scenario())
    worker = {name for name, thread in served.touched if thread == "t2mem-engine"}
    elsewhere = {name for name, thread in served.touched if thread != "t2mem-engine"}
    assert {"use", "reset", "end", "export_snapshot"} <= worker
    assert elsewhere == LOOP_STORE_CALLS, served.touched
