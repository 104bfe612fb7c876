"""A fuzz run over every call of both front-ends: mutated valid requests never reach INTERNAL / 5xx.

Each example takes a valid request of a random call, mutates it (its bytes, or one field's value,
or its set of fields) and sends it to a live server. Whatever the server answers, it must be a
typed error of the protocol or a success, the server stays alive, a control episode's state and
actions stay exactly as they were, and the server's memory stays bounded.
"""

from __future__ import annotations

import json
from pathlib import Path

import grpc
import httpx
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_protos import wire
from t2mem_protos.calls import CALLS

FUZZ_EPISODE = "fuzz"
CONTROL = "control"
EXAMPLES = 200  # per front-end
RSS_SLACK = 400 << 20  # the server may grow this much over the run (it is ~1 GiB at most otherwise)


def _rss(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


@pytest.fixture(scope="module")
def fuzz_server(serve, make_obs):
    server = serve("--max-request-mb", "1", "--max-batch", "4")
    obs = make_obs(0)
    channel = grpc.insecure_channel(server.grpc_target)
    stub = pb_grpc.PolicyServiceStub(channel)
    stub.Reset(pb.ResetRequest(episode_id=CONTROL))
    req = pb.ActRequest(episode_id=CONTROL, step=0, write=True, noise_seed=7)
    wire.observation_to_proto(obs, req.observation)
    actions = wire.tensor_from_proto(stub.Act(req).actions, copy=True)
    snapshot = stub.Snapshot(pb.SnapshotRequest(episode_id=CONTROL)).data
    stub.Reset(pb.ResetRequest(episode_id=FUZZ_EPISODE))
    state = {"server": server, "stub": stub, "obs": obs, "act": req, "actions": actions, "snapshot": snapshot}
    state["rss"] = _rss(server.proc.pid)
    yield state
    channel.close()


def _valid_fields(call: str, obs: dict, snapshot: bytes) -> dict:
    """A valid request of ``call`` for the fuzz episode (field names of the proto)."""
    base = {"episode_id": FUZZ_EPISODE}
    return {
        "Metadata": {},
        "Reset": {**base, "disable_writes": False, "keep_step": True},
        "Observe": {**base, "step": 0, "observation": obs},
        "Act": {**base, "step": 0, "observation": obs, "write": True, "noise_seed": 3},
        "End": base,
        "Snapshot": base,
        "Restore": {**base, "data": snapshot, "keep_step": True},
        "SetWrites": {**base, "enabled": True},
    }[call]


# Values a field may be replaced with: edge values of every field kind, the wrong types, strange
# arrays, deep or wide containers.
_edges = st.sampled_from(
    ["", "x" * 257, "é" * 300, "\x00", "x" * 100_000, 2**64, 2**64 - 1, -1, 10**400, 1.5, True, None, b"", []]
)
_scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=300),
    st.binary(max_size=300),
)
_arrays = st.builds(
    lambda dtype, shape, fill: {"__ndarray__": True, "dtype": dtype, "shape": shape, "data": fill},
    st.sampled_from(
        ["uint8", "float32", "float64", "int64", "bool", "complex64", "object", "V8", "<U3", "xx"]
    ),
    st.lists(st.integers(min_value=-3, max_value=2**40), max_size=10),
    st.binary(max_size=64),
)
_containers = st.recursive(
    st.one_of(_scalars, _arrays),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
_values = st.one_of(_edges, _edges, _scalars, _arrays, _containers)


@st.composite
def mutated_bodies(draw, obs: dict, snapshot: bytes) -> tuple[str, dict]:
    call = draw(st.sampled_from(sorted(CALLS)))
    fields = _valid_fields(call, obs, snapshot)
    kind = draw(st.sampled_from(["replace", "drop", "add", "observation"]))
    if kind == "replace" and fields:
        fields[draw(st.sampled_from(sorted(fields)))] = draw(_values)
    elif kind == "drop" and fields:
        fields.pop(draw(st.sampled_from(sorted(fields))))
    elif kind == "add":
        fields[draw(st.text(min_size=1, max_size=12))] = draw(_values)
    elif kind == "observation" and "observation" in fields:
        o = {"images": dict(obs["images"]), "state": obs["state"], "prompt": obs["prompt"]}
        part = draw(st.sampled_from(["image", "state", "prompt", "camera", "key"]))
        if part == "image":
            o["images"][draw(st.sampled_from(sorted(o["images"])))] = draw(_values)
        elif part == "state":
            o["state"] = draw(st.one_of(_values, st.just(np.full(obs["state"].shape, np.nan, np.float32))))
        elif part == "prompt":
            o["prompt"] = draw(st.one_of(_values, st.just("x" * 5000)))
        elif part == "camera":
            o["images"][draw(st.text(max_size=10))] = obs["images"][sorted(obs["images"])[0]]
        else:
            o[draw(st.text(min_size=1, max_size=10))] = 1
        fields["observation"] = o
    return call, fields


@st.composite
def mutated_bytes(draw, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(draw(st.integers(min_value=1, max_value=4))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "delete"]))
        if not out:
            break
        i = draw(st.integers(min_value=0, max_value=len(out) - 1))
        if op == "flip":
            out[i] ^= 1 << draw(st.integers(min_value=0, max_value=7))
        elif op == "cut":
            del out[i:]
        elif op == "insert":
            out[i:i] = draw(st.binary(min_size=1, max_size=16))
        else:
            del out[i : i + draw(st.integers(min_value=1, max_value=64))]
    return bytes(out)


def _http_body(fields: dict, as_json: bool) -> tuple[bytes, str]:
    if as_json:
        try:
            return wire.dumps_json(fields), "application/json"
        except (wire.WireError, TypeError, ValueError):
            return json.dumps(str(fields)).encode(), "application/json"
    try:
        return wire.packb(fields), "application/msgpack"
    except (wire.WireError, TypeError, ValueError, OverflowError):
        return msgpack.packb(str(fields)), "application/msgpack"


def _check_control_untouched(state: dict) -> None:
    stub = state["stub"]
    assert stub.Snapshot(pb.SnapshotRequest(episode_id=CONTROL)).data == state["snapshot"]
    replay = stub.Act(state["act"])  # step 0 again: answered from the cache
    assert replay.replayed
    np.testing.assert_array_equal(wire.tensor_from_proto(replay.actions), state["actions"])


_SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,  # the same examples on every run: a failure reproduces
    suppress_health_check=[
        HealthCheck.function_scoped_fixture,
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
    ],
)


def test_fuzz_http_routes_never_answer_5xx(fuzz_server):
    state = fuzz_server
    server = state["server"]
    http = httpx.Client(base_url=server.http_url, timeout=60)
    seen: set[int] = set()

    @_SETTINGS
    @given(data=st.data())
    def run(data):
        call, fields = data.draw(mutated_bodies(state["obs"], state["snapshot"]))
        body, media = _http_body(fields, data.draw(st.booleans()))
        if data.draw(st.booleans()):
            body = data.draw(mutated_bytes(body))
        spec = CALLS[call]
        if spec.http_method == "GET":
            r = http.get(f"/v1/{spec.path}")
        else:
            r = http.post(f"/v1/{spec.path}", content=body, headers={"content-type": media})
        seen.add(r.status_code)
        assert r.status_code < 500, (call, r.status_code, r.text[:300])
        if r.status_code != 200:
            assert r.json()["error"]["code"] != "internal"

    run()
    http.close()
    assert server.proc.poll() is None
    assert 422 in seen and 200 in seen  # both refusals and successes were exercised
    _check_control_untouched(state)
    assert _rss(server.proc.pid) < state["rss"] + RSS_SLACK


def test_fuzz_grpc_methods_never_answer_internal(fuzz_server):
    state = fuzz_server
    server = state["server"]
    channel = grpc.insecure_channel(server.grpc_target)
    raw = {
        name: channel.unary_unary(f"/t2mem.v1.PolicyService/{name}", lambda b: b, lambda b: b)
        for name in CALLS
    }
    codes: set[grpc.StatusCode] = set()

    @_SETTINGS
    @given(data=st.data())
    def run(data):
        call, fields = data.draw(mutated_bodies(state["obs"], state["snapshot"]))
        spec = CALLS[call]
        msg = spec.grpc_request()
        try:
            obs = fields.pop("observation", None)
            for key, value in fields.items():
                setattr(msg, key, value)
            if obs is not None:
                wire.observation_to_proto(obs, msg.observation)
        except Exception:  # noqa: BLE001 - a value protobuf itself refuses: fuzz the valid bytes instead
            msg = spec.grpc_request()
        payload = data.draw(mutated_bytes(msg.SerializeToString())) if data.draw(st.booleans()) else None
        payload = msg.SerializeToString() if payload is None else payload
        try:
            raw[call](payload, timeout=60)
            codes.add(grpc.StatusCode.OK)
        except grpc.RpcError as err:
            codes.add(err.code())
            trailing = dict(err.trailing_metadata() or ())
            assert err.code() not in (grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN), (
                call,
                err.details(),
            )
            assert trailing.get("t2mem-error-code") != "internal", (call, err.details())

    run()
    channel.close()
    assert server.proc.poll() is None
    assert grpc.StatusCode.INVALID_ARGUMENT in codes and grpc.StatusCode.OK in codes
    _check_control_untouched(state)
    assert _rss(server.proc.pid) < state["rss"] + RSS_SLACK
