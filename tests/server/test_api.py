"""Every call and every input error against one real ``t2mem-serve`` process, on both front-ends.

Also: exactly-once retries (a Snapshot before and after a repeat), the write landing before the
episode's next request, and 16 episodes driven in parallel (batched, through both front-ends)
against the same episodes driven one at a time in this process.
"""

from __future__ import annotations

import base64
import threading

import grpc
import httpx
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from t2mem_protos import wire
from t2mem_protos.calls import CALLS

# Batched vs one-at-a-time on the same CPU: the same math in batches of different sizes (other
# matmul blockings), so equal up to float32 rounding accumulated over a few calls.
ATOL = 1e-4
RTOL = 1e-4
MAX_REQUEST_MB = 1


@pytest.fixture(scope="module")
def server(serve):
    server = serve("--max-request-mb", str(MAX_REQUEST_MB))
    yield server
    server.terminate()


@pytest.fixture(scope="module", params=["grpc", "http"])
def client(request, server, connect):
    c = connect(server, request.param)
    yield c
    c.close()


def _noise(seed: int) -> torch.Tensor:
    """The noise recipe of protos/README.md (``noise_seed``), batch 1."""
    generator = torch.Generator(device="cpu").manual_seed(seed)
    return torch.randn((64, 32), generator=generator).unsqueeze(0)


def _states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _same_snapshot(content, a: bytes, b: bytes) -> bool:
    (ta, ma), (tb, mb) = content(a), content(b)
    return ma == mb and _states_equal(ta, tb)


# ---------------------------------------------------------------------------------------------
# Calls


def test_metadata(client):
    meta = client.meta()
    assert meta["protocol_version"] == 1
    assert meta["model_name"] == "tiny"
    assert [c["name"] for c in meta["cameras"]] == ["front", "wrist"]
    assert {(c["height"], c["width"], c["channels"], c["dtype"]) for c in meta["cameras"]} == {
        (64, 64, 3, "uint8")
    }
    assert (meta["proprio_dim"], meta["action_dim"], meta["action_pad_dim"]) == (5, 5, 32)
    assert (meta["prediction_horizon"], meta["execution_horizon"], meta["write_stride"]) == (64, 32, 16)
    assert int(meta["state_bytes"]) == 4 * 4 * (2 * 32 * 128 + 128 + 32) * 4  # L H (2dh + h + d) fp32
    assert meta["session_budget"]["device_sessions"] == 64
    assert int(meta["max_request_bytes"]) == MAX_REQUEST_MB << 20
    assert meta["timings"]["total_ms"] > 0


def test_episode_round_trip(client, make_obs, call_error):
    ep = f"round-trip-{client.frontend}"
    r = client.reset(ep)
    assert (r["next_step"], r["writes_enabled"]) == (0, True)
    o = client.observe(ep, 0, make_obs(1))
    assert (o["step"], o["wrote"], o["replayed"]) == (0, True, False)
    a = client.act(ep, 1, make_obs(2), write=True)
    assert a["actions"].shape == (64, 5) and a["actions"].dtype == np.float32
    assert np.isfinite(a["actions"]).all()
    assert (a["wrote"], a["replayed"]) == (True, False)
    t = a["timings"]
    stages = ("queue", "decode", "prepare", "prefix", "interface", "denoise", "write", "total")
    assert set(t) == {f"{s}_ms" for s in stages}
    assert min(t["prefix_ms"], t["interface_ms"], t["denoise_ms"], t["decode_ms"]) > 0
    assert t["write_ms"] == 0  # the Act's write lands after its reply
    assert t["total_ms"] >= t["queue_ms"] + t["prefix_ms"] + t["interface_ms"] + t["denoise_ms"]
    assert o["timings"]["write_ms"] > 0 and o["timings"]["denoise_ms"] == 0
    assert client.snapshot(ep)["next_step"] == 2
    client.end(ep)
    with pytest.raises(call_error) as err:
        client.act(ep, 2, make_obs(3))
    assert err.value.code == "not_found"
    assert err.value.status in (grpc.StatusCode.NOT_FOUND, 404)
    assert repr(ep) in err.value.message


def test_exactly_once(client, make_obs, snapshot_state, snapshot_content, call_error):
    ep = f"retry-{client.frontend}"
    client.reset(ep)
    first = client.act(ep, 0, make_obs(10), write=True)
    before = client.snapshot(ep)
    again = client.act(ep, 0, make_obs(10), write=True)
    after = client.snapshot(ep)
    assert again["replayed"] and not first["replayed"]
    assert again["wrote"] == first["wrote"]
    assert np.array_equal(again["actions"], first["actions"])
    assert after["next_step"] == before["next_step"] == 1
    assert _same_snapshot(snapshot_content, after["data"], before["data"])  # state, step, reply, flags

    client.observe(ep, 1, make_obs(11))
    before = client.snapshot(ep)
    assert client.observe(ep, 1, make_obs(11))["replayed"]
    assert _states_equal(snapshot_state(client.snapshot(ep)["data"]), snapshot_state(before["data"]))
    with pytest.raises(call_error) as err:  # step 1 was an Observe
        client.act(ep, 1, make_obs(11))
    assert err.value.code == "wrong_step" and "observe" in err.value.message
    assert client.act(ep, 2, make_obs(12))["step"] == 2
    client.end(ep)


def test_wrong_step(client, make_obs, call_error):
    ep = f"order-{client.frontend}"
    client.reset(ep)
    with pytest.raises(call_error) as err:
        client.act(ep, 3, make_obs(0))
    e = err.value
    assert e.code == "wrong_step"
    assert e.status in (grpc.StatusCode.FAILED_PRECONDITION, 409)
    assert "expected step 0" in e.message and "got 3" in e.message
    assert e.extra.get("t2mem-expected-step", e.extra.get("expected")) in ("0", 0)
    client.end(ep)


def _bad(case: str, obs: dict) -> tuple[dict, str]:
    """A mutated observation and the field its error must name."""
    images = obs["images"]
    if case == "unknown camera":
        images["top"] = images["front"]
        return obs, "observation.images"
    if case == "missing camera":
        del images["wrist"]
        return obs, "observation.images"
    if case == "image dtype":
        images["front"] = images["front"].astype(np.float32)
        return obs, "observation.images.front"
    if case == "image shape":
        images["front"] = np.zeros((64, 64, 4), np.uint8)
        return obs, "observation.images.front"
    if case == "state shape":
        obs["state"] = np.zeros(4, np.float32)
        return obs, "observation.state"
    if case == "state dtype":
        obs["state"] = obs["state"].astype(np.float64)
        return obs, "observation.state"
    if case == "non-finite state":
        obs["state"][2] = np.nan
        return obs, "observation.state"
    if case == "prompt too long":
        obs["prompt"] = "x" * 200
        return obs, "observation.prompt"
    if case == "payload above the limit":
        images["front"] = np.zeros((700, 700, 3), np.uint8)  # 1.4 MB > 1 MiB
        return obs, "request"
    raise AssertionError(case)


BAD_CASES = [
    "unknown camera",
    "missing camera",
    "image dtype",
    "image shape",
    "state shape",
    "state dtype",
    "non-finite state",
    "prompt too long",
    "payload above the limit",
]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_changes_nothing(client, make_obs, snapshot_content, call_error, case):
    ep = f"bad-{client.frontend}"
    client.reset(ep)
    client.act(ep, 0, make_obs(20), write=True)
    before = client.snapshot(ep)
    obs, field = _bad(case, make_obs(21))
    with pytest.raises(call_error) as err:
        client.act(ep, 1, obs, write=True)
    e = err.value
    if case == "payload above the limit":
        assert e.code == "payload_too_large"
        assert e.status in (grpc.StatusCode.INVALID_ARGUMENT, 413)
    else:
        assert e.code == "invalid_argument"
        assert e.status in (grpc.StatusCode.INVALID_ARGUMENT, 422)
    assert e.message.startswith(f"{field}: expected"), e.message
    assert _same_snapshot(snapshot_content, client.snapshot(ep)["data"], before["data"])
    assert client.act(ep, 1, make_obs(21))["step"] == 1  # the failed step is still the next one


def test_bad_episode_id(client, make_obs, call_error):
    with pytest.raises(call_error) as err:
        client.act("", 0, make_obs(0))
    assert err.value.code == "invalid_argument" and err.value.message.startswith("episode_id: expected")


def test_set_writes_and_reset_flags(client, make_obs, snapshot_state):
    ep = f"writes-{client.frontend}"
    client.reset(ep)
    assert client.set_writes(ep, False)["enabled"] is False
    w0 = snapshot_state(client.snapshot(ep)["data"])
    assert client.act(ep, 0, make_obs(30), write=True)["wrote"] is False
    assert client.observe(ep, 1, make_obs(31))["wrote"] is False
    assert _states_equal(snapshot_state(client.snapshot(ep)["data"]), w0)
    assert client.set_writes(ep, True)["enabled"] is True
    assert client.act(ep, 2, make_obs(32), write=True)["wrote"] is True
    written = snapshot_state(client.snapshot(ep)["data"])
    assert not _states_equal(written, w0)

    # Reset keeping the step: only the state returns to W0 (the "empty memory" intervention).
    r = client.reset(ep, keep_step=True)
    assert r["next_step"] == 3
    assert _states_equal(snapshot_state(client.snapshot(ep)["data"]), w0)
    r = client.reset(ep, disable_writes=True)
    assert (r["next_step"], r["writes_enabled"]) == (0, False)
    assert client.observe(ep, 0, make_obs(33))["wrote"] is False
    client.end(ep)


def test_snapshot_restore_migrates(client, make_obs, call_error):
    src, dst = f"migrate-a-{client.frontend}", f"migrate-b-{client.frontend}"
    client.reset(src)
    client.act(src, 0, make_obs(40), write=True, noise_seed=5)
    snap = client.snapshot(src)
    r = client.restore(dst, snap["data"])  # dst did not exist: created
    assert (r["next_step"], r["writes_enabled"]) == (1, True)
    a = client.act(src, 1, make_obs(41), noise_seed=6)
    b = client.act(dst, 1, make_obs(41), noise_seed=6)
    np.testing.assert_array_equal(a["actions"], b["actions"])
    # A repeat of the migrated episode's last step is answered from the snapshot's cached reply.
    assert client.act(dst, 1, make_obs(41), noise_seed=6)["replayed"]
    # Donor memory: only the state is replaced, the step stays.
    assert client.restore(dst, snap["data"], keep_step=True)["next_step"] == 2
    with pytest.raises(call_error) as err:
        client.restore(dst, b"not a snapshot")
    assert err.value.code == "invalid_argument" and err.value.message.startswith("data:")
    assert client.snapshot(dst)["next_step"] == 2
    client.end(src)
    client.end(dst)


def test_write_lands_before_the_next_request(client, make_obs, reference_policy, one_thread):
    """The next Act is sent the moment the write-scheduling Act's reply arrives; it must see the write."""
    ep = f"write-behind-{client.frontend}"
    obs0, obs1 = make_obs(50), make_obs(51)
    client.reset(ep)
    a0 = client.act(ep, 0, obs0, write=True, noise_seed=1)["actions"]
    a1 = client.act(ep, 1, obs1, noise_seed=2)["actions"]
    client.end(ep)

    p = reference_policy
    states = p.new_state(1)
    r0 = p.act(p.prepare(obs0), states, noise=_noise(1), write=True)
    written = p.commit_write(r0.pending).states
    with_write = p.act(p.prepare(obs1), written, noise=_noise(2)).actions[0].numpy()
    without = p.act(p.prepare(obs1), states, noise=_noise(2)).actions[0].numpy()
    np.testing.assert_allclose(a0, r0.actions[0].numpy(), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(a1, with_write, rtol=RTOL, atol=ATOL)
    assert np.abs(with_write - without).max() > 100 * ATOL  # the write matters: the check can fail


# ---------------------------------------------------------------------------------------------
# Batched == unbatched


def _script(seed: int, make_obs) -> list[tuple[str, dict, bool, int]]:
    """One episode's calls: (call, observation, write, noise seed)."""
    return [
        ("observe", make_obs(1000 + seed), False, 0),
        ("act", make_obs(2000 + seed), True, 3000 + seed),
        ("observe", make_obs(4000 + seed), False, 0),
        ("act", make_obs(5000 + seed), True, 6000 + seed),
        ("act", make_obs(7000 + seed), False, 8000 + seed),
    ]


def test_batched_equals_unbatched(
    server, connect, make_obs, reference_policy, snapshot_state, metric_value, one_thread
):
    """16 episodes in parallel (8 per front-end, one scheduler) vs one at a time in this process."""
    n = 16
    episodes = [f"par-{i}" for i in range(n)]
    clients = [connect(server, "grpc" if i < n // 2 else "http") for i in range(n)]
    scrape = httpx.get(f"{server.http_url}/metrics").text
    batches0 = metric_value(scrape, "t2mem_batch_size_count")
    rows0 = metric_value(scrape, "t2mem_batch_size_sum")
    served: dict[str, list[np.ndarray]] = {}
    snapshots: dict[str, bytes] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(n)

    def drive(i: int) -> None:
        try:
            c, ep = clients[i], episodes[i]
            c.reset(ep)
            barrier.wait()
            actions = []
            for step, (call, obs, write, seed) in enumerate(_script(i, make_obs)):
                if call == "observe":
                    c.observe(ep, step, obs)
                else:
                    actions.append(c.act(ep, step, obs, write=write, noise_seed=seed)["actions"])
            served[ep] = actions
            snapshots[ep] = c.snapshot(ep)["data"]
            c.end(ep)
        except BaseException as exc:
            errors.append(exc)
            barrier.abort()

    threads = [threading.Thread(target=drive, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for c in clients:
        c.close()
    assert not errors, errors
    scrape = httpx.get(f"{server.http_url}/metrics").text
    batches = metric_value(scrape, "t2mem_batch_size_count") - batches0
    rows = metric_value(scrape, "t2mem_batch_size_sum") - rows0
    assert rows / batches > 1.5, (
        f"hardly any batching happened ({rows:.0f} requests in {batches:.0f} batches)"
    )

    p = reference_policy
    for i, ep in enumerate(episodes):
        states = p.new_state(1)
        actions = []
        for call, obs, write, seed in _script(i, make_obs):
            o = p.prepare(obs)
            if call == "observe":
                states = p.observe(o, states).states
            else:
                res = p.act(o, states, noise=_noise(seed), write=write)
                actions.append(res.actions[0].numpy())
                if write:
                    states = p.commit_write(res.pending).states
        for got, want in zip(served[ep], actions):
            np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
        state = snapshot_state(snapshots[ep])
        for layer, s in enumerate(states):
            for name, t in zip(("w1", "b1", "w2", "b2"), s):
                np.testing.assert_allclose(
                    state[f"layers.{layer}.{name}"], t[0].numpy(), rtol=RTOL, atol=ATOL
                )


# ---------------------------------------------------------------------------------------------
# HTTP bodies, health, introspection


def test_http_bodies(server, make_obs, snapshot_content):
    http = httpx.Client(base_url=server.http_url)
    r = http.post("/v1/reset", content=b"episode_id=x", headers={"content-type": "text/plain"})
    assert r.status_code == 415 and r.json()["error"]["code"] == "unsupported_media_type"
    r = http.post("/v1/reset", content=b"\xc1\xc1", headers={"content-type": "application/msgpack"})
    assert r.status_code == 422 and r.json()["error"]["message"].startswith(
        "body: expected one msgpack document"
    )
    r = http.post("/v1/act", json={"episode_id": "json-ep"})
    err = r.json()["error"]
    assert r.status_code == 422 and err["details"]["field"] == "step", err
    r = http.post("/v1/reset", json={"episode_id": "json-ep", "keep": True})
    assert r.status_code == 422 and r.json()["error"]["message"].startswith(
        "keep: expected a field of ResetRequest"
    )

    # JSON end to end: arrays as base64 array objects, snapshot bytes as base64 text.
    assert http.post("/v1/reset", json={"episode_id": "json-ep"}).json()["next_step"] == 0
    body = wire.dumps_json({"episode_id": "json-ep", "step": 0, "observation": make_obs(60), "write": True})
    r = http.post("/v1/act", content=body, headers={"content-type": "application/json"})
    assert r.headers["content-type"] == "application/json"
    assert wire.loads_json(r.content)["actions"].shape == (64, 5)
    snap = http.post("/v1/snapshot", json={"episode_id": "json-ep"}).json()
    r = http.post("/v1/restore", json={"episode_id": "json-ep-2", "data": snap["data"]})
    assert r.json()["next_step"] == 1
    r = http.post("/v1/snapshot", json={"episode_id": "json-ep"}, headers={"accept": "application/msgpack"})
    assert r.headers["content-type"] == "application/msgpack"
    assert _same_snapshot(snapshot_content, wire.unpackb(r.content)["data"], base64.b64decode(snap["data"]))
    for ep in ("json-ep", "json-ep-2"):
        assert http.post("/v1/end", json={"episode_id": ep}).status_code == 200
    http.close()


def test_health_metrics_docs_reflection(server, make_obs):
    http = httpx.Client(base_url=server.http_url)
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").json() == {"status": "ready"}
    # one Act of its own, so the stage and batch histograms have samples whatever ran before
    assert http.post("/v1/reset", json={"episode_id": "metrics-ep"}).status_code == 200
    body = wire.packb({"episode_id": "metrics-ep", "step": 0, "observation": make_obs(61), "write": True})
    assert http.post("/v1/act", content=body, headers={"content-type": "application/msgpack"}).is_success
    assert http.post("/v1/end", json={"episode_id": "metrics-ep"}).status_code == 200
    text = http.get("/metrics").text
    for name in (
        "t2mem_requests_total",
        "t2mem_stage_seconds_bucket",
        "t2mem_queue_depth",
        "t2mem_batch_size_bucket",
        't2mem_sessions_episodes{tier="device"}',
    ):
        assert name in text, name
    assert http.get("/docs").status_code == 200
    spec = http.get("/openapi.json").json()
    assert "ActBody" in spec["components"]["schemas"]
    assert set(spec["paths"]["/v1/act"]["post"]["requestBody"]["content"]) == {
        "application/msgpack",
        "application/json",
    }
    assert {f"/v1/{c.path}" for c in CALLS.values()} <= set(spec["paths"])
    assert set(spec["paths"]["/v1/act"]["post"]["responses"]) == {"200", "default"}  # errors: Error
    http.close()

    with grpc.insecure_channel(server.grpc_target) as channel:
        status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""))
        assert status.status == health_pb2.HealthCheckResponse.SERVING
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        replies = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
        names = {s.name for reply in replies for s in reply.list_services_response.service}
        assert {"t2mem.v1.PolicyService", "grpc.health.v1.Health"} <= names
