"""The openpi front-end of a real ``t2mem-serve`` process: openpi's protocol as ``openpi_client``
(unmodified, from PyPI) and a raw WebSocket see it, and the episode keys, checked against the
server's state through the gRPC Snapshot call."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")
TOKEN = "openpi-test-token-0123456789abcdef"
OPENPI_LINE = re.compile(r"openpi listening on ws://(\S+):(\d+)")


def _port(lines: list[str], timeout_s: float = 10.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in list(lines):
            if m := OPENPI_LINE.search(line):
                return int(m.group(2))
        time.sleep(0.05)
    raise AssertionError("no openpi line:\n" + "".join(lines))


@pytest.fixture(scope="module")
def libero_server(serve):
    """The test checkpoint (cameras front, wrist; state [5]) with the LIBERO preset."""
    server = serve("--openpi-port", "0", "--openpi-preset", "libero")
    return server, _port(server.lines)


@pytest.fixture(scope="module")
def token_server(checkpoint, tmp_path_factory):
    """A token server with the native preset, started here to read its --ready-file."""
    ready = tmp_path_factory.mktemp("openpi-ready") / "ready.json"
    cmd = [str(Path(sys.executable).with_name("t2mem-serve")), "--ckpt", str(checkpoint), "--threads", "1"]
    cmd += ["--grpc-port", "0", "--http-port", "0", "--openpi-port", "0", "--token", TOKEN]
    cmd += ["--ready-file", str(ready)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    deadline = time.monotonic() + 90
    while not ready.exists():
        assert proc.poll() is None and time.monotonic() < deadline, "".join(lines)
        time.sleep(0.05)
    info = json.loads(ready.read_text())
    yield proc, info, lines
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)


def _libero(seed: int, state_dim: int = 5, size: int = 48) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=state_dim),  # float64, as openpi clients send it
        "prompt": f"pick the cube {seed}",
    }


def _send(ws, frame: dict[str, Any]) -> dict[str, Any]:
    ws.send(msgpack_numpy.packb(frame))
    reply = ws.recv()
    assert isinstance(reply, bytes), reply
    return msgpack_numpy.unpackb(reply)


def _error(ws, frame: dict[str, Any] | bytes) -> tuple[str, int | None]:
    """(the text frame, the close code) of a request that fails."""
    ws.send(frame if isinstance(frame, bytes) else msgpack_numpy.packb(frame))
    text = ws.recv()
    assert isinstance(text, str), "expected the error's text frame"
    with pytest.raises(ConnectionClosed):
        ws.recv()
    return text, ws.close_code


def _state(grpc, episode_id: str, snapshot_state) -> dict[str, np.ndarray]:
    return snapshot_state(grpc.snapshot(episode_id)["data"])


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------------------------------------
# The protocol


def test_metadata_frame_on_connect_matches_the_servers_metadata(libero_server, connect) -> None:
    server, port = libero_server
    policy = WebsocketClientPolicy("127.0.0.1", port)
    meta = policy.get_server_metadata()
    grpc = connect(server, "grpc")
    reference = grpc.meta()
    assert meta["model_fingerprint"] == reference["model_fingerprint"]
    assert (meta["prediction_horizon"], meta["action_dim"]) == (64, reference["action_dim"])
    assert meta["t2mem/preset"] == "libero"
    assert meta["t2mem/cameras"] == {"front": "observation/image", "wrist": "observation/wrist_image"}
    assert [c["name"] for c in meta["cameras"]] == ["front", "wrist"]
    policy._ws.close()


def test_replies_carry_actions_timings_step_and_wrote(libero_server) -> None:
    _, port = libero_server
    with connect(f"ws://127.0.0.1:{port}") as ws:
        assert isinstance(ws.recv(), bytes)  # the metadata frame
        ws.send(msgpack_numpy.packb(_libero(0)))
        raw = ws.recv()
        wire = msgpack.unpackb(raw, raw=False, strict_map_key=False)
        assert wire["actions"][b"__ndarray__"] is True and wire["actions"][b"dtype"] == "<f4"
        first = msgpack_numpy.unpackb(raw)
        second = _send(ws, _libero(1))
    assert first["actions"].shape == (64, 5) and first["actions"].dtype == np.float32
    assert set(first["server_timing"]) == {"infer_ms"} and first["server_timing"]["infer_ms"] > 0
    assert set(second["server_timing"]) == {"infer_ms", "prev_total_ms"}
    assert second["server_timing"]["prev_total_ms"] >= first["server_timing"]["infer_ms"]
    assert (first["t2mem/step"], second["t2mem/step"]) == (0, 1)
    assert first["t2mem/wrote"] is True and second["t2mem/wrote"] is True


def test_openpi_array_forms_are_accepted(libero_server) -> None:
    """Channel-first float images, a float64 state, a numpy scalar seed: all as openpi sends them."""
    _, port = libero_server
    obs = _libero(2)
    chw = obs["observation/image"].transpose(2, 0, 1) / 255.0  # [3,H,W] float64 in [0, 1]
    with connect(f"ws://127.0.0.1:{port}") as ws:
        ws.recv()
        a = _send(ws, {**obs, "t2mem/noise_seed": np.uint64(5), "t2mem/write": False})
        b = _send(ws, {**obs, "observation/image": chw, "t2mem/noise_seed": 5, "t2mem/write": False})
    np.testing.assert_array_equal(a["actions"], b["actions"])  # the same observation, the same seed


def test_dtype_refusal_is_an_error_frame_then_close_1011(libero_server) -> None:
    _, port = libero_server
    bad = {**_libero(3)}
    bad["observation/state"] = {b"__ndarray__": True, b"data": b"\0" * 40, b"dtype": "<c8", b"shape": [5]}
    with connect(f"ws://127.0.0.1:{port}") as ws:
        ws.recv()
        text, code = _error(ws, msgpack_numpy.packb(bad))
    assert text.startswith("t2mem invalid_argument: observation/state: expected a bool, integer or floating")
    assert code == 1011


def test_openpi_client_raises_the_typed_message(libero_server) -> None:
    _, port = libero_server
    policy = WebsocketClientPolicy("127.0.0.1", port)
    with pytest.raises(RuntimeError) as info:
        policy.infer(_libero(4, state_dim=8))
    message = str(info.value)
    assert "t2mem invalid_argument: observation/state: expected 5 values for openpi preset libero" in message
    assert "checkpoint 'tiny': 2 cameras [front, wrist] at 64x64, state [5]" in message


def test_table_validation_errors_name_the_preset_mapping(libero_server) -> None:
    _, port = libero_server
    obs = _libero(5)
    obs["observation/state"] = np.array([0, 0, np.nan, 0, 0])
    with connect(f"ws://127.0.0.1:{port}") as ws:
        ws.recv()
        text, code = _error(ws, obs)
    assert text.startswith("t2mem invalid_argument: observation.state: expected finite values, got nan")
    assert "(openpi preset libero: observation/image -> front" in text and code == 1011


def test_healthz_answers_on_the_openpi_port(libero_server, token_server) -> None:
    _, port = libero_server
    r = httpx.get(f"http://127.0.0.1:{port}/healthz")
    assert (r.status_code, r.text) == (200, "OK\n")
    _, info, _ = token_server
    r = httpx.get(f"http://127.0.0.1:{info['openpi']['port']}/healthz")  # no token needed
    assert (r.status_code, r.text) == (200, "OK\n")


# ---------------------------------------------------------------------------------------------
# Episodes (the gRPC Snapshot call reads the server's state)


def test_observe_frames_write_and_write_false_does_not(libero_server, connect, snapshot_state) -> None:
    server, port = libero_server
    grpc = connect(server, "grpc")
    with connect_ws(port) as ws:
        r = _send(ws, {**_libero(10), "episode_id": "ep-observe", "t2mem/observe": True})
        assert "actions" not in r and (r["t2mem/step"], r["t2mem/wrote"]) == (0, True)
        after_observe = _state(grpc, "ep-observe", snapshot_state)
        r = _send(ws, {**_libero(11), "t2mem/write": False})
        assert (r["t2mem/step"], r["t2mem/wrote"]) == (1, False)
        assert _same(_state(grpc, "ep-observe", snapshot_state), after_observe)
        r = _send(ws, _libero(12))  # default: written after the reply
        assert (r["t2mem/step"], r["t2mem/wrote"]) == (2, True)
        time.sleep(0.2)
        assert not _same(_state(grpc, "ep-observe", snapshot_state), after_observe)
        r = _send(ws, {**_libero(13), "reset": True, "t2mem/observe": True, "t2mem/disable_writes": True})
        assert (r["t2mem/step"], r["t2mem/wrote"]) == (0, False)
    grpc.reset("ep-fresh")
    assert _same(_state(grpc, "ep-observe", snapshot_state), _state(grpc, "ep-fresh", snapshot_state))
    grpc.end("ep-fresh")


def test_reconnect_with_the_episode_id_continues_the_episode(libero_server, connect, snapshot_state) -> None:
    server, port = libero_server
    grpc = connect(server, "grpc")
    with connect_ws(port) as ws:
        _send(ws, {**_libero(20), "episode_id": "ep-resume", "t2mem/observe": True})
        _send(ws, {**_libero(21), "t2mem/observe": True})
    before = _state(grpc, "ep-resume", snapshot_state)
    assert grpc.snapshot("ep-resume")["next_step"] == 2
    with connect_ws(port) as ws:
        r = _send(ws, {**_libero(22), "episode_id": "ep-resume", "t2mem/write": False})
        assert r["t2mem/step"] == 2  # the same episode: its step count goes on
        assert _same(_state(grpc, "ep-resume", snapshot_state), before)  # and its memory is kept
        r = _send(ws, {**_libero(23), "episode_id": "ep-other", "t2mem/observe": True})
        assert r["t2mem/step"] == 0  # a new episode_id: a new episode; the old one is ended
    with pytest.raises(Exception, match="not_found|NOT_FOUND"):
        grpc.snapshot("ep-resume")


def test_an_unnamed_episode_is_ended_when_its_connection_closes(libero_server, http_metrics) -> None:
    _, port = libero_server
    base = http_metrics(libero_server[0], 'frontend="openpi",call="end",code="ok"')
    with connect_ws(port) as ws:
        _send(ws, {**_libero(30), "t2mem/observe": True})
    deadline = time.monotonic() + 10
    while http_metrics(libero_server[0], 'frontend="openpi",call="end",code="ok"') != base + 1:
        assert time.monotonic() < deadline, "no End after the connection closed"
        time.sleep(0.05)


def test_disable_writes_later_in_an_episode_is_refused(libero_server) -> None:
    _, port = libero_server
    with connect_ws(port) as ws:
        _send(ws, {**_libero(40), "t2mem/observe": True})
        text, code = _error(ws, {**_libero(41), "t2mem/disable_writes": True})
    assert text.startswith("t2mem invalid_argument: t2mem/disable_writes: expected only with reset: true")
    assert code == 1011


# ---------------------------------------------------------------------------------------------
# Tokens, the ready file, the drain (the token server; the drain last)


def test_ready_file_lists_the_openpi_port(token_server) -> None:
    _, info, lines = token_server
    assert info["openpi"]["preset"] == "native" and info["openpi"]["tls"] is False
    assert f"openpi listening on ws://127.0.0.1:{info['openpi']['port']}" in "".join(lines)


def test_api_key_is_accepted_and_a_missing_or_wrong_one_refused(token_server, make_obs) -> None:
    _, info, _ = token_server
    port = info["openpi"]["port"]
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    reply = policy.infer({**make_obs(0), "t2mem/noise_seed": 1})  # the native preset: t2mem's dict
    assert reply["actions"].shape[0] == policy.get_server_metadata()["prediction_horizon"]
    policy._ws.close()
    with connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
        assert isinstance(ws.recv(), bytes)
    for kwargs in ({}, {"api_key": "wrong-token-0123456789"}):
        with pytest.raises(InvalidStatus) as refused:
            WebsocketClientPolicy("127.0.0.1", port, **kwargs)
        assert refused.value.response.status_code == 401
        assert b"t2mem unauthenticated" in refused.value.response.body
    metrics = httpx.get(
        f"http://127.0.0.1:{info['http']['port']}/metrics", headers={"authorization": f"Bearer {TOKEN}"}
    ).text
    for reason in ("missing", "wrong_token"):
        assert f't2mem_auth_failures_total{{frontend="openpi",reason="{reason}"}} 1.0' in metrics
    assert 't2mem_requests_total{call="act",code="ok",frontend="openpi"} 1.0' in metrics


def test_drain_closes_idle_connections_going_away_and_exits_0(token_server) -> None:
    proc, info, lines = token_server
    port = info["openpi"]["port"]
    with connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": f"Api-Key {TOKEN}"}) as ws:
        ws.recv()
        proc.send_signal(signal.SIGTERM)
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=30)
        assert ws.close_code == 1001
    assert proc.wait(30) == 0
    assert "t2mem-serve: stopped" in "".join(lines)


# ---------------------------------------------------------------------------------------------
# Helpers as fixtures


def connect_ws(port: int):
    """A raw connection past its metadata frame."""

    class _Conn:
        def __enter__(self):
            self.ws = connect(f"ws://127.0.0.1:{port}").__enter__()
            assert isinstance(self.ws.recv(), bytes)
            return self.ws

        def __exit__(self, *exc):
            return self.ws.__exit__(*exc)

    return _Conn()


@pytest.fixture(scope="module")
def http_metrics(metric_value):
    def value(server, labels: str) -> float:
        text = httpx.get(f"{server.http_url}/metrics").text
        order = dict(re.findall(r'(\w+)="([^"]*)"', labels))
        sample = "t2mem_requests_total{" + ",".join(f'{k}="{order[k]}"' for k in sorted(order)) + "}"
        return metric_value(text, sample)

    return value
