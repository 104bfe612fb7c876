"""openpi's msgpack-numpy frames (t2mem_server.openpi_codec) against the real ``openpi_client`` package,
the request's control keys, the Api-Key header and the book of named episodes (t2mem_server.openpi_ws)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy

from t2mem_protos.errors import InvalidArgument
from t2mem_server.openpi_codec import error_text, pack_frame, unpack_frame
from t2mem_server.openpi_ws import MAX_DETACHED, EpisodeBook, api_key_as_bearer, split_request
from t2mem_sessions.owners import Principal


def _raw_array(dtype: str, shape: list[int], data: bytes) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


@pytest.mark.parametrize(
    "value",
    [
        np.arange(12, dtype=np.uint8).reshape(2, 2, 3),
        np.random.default_rng(0).random((3, 4)),  # float64, as openpi clients send states
        np.arange(6, dtype=">i4").reshape(3, 2),  # big-endian: dtype.str carries the byte order
        np.array([True, False]),
        np.zeros((0, 3), np.float32),
    ],
)
def test_openpi_client_arrays_decode_exactly(value: np.ndarray) -> None:
    frame = unpack_frame(msgpack_numpy.packb({"observation/state": value}))
    got = frame["observation/state"]
    assert got.dtype == value.dtype and got.shape == value.shape
    np.testing.assert_array_equal(got, value)
    assert not got.flags.writeable  # a view of the received bytes


def test_openpi_client_scalars_and_nesting_decode() -> None:
    sent = {
        "t2mem/noise_seed": np.int64(7),
        "flag": np.bool_(True),
        "images": {"cam_high": np.ones((3, 2, 2), np.uint8)},
        "prompt": "lift",
    }
    frame = unpack_frame(msgpack_numpy.packb(sent))
    assert frame["t2mem/noise_seed"] == 7 and frame["t2mem/noise_seed"].dtype == np.int64
    assert frame["flag"] is np.True_ or frame["flag"] == np.True_
    assert frame["images"]["cam_high"].shape == (3, 2, 2)
    assert frame["prompt"] == "lift"


def test_replies_decode_with_openpi_client() -> None:
    actions = np.random.default_rng(1).random((4, 5)).astype(np.float32)
    raw = pack_frame({"actions": actions, "t2mem/step": 3, "server_timing": {"infer_ms": 1.5}})
    got = msgpack_numpy.unpackb(raw)
    assert got["actions"].dtype == np.float32 and got["actions"].shape == (4, 5)
    np.testing.assert_array_equal(got["actions"], actions)
    assert got["t2mem/step"] == 3 and got["server_timing"] == {"infer_ms": 1.5}
    plain = msgpack.unpackb(raw, raw=False, strict_map_key=False)  # the form on the wire
    assert plain["actions"][b"__ndarray__"] is True
    assert plain["actions"][b"dtype"] == "<f4" and plain["actions"][b"shape"] == [4, 5]
    assert plain["actions"][b"data"] == actions.tobytes()


@pytest.mark.parametrize("dtype", ["|O", "<c8", "<c16", "|V8", "<U2", "<M8[s]"])
def test_object_void_complex_and_other_dtypes_are_refused_naming_the_key(dtype: str) -> None:
    raw = msgpack.packb({"images": {"cam_high": _raw_array(dtype, [1], b"\0" * 16)}})
    with pytest.raises(InvalidArgument, match=r"^images\.cam_high: expected a bool, integer or floating"):
        unpack_frame(raw)


def test_openpi_client_itself_refuses_what_the_server_refuses() -> None:
    with pytest.raises(ValueError, match="Unsupported dtype"):
        msgpack_numpy.packb({"x": np.zeros(2, np.complex64)})


def test_a_shape_that_does_not_fit_the_data_is_refused() -> None:
    raw = msgpack.packb({"observation/state": _raw_array("<f4", [3], b"\0" * 8)})
    with pytest.raises(InvalidArgument, match=r"^observation/state: expected 12 bytes for <f4 \[3\], got 8"):
        unpack_frame(raw)


def _nested(depth: int) -> dict:
    value: object = 1
    for _ in range(depth):
        value = [value]
    return {"a": value}


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (msgpack.packb([1, 2]), "frame: expected a msgpack map"),
        (b"\xc1", "frame: expected one msgpack document"),
        (msgpack.packb({"a": 1}) + b"\x01", "frame: expected one msgpack document"),
        (msgpack.packb({1: 2}), "frame: expected string keys"),
        (msgpack.packb(_nested(20)), "nested at most 16 levels deep"),
    ],
)
def test_malformed_frames_are_refused(raw: bytes, message: str) -> None:
    with pytest.raises(InvalidArgument, match=message):
        unpack_frame(raw)


def test_error_text_carries_code_and_message() -> None:
    err = InvalidArgument("observation/state: expected 5 values, got 8", {"field": "observation/state"})
    assert error_text(err) == "t2mem invalid_argument: observation/state: expected 5 values, got 8"


# ---------------------------------------------------------------------------------------------
# Control keys and the Api-Key header


def test_control_keys_are_split_from_the_observation() -> None:
    controls, keys = split_request(
        {"reset": True, "episode_id": "e1", "t2mem/noise_seed": 3, "t2mem/write": False, "prompt": "p"}
    )
    assert controls.reset and controls.episode_id == "e1" and not controls.observe
    assert controls.noise_seed == 3 and controls.write is False
    assert keys == {"prompt": "p"}


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        ({"t2mem/obsrve": True}, r"^t2mem/obsrve: expected one of the t2mem keys"),
        ({"reset": 1}, r"^reset: expected a boolean, got int"),
        ({"t2mem/observe": "yes"}, r"^t2mem/observe: expected a boolean, got str"),
        ({"t2mem/observe": True, "t2mem/write": False}, r"^t2mem/write: expected nothing with t2mem/observe"),
        ({"t2mem/observe": True, "t2mem/noise_seed": 1}, r"^t2mem/noise_seed: expected nothing"),
    ],
)
def test_bad_control_keys_are_refused(frame: dict, message: str) -> None:
    with pytest.raises(InvalidArgument, match=message):
        split_request(frame)


@pytest.mark.parametrize(
    ("header", "expected"),
    [
        ("Api-Key abc123", "Bearer abc123"),
        ("api-key  abc123 ", "Bearer abc123"),
        ("Bearer abc123", "Bearer abc123"),
        ("Basic abc123", "Basic abc123"),
        (None, None),
    ],
)
def test_api_key_header_becomes_the_bearer_the_authenticator_checks(header, expected) -> None:
    assert api_key_as_bearer(header) == expected


# ---------------------------------------------------------------------------------------------
# Named episodes waiting for a reconnect


def test_episode_book_claims_detaches_resumes_and_evicts_the_oldest() -> None:
    book = EpisodeBook()
    assert book.claim("a") is None  # a new episode
    with pytest.raises(InvalidArgument, match="^episode_id: expected an episode no other connection"):
        book.claim("a")
    assert book.detach("a", 7, None) == []
    assert book.claim("a") == 7  # resumed at its next step
    book.release("a")
    assert book.claim("a") is None  # released (ended), not waiting: a new episode again
    for i in range(MAX_DETACHED):
        book.claim(f"e{i}")
        assert book.detach(f"e{i}", i, None) == []
    assert book.detach("a", 1, None) == ["e0"]  # past the bound the oldest waiting one goes
    assert book.expire("e1") and not book.expire("e1")
    assert book.claim("e2") == 2 and "e0" not in book.detached


def test_a_waiting_episode_is_resumed_only_by_its_principal_or_an_admin() -> None:
    alice, bob, admin = Principal("token:aaaaaaaa"), Principal("token:bbbbbbbb"), Principal("token:c", True)
    book = EpisodeBook()
    book.claim("a", alice)
    book.detach("a", 5, None, alice)
    assert book.claim("a", bob) is None  # not resumed: Bob's request is a Reset of the ID
    assert book.detached["a"][:1] == (5,)  # still waiting for its owner
    book.release("a")  # Bob's Reset was refused
    assert book.claim("a", alice) == 5 and "a" not in book.detached
    book.detach("a", 6, None, alice)
    assert book.claim("a", admin) == 6
    book.detach("a", 7, None, None)  # a server without tokens: anyone's
    assert book.claim("a", bob) == 7
