"""Overload, the session budget, idle expiry, and SIGTERM draining (with the profiling hook on)."""

from __future__ import annotations

import json
import threading
import time

import grpc
import numpy as np
import pytest

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_protos import wire

MAX_SESSIONS = 4
TTL_S = 2.5


@pytest.fixture(scope="module")
def server(serve):
    """One request runs at a time and one may wait: a burst overflows the queue at once."""
    args = [
        "--max-batch",
        "1",
        "--max-queue",
        "1",
        "--max-sessions",
        str(MAX_SESSIONS),
        "--idle-ttl-s",
        str(TTL_S),
    ]
    server = serve(*args)
    yield server
    server.terminate()


def _burst(server, connect, call_error, frontend: str, make_obs) -> None:
    episodes = [f"burst-{frontend}-{i}" for i in range(3)]
    setup = connect(server, frontend)
    for ep in episodes:
        setup.reset(ep)
    clients = [connect(server, frontend) for _ in range(9)]
    results: list[tuple[str, object]] = [None] * 9  # type: ignore[list-item]
    barrier = threading.Barrier(9)

    def fire(i: int) -> None:
        ep = episodes[i % 3]
        barrier.wait()
        try:
            results[i] = (ep, clients[i].act(ep, 0, make_obs(i % 3), write=True, noise_seed=i % 3))
        except call_error as err:
            results[i] = (ep, err)

    threads = [threading.Thread(target=fire, args=(i,)) for i in range(9)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    refused = [r for _, r in results if isinstance(r, call_error)]
    served = [(ep, r) for ep, r in results if not isinstance(r, call_error)]
    assert refused and served, results
    for err in refused:
        assert err.code == "overloaded", err
        assert err.status in (grpc.StatusCode.RESOURCE_EXHAUSTED, 503)
        assert err.extra["retry-after"] == "1"
        assert err.message.startswith("queue: expected fewer than 1 waiting requests")
    # Accepted requests completed; duplicates of a step were answered exactly once.
    for ep in episodes:
        mine = [r for e, r in served if e == ep]
        for r in mine[1:]:
            np.testing.assert_array_equal(r["actions"], mine[0]["actions"])
        assert sum(not r["replayed"] for r in mine) <= 1
    for ep in episodes:
        setup.end(ep)
    for c in [setup, *clients]:
        c.close()


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_overload_is_typed_and_accepted_requests_complete(server, connect, call_error, make_obs, frontend):
    _burst(server, connect, call_error, frontend, make_obs)


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_session_budget(server, connect, call_error, frontend):
    c = connect(server, frontend)
    episodes = [f"budget-{frontend}-{i}" for i in range(MAX_SESSIONS)]
    for ep in episodes:
        c.reset(ep)
    with pytest.raises(call_error) as err:
        c.reset("one-too-many")
    assert err.value.code == "session_budget_exhausted"
    assert err.value.status in (grpc.StatusCode.RESOURCE_EXHAUSTED, 507)
    assert (
        err.value.message.startswith("device tier:")
        and f"capacity {MAX_SESSIONS} episodes" in err.value.message
    )
    c.end(episodes[0])
    c.reset("one-too-many")
    for ep in [*episodes[1:], "one-too-many"]:
        c.end(ep)
    c.close()


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_idle_episode_expires(server, connect, call_error, make_obs, frontend):
    c = connect(server, frontend)
    ep = f"idle-{frontend}"
    c.reset(ep)
    time.sleep(TTL_S + 0.6)
    with pytest.raises(call_error) as err:
        c.act(ep, 0, make_obs(0))
    assert err.value.code == "expired"
    assert err.value.status in (grpc.StatusCode.NOT_FOUND, 410)
    assert "expired" in err.value.message and repr(ep) in err.value.message
    c.end(ep)  # forgets it
    assert c.reset(ep)["next_step"] == 0
    c.end(ep)
    c.close()


def test_sigterm_finishes_in_flight_requests(serve, make_obs, tmp_path):
    profile = tmp_path / "profile"
    n = 6  # the n resets (one batch each) are skipped, one Act warms the profiler up, then 3 are traced
    server = serve(
        "--max-batch", "1", "--profile-dir", str(profile), "--profile-skip", str(n), "--profile-batches", "3"
    )
    channel = grpc.insecure_channel(server.grpc_target)
    stub = pb_grpc.PolicyServiceStub(channel)
    for i in range(n):
        stub.Reset(pb.ResetRequest(episode_id=f"drain-{i}"))
    futures = []
    for i in range(n):
        req = pb.ActRequest(episode_id=f"drain-{i}", step=0, write=True)
        wire.observation_to_proto(make_obs(i), req.observation)
        futures.append(stub.Act.future(req, timeout=60))
    futures[0].result()  # the server is working through the others, one at a time
    server.proc.send_signal(15)
    time.sleep(0.3)
    with pytest.raises(grpc.RpcError) as err:  # no new calls once draining
        with grpc.insecure_channel(server.grpc_target) as fresh:
            pb_grpc.PolicyServiceStub(fresh).Metadata(pb.MetadataRequest(), timeout=5)
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE
    replies = [f.result() for f in futures]  # every accepted request completes
    assert all(r.actions.shape == [64, 5] and r.wrote for r in replies)
    assert server.proc.wait(30) == 0
    channel.close()
    assert "t2mem-serve: stopped" in server.output
    writes = server.output.index("t2mem-serve: memory writes: ")  # measured before "ready"
    assert writes < server.output.index("t2mem-serve: ready")
    line = server.output[writes:].splitlines()[0]
    assert "[auto: measured here" in line and "ms per write: B=1 fused " in line, line
    trace = json.loads((profile / f"t2mem-trace-{server.proc.pid}.json").read_text())
    names = {e.get("name") for e in trace["traceEvents"]}
    assert {"t2mem.act", "t2mem.write"} <= names
