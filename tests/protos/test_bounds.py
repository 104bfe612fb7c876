"""The bounds of a document checked on its bytes before parsing (t2mem_protos.bounds): hostile
documents are refused naming the field, valid requests pass, and the msgpack scanner reads the
framing exactly as msgpack does."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from t2mem_protos import bounds, wire
from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos.bounds import MAX_ITEMS, MAX_VALUES, WireError, scan_msgpack, scan_proto


def _observation() -> dict:
    rng = np.random.default_rng(0)
    return {
        "images": {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in ("front", "wrist")},
        "state": rng.normal(size=5).astype(np.float32),
        "prompt": "pick the cube, then place it",
    }


def _act() -> dict:
    return {"episode_id": "e", "step": 3, "observation": _observation(), "write": True, "noise_seed": 7}


def _refused(fn, *args) -> WireError:
    with pytest.raises(WireError) as err:
        fn(*args)
    return err.value


# ---------------------------------------------------------------------------------------------
# msgpack


def test_valid_requests_and_large_payloads_pass() -> None:
    scan_msgpack(wire.packb(_act()))
    scan_msgpack(wire.packb({"episode_id": "e", "data": b"\0" * (40 << 20)}))  # a Restore's snapshot
    scan_msgpack(msgpack.packb([1] * MAX_ITEMS))
    assert wire.unpackb(wire.packb(_act()))["observation"]["prompt"] == "pick the cube, then place it"


def test_a_list_of_nils_is_refused_by_its_header() -> None:
    n = (16 << 20) - 16
    err = _refused(scan_msgpack, b"\xdd" + n.to_bytes(4, "big") + b"\xc0" * n)
    assert str(err) == f"body: expected a list of at most {MAX_ITEMS} items, got {n}"


def test_many_small_containers_are_refused_past_the_value_count() -> None:
    inner = b"\xdc\x00\x40" + b"\x80" * 64  # a list of 64 empty maps
    doc = b"\xdc\x00\x40" + inner * 64
    err = _refused(scan_msgpack, doc)
    assert str(err).startswith("body[")
    assert f"a document of at most {MAX_VALUES} keys and values" in str(err)


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        (msgpack.packb({"prompt": msgpack.ExtType(3, b"xy")}), "prompt: expected no msgpack extension types"),
        (msgpack.packb({"t": msgpack.Timestamp(5, 0)}), "t: expected no msgpack extension types"),
        (b"\xc1", "body: expected one msgpack document, got the reserved byte 0xc1"),
        (b"\xdb\xff\xff\xff\xff", "body: expected one msgpack document, got truncated bytes"),
        (b"\x93\x01\x02", "body: expected one msgpack document, got truncated bytes"),
        (b"\xcf\x01", "body: expected one msgpack document, got truncated bytes"),
        (b"", "body: expected one msgpack document, got truncated bytes"),
        (msgpack.packb({"a": 1}) + b"\x00\x00", "body: expected one msgpack document, got 2 bytes after it"),
        (
            msgpack.packb({"observation": {"images": {"front": list(range(65))}}}),
            "observation.images.front: expected a list of at most 64 items, got 65",
        ),
        (
            msgpack.packb({f"k{i}": i for i in range(65)}),
            "body: expected a map of at most 64 entries, got 65",
        ),
    ],
)
def test_hostile_framing_is_refused_naming_the_field(doc: bytes, message: str) -> None:
    assert str(_refused(scan_msgpack, doc)).startswith(message)


def test_nesting_is_bounded() -> None:
    doc: object = 1
    for _ in range(bounds.MAX_DEPTH):
        doc = [doc]
    scan_msgpack(msgpack.packb(doc))
    assert "nested at most 16 levels deep" in str(_refused(scan_msgpack, msgpack.packb([doc])))


def test_strings_that_are_not_utf8_are_refused_naming_the_field() -> None:
    doc = msgpack.packb({"episode_id": "e\x01", "observation": {"prompt": "ab"}})
    bad_id = doc.replace(b"e\x01", b"e\xff")
    assert str(_refused(wire.unpackb, bad_id)).startswith(
        "episode_id: expected UTF-8 text, got invalid UTF-8"
    )
    bad_prompt = doc.replace(b"\xa2ab", b"\xa2\xed\xa0")  # a UTF-8-encoded surrogate half
    assert str(_refused(wire.unpackb, bad_prompt)).startswith("observation.prompt: expected UTF-8 text")
    bad_key = doc.replace(b"episode_id", b"episode\xc0id")
    assert str(_refused(wire.unpackb, bad_key)).startswith("body: expected UTF-8 text")


# Documents of every msgpack kind, then cut, extended or with bytes flipped: wherever the scan
# accepts the bytes msgpack reads exactly one document from them, and wherever msgpack reads one
# within the bounds the scan accepts it.
_leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=False),
    st.text(max_size=40),
    st.binary(max_size=300),
)
_docs = st.recursive(
    _leaves,
    lambda inner: st.one_of(
        st.lists(inner, max_size=70), st.dictionaries(st.text(max_size=6), inner, max_size=70)
    ),
    max_leaves=40,
)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    doc=_docs, cut=st.integers(min_value=0, max_value=8), flips=st.lists(st.integers(0, 10**6), max_size=3)
)
def test_the_scan_reads_msgpack_framing_as_msgpack_does(doc, cut, flips) -> None:
    data = bytearray(msgpack.packb(doc, use_bin_type=True))
    for at in flips:
        data[at % len(data)] ^= 0x5A
    data = bytes(data[: len(data) - cut] if cut < len(data) else data)
    try:
        scan_msgpack(data)
        scanned = None
    except WireError as err:
        scanned = str(err)
    try:  # maps as lists of pairs: no key is hashed, so only the framing can fail
        msgpack.unpackb(
            data, raw=False, strict_map_key=False, object_pairs_hook=list, unicode_errors="surrogateescape"
        )
        parsed = None
    except (ValueError, msgpack.UnpackException) as err:
        parsed = repr(err)
    if scanned is None:
        assert parsed is None, (data[:80], parsed)
    elif parsed is None:
        assert any(part in scanned for part in ("at most", "extension", "nested")), (
            scanned
        )  # refused only for a bound, never for framing msgpack reads


# ---------------------------------------------------------------------------------------------
# JSON


def test_json_values_are_bounded_before_parsing() -> None:
    valid = wire.dumps_json(_act())
    bounds.check_json_size(valid)
    assert wire.loads_json(valid)["step"] == 3
    zeros = b"[" + b"0," * (8 << 20) + b"0]"
    err = _refused(wire.loads_json, zeros)
    assert str(err).startswith(f"body: expected a JSON document of at most {MAX_VALUES} keys and values")
    assert bounds.json_value_bound(b'{"a": [1, 2], "b": {}}') >= 6  # a, [1, 2], 1, 2, b, {} and the root


def test_lone_surrogates_in_json_are_refused_naming_the_field() -> None:
    err = _refused(wire.loads_json, b'{"episode_id": "\\udc80"}')
    assert str(err) == (
        "episode_id: expected UTF-8 text, got invalid UTF-8 or a lone surrogate (U+DC80) at character 0"
    )
    assert str(_refused(wire.loads_json, b'{"a\\ud800": 1}')).startswith("body: expected UTF-8 text")
    deep = json.dumps({"observation": {"prompt": "ok\udfff"}}).encode()
    assert str(_refused(wire.loads_json, deep)).startswith("observation.prompt: expected UTF-8 text")
    assert wire.loads_json(json.dumps({"prompt": "é \U0001f916"}).encode())["prompt"] == "é \U0001f916"


def test_json_containers_are_bounded() -> None:
    err = _refused(wire.loads_json, json.dumps({"shape": list(range(65))}).encode())
    assert str(err) == f"shape: expected a list of at most {MAX_ITEMS} items, got 65"


# ---------------------------------------------------------------------------------------------
# protobuf


def _act_proto() -> pb.ActRequest:
    req = pb.ActRequest(episode_id="e", step=1, write=True, noise_seed=3)
    wire.observation_to_proto(_observation(), req.observation)
    return req


def test_valid_messages_pass() -> None:
    scan_proto(_act_proto().SerializeToString(), pb.ActRequest.DESCRIPTOR)
    scan_proto(
        pb.RestoreRequest(episode_id="e", data=b"\0" * (40 << 20)).SerializeToString(),
        pb.RestoreRequest.DESCRIPTOR,
    )


def test_many_map_entries_are_refused_before_parsing() -> None:
    req = pb.ActRequest(episode_id="e")
    for i in range(500):
        req.observation.images[f"i{i}"].dtype = "u"
    err = _refused(scan_proto, req.SerializeToString(), pb.ActRequest.DESCRIPTOR)
    assert str(err) == f"observation.images: expected at most {MAX_ITEMS} entries, got more"


def test_unknown_fields_count() -> None:
    data = b"\x78\x01" * (MAX_VALUES + 1)
    err = _refused(scan_proto, data, pb.ActRequest.DESCRIPTOR)
    assert str(err).startswith("request: expected")
    scan_proto(b"\x78\x01" * 10, pb.ActRequest.DESCRIPTOR)  # a few unknown fields are fine


def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    return bytes(out + bytes([n]))


def test_repeated_fields_count() -> None:
    shape = b"".join(b"\x10\x01" for _ in range(MAX_ITEMS + 1))  # Tensor.shape, unpacked
    state = b"\x12" + _varint(len(shape)) + shape
    data = b"\x1a" + _varint(len(state)) + state  # ActRequest.observation.state
    err = _refused(scan_proto, data, pb.ActRequest.DESCRIPTOR)
    assert str(err) == f"observation.state.shape: expected at most {MAX_ITEMS} occurrences, got more"


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\x0a\x03e\xff\x01", "episode_id: expected UTF-8 text, got invalid UTF-8 at byte 1"),
        (b"\x0a\x05\xed\xb2\x80xy", "episode_id: expected UTF-8 text"),
        (b"\x7b\x0c", "request: expected a protobuf message without groups, got wire type 3"),
        (b"\x0a\x09abc", "request: expected a serialized ActRequest, got undecodable bytes"),
        (b"\x80", "request: expected a serialized ActRequest, got undecodable bytes"),
        (b"\x7e\x00", "request: expected a protobuf message without groups, got wire type 6"),
    ],
)
def test_malformed_messages_name_the_field(data: bytes, message: str) -> None:
    assert str(_refused(scan_proto, data, pb.ActRequest.DESCRIPTOR)).startswith(message)


def test_the_parsed_observation_is_counted_before_its_entries_are_read() -> None:
    obs = pb.Observation()
    for i in range(MAX_ITEMS + 1):
        obs.images[f"c{i}"].dtype = "uint8"
    obs.state.dtype = "float32"
    err = _refused(wire.observation_from_proto, obs)
    assert str(err) == f"observation.images: expected a map of at most {MAX_ITEMS} cameras, got 65"
    t = pb.Tensor(dtype="uint8", shape=[1] * 9, data=b"\0")
    assert (
        str(_refused(wire.tensor_from_proto, t, "x"))
        == "x.shape: expected at most 8 dimensions, got 9 dimensions"
    )
