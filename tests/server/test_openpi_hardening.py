"""The openpi port of a real ``t2mem-serve`` as a hostile client sees it (the test checkpoint, the
LIBERO preset, a token file): every malformed frame is refused as ``invalid_argument`` naming the
key, never ``internal`` and never with a traceback in the log, and a refused request changes
nothing: the named episode it was sent on continues at its next step with its memory (read through
the gRPC Snapshot call). A token removed from the token file and re-read on SIGHUP stops serving
the connections opened with it.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect as ws_connect

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")

TOKEN = "openpi-hardening-token-0123456789"  # the tests' own calls
REVOKED = "openpi-hardening-revoked-987654321"  # removed from the file by the revocation test
EPISODE = "hostile"


@pytest.fixture(scope="module")
def token_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("tokens") / "tokens"
    path.write_text(f"{TOKEN}\n{REVOKED}\n")
    return path


@pytest.fixture(scope="module")
def server(serve, token_file):
    server = serve("--openpi-port", "0", "--openpi-preset", "libero", "--token-file", str(token_file))
    yield server
    server.terminate()


@pytest.fixture(scope="module")
def grpc(server, connect):
    client = connect(server, "grpc", token=TOKEN)
    yield client
    client.close()


def _port(server) -> int:
    return server.info["openpi"]["port"]


def _libero(seed: int, size: int = 48) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=5),
        "prompt": f"pick the cube {seed}",
    }


class Ws:
    """A raw connection with a token, past its metadata frame."""

    def __init__(self, server, token: str = TOKEN) -> None:
        self.ws = ws_connect(
            f"ws://127.0.0.1:{_port(server)}", additional_headers={"Authorization": f"Api-Key {token}"}
        )
        assert isinstance(self.ws.recv(timeout=30), bytes)

    def send(self, frame: dict[str, Any] | bytes | str) -> dict[str, Any]:
        """A request that succeeds: its reply."""
        self.ws.send(frame if isinstance(frame, (bytes, str)) else msgpack_numpy.packb(frame))
        reply = self.ws.recv(timeout=60)
        assert isinstance(reply, bytes), reply
        return msgpack_numpy.unpackb(reply)

    def error(self, frame: dict[str, Any] | bytes | str) -> str:
        """A request that fails: its text frame (the server then closes with 1011)."""
        self.ws.send(frame if isinstance(frame, (bytes, str)) else msgpack_numpy.packb(frame))
        text = self.ws.recv(timeout=60)
        assert isinstance(text, str), "expected the error's text frame"
        with pytest.raises(ConnectionClosed):
            self.ws.recv(timeout=30)
        assert self.ws.close_code == 1011
        return text

    def close(self) -> None:
        self.ws.close()


def _resume(server, episode_id: str, seed: int) -> tuple[Ws, dict[str, Any]]:
    """A connection that continues ``episode_id`` with one Act without a write (the state stays);
    retried while the server has not yet seen the previous connection close."""
    deadline = time.monotonic() + 10
    while True:
        ws = Ws(server)
        frame = {**_libero(seed), "episode_id": episode_id, "t2mem/write": False, "t2mem/noise_seed": 1}
        ws.ws.send(msgpack_numpy.packb(frame))
        reply = ws.ws.recv(timeout=60)
        if isinstance(reply, bytes):
            return ws, msgpack_numpy.unpackb(reply)
        ws.close()
        assert "no other connection is driving" in reply and time.monotonic() < deadline, reply
        time.sleep(0.05)


def _state(grpc, episode_id: str, snapshot_content) -> tuple[dict[str, np.ndarray], str]:
    """The episode's fast state and next step (the Snapshot's metadata)."""
    tensors, meta = snapshot_content(grpc.snapshot(episode_id)["data"])
    return {k: v for k, v in tensors.items() if k.startswith("layers.")}, meta["next_step"]


def _same(a: tuple[dict[str, np.ndarray], str], b: tuple[dict[str, np.ndarray], str]) -> bool:
    return a[1] == b[1] and a[0].keys() == b[0].keys() and all(np.array_equal(a[0][k], b[0][k]) for k in a[0])


@pytest.fixture(scope="module")
def named_episode(server, grpc) -> Iterator[str]:
    """``EPISODE`` after steps 0 and 1 (both written), its connection closed: it waits for a reconnect."""
    ws = Ws(server)
    assert ws.send({**_libero(0), "episode_id": EPISODE})["t2mem/step"] == 0
    assert ws.send(_libero(1))["t2mem/step"] == 1
    ws.close()
    yield EPISODE


def _raw_array(dtype: Any, shape: Any, data: Any) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def _with(key: str, value: Any, seed: int = 5) -> bytes:
    """A LIBERO frame with ``key`` set to ``value`` (packed as it is: raw msgpack maps stay raw)."""
    frame = {**_libero(seed), key: value}
    return msgpack_numpy.packb(frame)


def _raw(frame: dict) -> bytes:
    return msgpack.packb(frame, use_bin_type=True)


def _nested(depth: int) -> Any:
    value: Any = 1
    for _ in range(depth):
        value = [value]
    return value


def _img(value: Any) -> bytes:
    return _with("observation/image", value)


def _scalar(data: Any, dtype: str) -> bytes:
    return _with("observation/state", {b"__npgeneric__": True, b"data": data, b"dtype": dtype})


def _bad_utf8(key: str, raw: bytes, array: bool = False) -> bytes:
    """A LIBERO frame whose ``key`` (or, with ``array``, the dtype of its image) is the msgpack
    string of the bytes ``raw``, which are not UTF-8."""
    marker = "\x01" * len(raw)
    frame = _img(_raw_array(marker, [1], b"x")) if array else _with(key, marker)
    assert frame.count(marker.encode()) == 1
    return frame.replace(marker.encode(), raw)


IMAGE = "observation/image"
STATE = "observation/state"
NO_WRIST = {k: v for k, v in _libero(3).items() if "wrist" not in k}

# (name, frame, the field the error names)
MALFORMED: list[tuple[str, Any, str]] = [
    ("top-level ndarray", msgpack_numpy.packb(np.zeros(3)), "frame"),
    ("top-level numpy scalar", msgpack_numpy.packb(np.float64(1.0)), "frame"),
    ("top-level list", msgpack.packb([1, 2]), "frame"),
    ("top-level string", msgpack.packb("observation"), "frame"),
    ("top-level nil", msgpack.packb(None), "frame"),
    ("top-level bin", msgpack.packb(b"\x00\x01", use_bin_type=True), "frame"),
    ("empty frame", b"", "frame"),
    ("text frame", "a text frame", "frame"),
    ("truncated", msgpack_numpy.packb(_libero(2))[:-7], "frame"),
    ("trailing bytes", msgpack_numpy.packb(_libero(2)) + b"\x01", "frame"),
    ("reserved byte", b"\xc1", "frame"),
    ("bytes keys", _raw({b"observation/image": 1}), "frame"),
    ("integer keys", _raw({1: 2}), "frame"),
    ("invalid UTF-8 key", b"\x81\xa2\xff\xfe\x01", "frame"),
    ("a map of numpy scalars", msgpack_numpy.packb({k: np.float32(1.0) for k in _libero(0)}), IMAGE),
    ("episode_id array", _with("episode_id", np.array([1])), "episode_id"),
    ("episode_id list", _with("episode_id", [1]), "episode_id"),
    ("episode_id 300 characters", _with("episode_id", "e" * 300), "episode_id"),
    ("episode_id empty", _with("episode_id", ""), "episode_id"),
    ("episode_id integer", _with("episode_id", 7), "episode_id"),
    ("episode_id numpy scalar", _with("episode_id", np.int64(7)), "episode_id"),
    ("episode_id map", _with("episode_id", {"a": 1}), "episode_id"),
    ("episode_id invalid UTF-8", _bad_utf8("episode_id", b"ep\xed\xb2\x80"), "episode_id"),
    ("reset array", _with("reset", np.array([True])), "reset"),
    ("reset string", _with("reset", "yes"), "reset"),
    ("write array", _with("t2mem/write", np.array([1])), "t2mem/write"),
    ("write integer", _with("t2mem/write", 1), "t2mem/write"),
    ("noise_seed negative", _with("t2mem/noise_seed", -1), "t2mem/noise_seed"),
    ("noise_seed float", _with("t2mem/noise_seed", 1.5), "t2mem/noise_seed"),
    ("noise_seed array", _with("t2mem/noise_seed", np.array([3])), "t2mem/noise_seed"),
    ("noise_seed string", _with("t2mem/noise_seed", "3"), "t2mem/noise_seed"),
    ("observe list", _with("t2mem/observe", [1]), "t2mem/observe"),
    ("disable_writes string", _with("t2mem/disable_writes", "x"), "t2mem/disable_writes"),
    ("unknown t2mem key", _with("t2mem/bogus", 1), "t2mem/bogus"),
    ("unknown key", _with("foo", 1), "foo"),
    ("image list", _img([[1, 2, 3]]), IMAGE),
    ("image str-key array map", _img({"__ndarray__": True}), IMAGE),
    ("image shape past 2**31", _img(_raw_array("|u1", [0, 2**63], b"")), IMAGE),
    ("image shape negative", _img(_raw_array("|u1", [-1], b"")), IMAGE),
    ("image shape float", _img(_raw_array("|u1", [1.5], b"x")), IMAGE),
    ("image shape string", _img(_raw_array("|u1", "abc", b"x")), IMAGE),
    ("image shape bools", _img(_raw_array("|u1", [True], b"x")), IMAGE),
    ("image shape 100 dims", _img(_raw_array("|u1", [1] * 100, b"x")), IMAGE),
    ("image dtype float128", _img(_raw_array("<f16", [1], b"\0" * 16)), IMAGE),
    ("image dtype sub-array", _img(_raw_array("(99999999999,99999999999)f4", [1], b"")), IMAGE),
    ("image dtype structured", _img(_raw_array("f4," * 50, [1], b"")), IMAGE),
    ("image dtype object", _img(_raw_array("|O", [1], b"\0" * 8)), IMAGE),
    ("image dtype integer", _img(_raw_array(5, [1], b"x")), IMAGE),
    ("image dtype invalid UTF-8", _bad_utf8(IMAGE, b"<f\xff", array=True), IMAGE),
    ("image data string", _img(_raw_array("|u1", [1], "x")), IMAGE),
    ("image data short", _img(_raw_array("|u1", [4, 4, 3], b"x")), IMAGE),
    ("image NaN floats", _img(np.full((8, 8, 3), np.nan)), IMAGE),
    ("image 0-d", _img(np.uint8(3)), IMAGE),
    ("image 1-d", _img(np.zeros(12, np.uint8)), "observation.images.front"),
    ("image bool", _img(np.zeros((4, 4, 3), bool)), "observation.images.front"),
    ("scalar overflow", _scalar(300, "|u1"), STATE),
    ("scalar of a string", _scalar("x", "<f4"), STATE),
    ("scalar complex", _scalar(1.0, "<c8"), STATE),
    ("state string", _with(STATE, "0 0 0 0 0"), STATE),
    ("state list", _with(STATE, [0.0] * 5), STATE),
    ("state bools", _with(STATE, np.zeros(5, bool)), STATE),
    ("state too short", _with(STATE, np.zeros(4)), STATE),
    ("state infinite after the cast", _with(STATE, np.full(5, 1e300)), "observation.state"),
    ("state NaN", _with(STATE, np.array([0, np.nan, 0, 0, 0])), "observation.state"),
    ("missing wrist image", msgpack_numpy.packb(NO_WRIST), "observation/wrist_image"),
    ("prompt integer", _with("prompt", 5), "observation.prompt"),
    ("prompt list", _with("prompt", ["a"]), "observation.prompt"),
    ("prompt bytes", _with("prompt", b"pick"), "observation.prompt"),
    ("prompt over the token budget", _with("prompt", "pick " * 2000), "observation.prompt"),
    ("prompt invalid UTF-8", _bad_utf8("prompt", b"pick\xffcube"), "prompt"),
    ("nested 20 deep", _with("foo", _nested(20)), "foo"),
    ("extension type", _with("prompt", msgpack.ExtType(5, b"x")), "prompt"),
    ("timestamp extension", _with("prompt", msgpack.Timestamp(1, 0)), "prompt"),
    ("a list of 100 items", _with("foo", list(range(100))), "foo"),
    ("a map of 100 entries", _raw({f"k{i}": i for i in range(100)}), "frame"),
]


def _malformed_ids() -> list[str]:
    return [name for name, _, _ in MALFORMED]


def _no_internal(server) -> None:
    import httpx

    text = httpx.get(f"{server.http_url}/metrics", headers={"authorization": f"Bearer {TOKEN}"}).text
    internal = [line for line in text.splitlines() if 'code="internal"' in line and not line.endswith(" 0.0")]
    assert not internal, internal
    assert "Traceback" not in server.output, server.output[-3000:]


@pytest.mark.parametrize(("name", "frame", "field"), MALFORMED, ids=_malformed_ids())
def test_a_malformed_second_request_is_refused_naming_the_key_and_changes_nothing(
    server, grpc, named_episode, snapshot_content, name, frame, field
) -> None:
    ws, reply = _resume(server, named_episode, seed=10)
    before = _state(grpc, named_episode, snapshot_content)
    assert before[1] == str(reply["t2mem/step"] + 1)
    text = ws.error(frame)
    assert text.startswith(f"t2mem invalid_argument: {field}"), text
    assert _same(_state(grpc, named_episode, snapshot_content), before)
    _no_internal(server)


@pytest.mark.parametrize(("name", "frame", "field"), MALFORMED[::5], ids=[case[0] for case in MALFORMED[::5]])
def test_a_malformed_first_request_changes_no_waiting_episode(
    server, grpc, named_episode, snapshot_content, name, frame, field
) -> None:
    ws, _ = _resume(server, named_episode, seed=11)
    ws.close()
    before = _state(grpc, named_episode, snapshot_content)
    text = Ws(server).error(frame)
    assert text.startswith(f"t2mem invalid_argument: {field}"), text
    assert _same(_state(grpc, named_episode, snapshot_content), before)
    ws, reply = _resume(server, named_episode, seed=12)  # still waiting for its reconnect
    assert str(reply["t2mem/step"]) == before[1]
    ws.close()
    _no_internal(server)


def test_a_malformed_first_request_naming_a_waiting_episode_leaves_it_waiting(
    server, grpc, named_episode, snapshot_content
) -> None:
    ws, _ = _resume(server, named_episode, seed=13)
    ws.close()
    before = _state(grpc, named_episode, snapshot_content)
    bad = {**_libero(14), "episode_id": named_episode, "observation/state": np.zeros(9)}
    deadline = time.monotonic() + 10
    while True:
        text = Ws(server).error(bad)
        if "no other connection is driving" not in text or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert text.startswith("t2mem invalid_argument: observation/state"), text
    assert _same(_state(grpc, named_episode, snapshot_content), before)
    ws, reply = _resume(server, named_episode, seed=15)
    assert str(reply["t2mem/step"]) == before[1]
    ws.close()


@pytest.mark.parametrize("bad_id", [[1], np.array([1]), "e" * 300], ids=["list", "array", "300 characters"])
def test_a_refused_episode_id_keeps_the_named_episode(server, grpc, snapshot_content, bad_id) -> None:
    """Steps 0 and 1 of a named episode, one request with a bad episode_id: reconnecting by the
    name continues at step 2 with the memory of steps 0 and 1."""
    name = f"keep-{type(bad_id).__name__}"
    ws = Ws(server)
    ws.send({**_libero(20), "episode_id": name})
    ws.send(_libero(21))
    before = _state(grpc, name, snapshot_content)
    text = ws.error({**_libero(22), "episode_id": bad_id})
    assert text.startswith("t2mem invalid_argument: episode_id: expected a string of 1 to 256 characters")
    ws, reply = _resume(server, name, seed=23)
    assert reply["t2mem/step"] == 2
    after = _state(grpc, name, snapshot_content)
    assert after[1] == "3" and all(np.array_equal(after[0][k], before[0][k]) for k in before[0])
    ws.close()


@pytest.mark.parametrize(
    "controls",
    [{"reset": True}, {"episode_id": "another-episode"}, {"reset": True, "episode_id": "another-episode"}],
    ids=["reset", "switch", "reset and switch"],
)
def test_a_refused_observation_does_not_reset_or_switch_the_episode(
    server, grpc, snapshot_content, controls
) -> None:
    name = f"no-reset-{len(controls)}-{'reset' in controls}"
    ws = Ws(server)
    ws.send({**_libero(30), "episode_id": name})
    before = _state(grpc, name, snapshot_content)
    bad = {**_libero(31), "observation/state": np.zeros(9), **controls}
    assert ws.error(bad).startswith("t2mem invalid_argument: observation/state")
    assert _same(_state(grpc, name, snapshot_content), before)
    with pytest.raises(Exception) as gone:
        grpc.snapshot("another-episode")
    assert getattr(gone.value, "code", None) == "not_found"


# ---------------------------------------------------------------------------------------------
# Revocation (last: it changes the token file)


def test_a_revoked_token_stops_its_open_connection(server, token_file) -> None:
    ws = Ws(server, token=REVOKED)
    assert ws.send(_libero(40))["t2mem/step"] == 0
    token_file.write_text(f"{TOKEN}\n")
    reloads = server.output.count("reloaded")
    server.proc.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + 10
    while server.output.count("reloaded") == reloads:
        assert time.monotonic() < deadline, "no reload line"
        time.sleep(0.05)
    text = ws.error(_libero(41))
    assert text.startswith("t2mem unauthenticated: authorization: "), text
    with pytest.raises(InvalidStatus) as refused:
        Ws(server, token=REVOKED)
    assert refused.value.response.status_code == 401
    kept = Ws(server)  # the remaining token still works
    assert kept.send(_libero(42))["t2mem/step"] == 0
    kept.close()
