"""The decoders of both front-ends of a real ``t2mem-serve`` against hostile bodies: every string
must be UTF-8 text (a lone surrogate in JSON, invalid UTF-8 in msgpack or protobuf), every
document within the bounds of ``t2mem_protos.bounds``, every dtype one of the protocol's. Each is
refused as ``invalid_argument`` naming the field, whatever reply type was asked for, never as an
``internal`` error or a traceback, and changes nothing (a control episode's snapshot and its
replayed actions stay exactly as they were).
"""

from __future__ import annotations

import grpc
import httpx
import msgpack
import numpy as np
import pytest

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_protos import wire

CONTROL = "control"


@pytest.fixture(scope="module")
def server(serve, make_obs):
    server = serve()
    channel = grpc.insecure_channel(server.grpc_target)
    stub = pb_grpc.PolicyServiceStub(channel)
    stub.Reset(pb.ResetRequest(episode_id=CONTROL))
    act = pb.ActRequest(episode_id=CONTROL, step=0, write=True, noise_seed=3)
    wire.observation_to_proto(make_obs(0), act.observation)
    actions = wire.tensor_from_proto(stub.Act(act).actions, copy=True)
    snapshot = stub.Snapshot(pb.SnapshotRequest(episode_id=CONTROL)).data
    yield server, stub, act, actions, snapshot
    channel.close()
    server.terminate()


def _unchanged(server) -> None:
    process, stub, act, actions, snapshot = server
    assert stub.Snapshot(pb.SnapshotRequest(episode_id=CONTROL)).data == snapshot
    replay = stub.Act(act)
    assert replay.replayed
    np.testing.assert_array_equal(wire.tensor_from_proto(replay.actions), actions)
    assert "Traceback" not in process.output, process.output[-3000:]


def _obs_body(make_obs, **changes) -> dict:
    obs = make_obs(1)
    return {"episode_id": CONTROL, "step": 1, "observation": {**obs, **changes}}


def _replace(body: bytes, old: bytes, new: bytes) -> bytes:
    assert body.count(old) == 1
    return body.replace(old, new)


# (name, path, content-type, body, the field the error names)
def _http_cases(make_obs) -> list[tuple[str, str, str, bytes, str]]:
    packed = wire.packb(_obs_body(make_obs, prompt="PROMPT-MARK"))
    dtype = "observation.state.dtype"
    many = b'{"episode_id": "e", "x": [' + b"0," * 5000 + b"0]}"
    return [
        ("json lone surrogate episode_id", "reset", "json", b'{"episode_id": "\\udc80"}', "episode_id"),
        ("json lone surrogate high half", "reset", "json", b'{"episode_id": "ep\\ud800x"}', "episode_id"),
        ("json encoded surrogate", "reset", "json", b'{"episode_id": "\xed\xb2\x80"}', "episode_id"),
        ("json surrogate in a key", "reset", "json", b'{"episode_id": "e", "\\udc80": 1}', "body"),
        (
            "json surrogate in the prompt",
            "act",
            "json",
            wire.dumps_json(_obs_body(make_obs, prompt="PROMPT-MARK")).replace(b"PROMPT-MARK", b"\\udfff"),
            "observation.prompt",
        ),
        ("json surrogate in a dtype", "act", "json", _json_dtype(make_obs, "\\udc80"), dtype),
        ("json too many values", "reset", "json", many, "body"),
        ("json a long list", "reset", "json", b'{"episode_id": "e", "x": [' + b"0," * 100 + b"0]}", "x"),
        ("msgpack invalid UTF-8 episode_id", "reset", "msgpack", _msgpack_id(b"\xff\xfe"), "episode_id"),
        ("msgpack encoded surrogate", "reset", "msgpack", _msgpack_id(b"\xed\xa0\x80"), "episode_id"),
        (
            "msgpack invalid UTF-8 prompt",
            "act",
            "msgpack",
            _replace(packed, b"PROMPT-MARK", b"PROMPT\xffMARK"),
            "observation.prompt",
        ),
        ("msgpack extension", "reset", "msgpack", _ext_id(), "episode_id"),
        ("msgpack nils", "reset", "msgpack", b"\xdd\x00\x10\x00\x00" + b"\xc0" * (1 << 20), "body"),
        ("msgpack float128 state", "act", "msgpack", _msgpack_dtype(make_obs, "float128"), dtype),
        ("msgpack sub-array dtype", "act", "msgpack", _msgpack_dtype(make_obs, "(9999999999,)f4"), dtype),
        ("msgpack dtype of 200 characters", "act", "msgpack", _msgpack_dtype(make_obs, "f4," * 66), dtype),
        ("msgpack dtype not a string", "act", "msgpack", _msgpack_dtype(make_obs, 5), dtype),
    ]


def _ext_id() -> bytes:
    return msgpack.packb({"episode_id": msgpack.ExtType(1, b"")})


def _msgpack_id(raw: bytes) -> bytes:
    marker = "M" * len(raw)
    return _replace(msgpack.packb({"episode_id": marker}), marker.encode(), raw)


def _state_object(dtype: object) -> dict:
    return {"__ndarray__": True, "dtype": dtype, "shape": [5], "data": b"\0" * 20}


def _msgpack_dtype(make_obs, dtype: object) -> bytes:
    return wire.packb(_obs_body(make_obs, state=_state_object(dtype)))


def _json_dtype(make_obs, escaped: str) -> bytes:
    """A JSON Act whose state's dtype is the JSON string text ``escaped``."""
    return _replace(
        wire.dumps_json(_obs_body(make_obs)), b'"dtype": "float32"', b'"dtype": "' + escaped.encode() + b'"'
    )


@pytest.mark.parametrize("accept", ["application/json", "application/msgpack"])
def test_http_bodies_are_refused_naming_the_field(server, make_obs, accept) -> None:
    process = server[0]
    with httpx.Client(base_url=process.http_url, timeout=60) as http:
        for name, path, media, body, field in _http_cases(make_obs):
            r = http.post(
                f"/v1/{path}",
                content=body,
                headers={"content-type": f"application/{media}", "accept": accept},
            )
            assert r.status_code == 422, (name, r.status_code, r.text[:300])
            assert r.headers["content-type"] == "application/json", name
            error = r.json()["error"]
            assert error["code"] == "invalid_argument", (name, error)
            assert error["message"].startswith(f"{field}: expected"), (name, error["message"])
    _unchanged(server)


def _grpc_episode_id(raw: bytes) -> bytes:
    return b"\x0a" + bytes([len(raw)]) + raw  # field 1 (episode_id), length-delimited


def _grpc_cases(make_obs) -> list[tuple[str, str, bytes, str]]:
    act = pb.ActRequest(episode_id=CONTROL, step=1)
    wire.observation_to_proto({**make_obs(1), "prompt": "PROMPT-MARK"}, act.observation)
    packed = act.SerializeToString()
    many = pb.ActRequest(episode_id="e")
    for i in range(100):
        many.observation.images[f"c{i}"].dtype = "uint8"
    return [
        ("invalid UTF-8 episode_id", "Reset", _grpc_episode_id(b"\xff\xfe"), "episode_id"),
        ("encoded surrogate", "Reset", _grpc_episode_id(b"\xed\xb2\x80"), "episode_id"),
        (
            "invalid UTF-8 prompt",
            "Act",
            _replace(packed, b"PROMPT-MARK", b"PROMPT\xffMARK"),
            "observation.prompt",
        ),
        ("100 images", "Act", many.SerializeToString(), "observation.images"),
        ("unknown group", "Reset", b"\x7b\x7c", "request"),
        ("5000 unknown fields", "Reset", b"\x78\x01" * 5000, "request"),
    ]


def test_grpc_messages_are_refused_naming_the_field(server, make_obs) -> None:
    process = server[0]
    channel = grpc.insecure_channel(process.grpc_target)
    try:
        for name, method, body, field in _grpc_cases(make_obs):
            call = channel.unary_unary(f"/t2mem.v1.PolicyService/{method}", lambda b: b, lambda b: b)
            with pytest.raises(grpc.RpcError) as err:
                call(body, timeout=60)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (name, err.value.details())
            trailing = dict(err.value.trailing_metadata() or ())
            assert trailing["t2mem-error-code"] == "invalid_argument", name
            assert err.value.details().startswith(f"{field}: expected"), (name, err.value.details())
    finally:
        channel.close()
    _unchanged(server)
