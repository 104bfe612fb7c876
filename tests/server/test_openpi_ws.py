"""The openpi front-end of a real ``t2mem-serve`` process (``checkpoints/tiny-videounmask``, the LIBERO
preset, a token): openpi's protocol as ``openpi_client`` (unmodified, from PyPI) and a raw
WebSocket see it, the episode keys checked against the server's state through the gRPC Snapshot
call, and VideoUnmask episodes through openpi's client side by side with t2mem's SDK.

The openpi episode loop is a LIBERO-style robot loop: ``WebsocketClientPolicy`` +
``ActionChunkBroker`` (``action_horizon`` = the server's execution horizon), the observation
under LIBERO's keys. What it adds through t2mem's optional request keys: the demonstration prefix
as ``t2mem/observe`` frames at the write stride (the first with ``reset`` and an
``episode_id``), the midpoint write of each chunk as one more ``t2mem/observe`` frame, and
``t2mem/noise_seed`` = seed + step (the SDK's rule). The server then sees the SDK's calls.
``python tests/server/test_openpi_ws.py N`` runs the larger comparison (N seeds, plus the plain
loop without midpoint writes and seeds) and prints the success counts.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect as ws_connect

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

from t2mem_client.rollout import run_episode  # noqa: E402
from t2mem_client.schedule import demo_frames  # noqa: E402
from t2mem_client.sdk import T2MemClient  # noqa: E402
from t2mem_evaluation.runner import noise_seed  # noqa: E402

pytestmark = pytest.mark.filterwarnings(
    "ignore:connect\\(\\) must be used:DeprecationWarning"
)  # openpi_client's
# The VideoUnmask-only checkpoint: its memory reliably succeeds on VideoUnmask easy, so the two
# loops' outcomes are compared on successes as well as failures.
VIDEOUNMASK_CKPT = Path(__file__).resolve().parents[2] / "checkpoints" / "tiny-videounmask"
TOKEN = "openpi-test-token-0123456789abcdef"
AUTH = {"Authorization": f"Api-Key {TOKEN}"}
FIRST_SEED = 100_000  # held-out VideoUnmask seeds (training used 0..119)


@dataclass
class Served:
    """A t2mem-serve process and what its --ready-file said."""

    proc: subprocess.Popen
    info: dict[str, Any]
    lines: list[str] = field(default_factory=list)

    @property
    def port(self) -> int:
        return self.info["openpi"]["port"]

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.info['grpc']['port']}"

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.info['http']['port']}"

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(30)


def start_server(ready: Path, args: list[str]) -> Served:
    """``t2mem-serve`` of the VideoUnmask-only checkpoint with an openpi port (LIBERO preset) and
    ``args``."""
    cmd = [str(Path(sys.executable).with_name("t2mem-serve")), "--ckpt", str(VIDEOUNMASK_CKPT)]
    cmd += ["--threads", "1"]
    cmd += ["--grpc-port", "0", "--http-port", "0", "--openpi-port", "0", "--openpi-preset", "libero"]
    cmd += ["--ready-file", str(ready), *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    served = Served(proc, {})
    threading.Thread(target=lambda: served.lines.extend(proc.stdout), daemon=True).start()
    deadline = time.monotonic() + 90
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("t2mem-serve did not become ready:\n" + "".join(served.lines))
        time.sleep(0.05)
    served.info = json.loads(ready.read_text())
    return served


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[Served]:
    served = start_server(tmp_path_factory.mktemp("openpi") / "ready.json", ["--token", TOKEN])
    yield served
    served.stop()


def connect_ws(port: int):
    """A raw connection with the token (``with connect_ws(port) as ws``), past its metadata frame."""

    class _Conn:
        def __enter__(self):
            self.ws = ws_connect(f"ws://127.0.0.1:{port}", additional_headers=AUTH).__enter__()
            assert isinstance(self.ws.recv(), bytes)
            return self.ws

        def __exit__(self, *exc):
            return self.ws.__exit__(*exc)

    return _Conn()


def metric(served: Served, sample: str) -> float:
    """One sample of the server's /metrics (0 if absent)."""
    text = httpx.get(f"{served.http_url}/metrics", headers={"authorization": f"Bearer {TOKEN}"}).text
    for line in text.splitlines():
        if line.startswith(sample + " "):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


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


def test_metadata_frame_on_connect_matches_the_servers_metadata(server, connect) -> None:
    policy = WebsocketClientPolicy("127.0.0.1", server.port, api_key=TOKEN)
    meta = policy.get_server_metadata()
    reference = connect(server, "grpc", token=TOKEN).meta()
    assert meta["model_fingerprint"] == reference["model_fingerprint"]
    assert (meta["prediction_horizon"], meta["action_dim"]) == (64, reference["action_dim"])
    assert meta["t2mem/preset"] == "libero"
    assert meta["t2mem/cameras"] == {"front": "observation/image", "wrist": "observation/wrist_image"}
    assert [c["name"] for c in meta["cameras"]] == ["front", "wrist"]
    policy._ws.close()


def test_replies_carry_actions_timings_step_and_wrote(server) -> None:
    with connect_ws(server.port) as ws:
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


def test_openpi_array_forms_are_accepted(server) -> None:
    """Channel-first float images, a float64 state, a numpy scalar seed: all as openpi sends them."""
    obs = _libero(2)
    chw = obs["observation/image"].transpose(2, 0, 1) / 255.0  # [3,H,W] float64 in [0, 1]
    with connect_ws(server.port) as ws:
        a = _send(ws, {**obs, "t2mem/noise_seed": np.uint64(5), "t2mem/write": False})
        b = _send(ws, {**obs, "observation/image": chw, "t2mem/noise_seed": 5, "t2mem/write": False})
    np.testing.assert_array_equal(a["actions"], b["actions"])  # the same observation, the same seed


def test_dtype_refusal_is_an_error_frame_then_close_1011(server) -> None:
    bad = {**_libero(3)}
    bad["observation/state"] = {b"__ndarray__": True, b"data": b"\0" * 40, b"dtype": "<c8", b"shape": [5]}
    sample = 't2mem_requests_total{call="act",code="invalid_argument",frontend="openpi"}'
    refused = metric(server, sample)
    with connect_ws(server.port) as ws:
        text, code = _error(ws, msgpack_numpy.packb(bad))
    assert text.startswith("t2mem invalid_argument: observation/state: expected a bool, integer or floating")
    assert code == 1011
    assert metric(server, sample) == refused + 1  # refused before the table, counted as the table does


def test_openpi_client_raises_the_typed_message(server) -> None:
    policy = WebsocketClientPolicy("127.0.0.1", server.port, api_key=TOKEN)
    with pytest.raises(RuntimeError) as info:
        policy.infer(_libero(4, state_dim=8))
    message = str(info.value)
    assert "t2mem invalid_argument: observation/state: expected 5 values for openpi preset libero" in message
    assert "checkpoint 'tiny': 2 cameras [front, wrist] at 64x64, state [5]" in message


def test_table_validation_errors_name_the_preset_mapping(server) -> None:
    obs = _libero(5)
    obs["observation/state"] = np.array([0, 0, np.nan, 0, 0])
    with connect_ws(server.port) as ws:
        text, code = _error(ws, obs)
    assert text.startswith("t2mem invalid_argument: observation.state: expected finite values, got nan")
    assert "(openpi preset libero: observation/image -> front" in text and code == 1011


def test_healthz_answers_without_a_token(server) -> None:
    r = httpx.get(f"http://127.0.0.1:{server.port}/healthz")
    assert (r.status_code, r.text) == (200, "OK\n")


def test_ready_file_lists_the_openpi_port(server) -> None:
    assert server.info["openpi"] == {
        "host": "127.0.0.1",
        "port": server.port,
        "preset": "libero",
        "tls": False,
    }
    assert f"openpi listening on ws://127.0.0.1:{server.port}" in "".join(server.lines)


def test_api_key_or_bearer_is_accepted_and_a_missing_or_wrong_one_refused(server) -> None:
    acts = metric(server, 't2mem_requests_total{call="act",code="ok",frontend="openpi"}')
    policy = WebsocketClientPolicy("127.0.0.1", server.port, api_key=TOKEN)
    assert policy.infer(_libero(6))["actions"].shape == (64, 5)
    policy._ws.close()
    assert metric(server, 't2mem_requests_total{call="act",code="ok",frontend="openpi"}') == acts + 1
    bearer = {"Authorization": f"Bearer {TOKEN}"}
    with ws_connect(f"ws://127.0.0.1:{server.port}", additional_headers=bearer) as ws:
        assert isinstance(ws.recv(), bytes)
    for kwargs, reason in (({}, "missing"), ({"api_key": "wrong-token-0123456789"}, "wrong_token")):
        before = metric(server, f't2mem_auth_failures_total{{frontend="openpi",reason="{reason}"}}')
        with pytest.raises(InvalidStatus) as refused:
            WebsocketClientPolicy("127.0.0.1", server.port, **kwargs)
        assert refused.value.response.status_code == 401
        assert refused.value.response.body.startswith(b"t2mem unauthenticated: authorization: expected")
        after = metric(server, f't2mem_auth_failures_total{{frontend="openpi",reason="{reason}"}}')
        assert after == before + 1


# ---------------------------------------------------------------------------------------------
# Episodes (the gRPC Snapshot call reads the server's state)


def test_observe_frames_write_and_write_false_does_not(server, connect, snapshot_state) -> None:
    grpc = connect(server, "grpc", token=TOKEN)
    with connect_ws(server.port) as ws:
        r = _send(ws, {**_libero(10), "episode_id": "ep-observe", "t2mem/observe": True})
        assert "actions" not in r and (r["t2mem/step"], r["t2mem/wrote"]) == (0, True)
        after_observe = _state(grpc, "ep-observe", snapshot_state)
        r = _send(ws, {**_libero(11), "t2mem/write": False})
        assert (r["t2mem/step"], r["t2mem/wrote"]) == (1, False)
        assert _same(_state(grpc, "ep-observe", snapshot_state), after_observe)
        r = _send(ws, _libero(12))  # default: written after the reply (the Snapshot waits for it)
        assert (r["t2mem/step"], r["t2mem/wrote"]) == (2, True)
        assert not _same(_state(grpc, "ep-observe", snapshot_state), after_observe)
        r = _send(ws, {**_libero(13), "reset": True, "t2mem/observe": True, "t2mem/disable_writes": True})
        assert (r["t2mem/step"], r["t2mem/wrote"]) == (0, False)
        grpc.reset("ep-fresh")
        assert _same(_state(grpc, "ep-observe", snapshot_state), _state(grpc, "ep-fresh", snapshot_state))
        grpc.end("ep-fresh")


def test_reconnect_with_the_episode_id_continues_the_episode(
    server, connect, snapshot_state, call_error
) -> None:
    grpc = connect(server, "grpc", token=TOKEN)
    with connect_ws(server.port) as ws:
        _send(ws, {**_libero(20), "episode_id": "ep-resume", "t2mem/observe": True})
        _send(ws, {**_libero(21), "t2mem/observe": True})
    before = _state(grpc, "ep-resume", snapshot_state)
    assert grpc.snapshot("ep-resume")["next_step"] == 2
    with connect_ws(server.port) as ws:
        r = _send(ws, {**_libero(22), "episode_id": "ep-resume", "t2mem/write": False})
        assert r["t2mem/step"] == 2  # the same episode: its step count goes on
        assert _same(_state(grpc, "ep-resume", snapshot_state), before)  # and its memory is kept
        with connect_ws(server.port) as other:  # a second connection may not drive it meanwhile
            text, code = _error(other, {**_libero(24), "episode_id": "ep-resume"})
        assert text.startswith("t2mem invalid_argument: episode_id: expected an episode no other connection")
        r = _send(ws, {**_libero(23), "episode_id": "ep-other", "t2mem/observe": True})
        assert r["t2mem/step"] == 0  # a new episode_id: a new episode; the old one is ended
    with pytest.raises(call_error) as gone:
        grpc.snapshot("ep-resume")
    assert gone.value.code == "not_found"


def test_an_unnamed_episode_is_ended_when_its_connection_closes(server) -> None:
    sample = 't2mem_requests_total{call="end",code="ok",frontend="openpi"}'
    base = metric(server, sample)
    with connect_ws(server.port) as ws:
        _send(ws, {**_libero(30), "t2mem/observe": True})
    deadline = time.monotonic() + 10
    while metric(server, sample) != base + 1:
        assert time.monotonic() < deadline, "no End after the connection closed"
        time.sleep(0.05)


def test_disable_writes_later_in_an_episode_is_refused(server) -> None:
    with connect_ws(server.port) as ws:
        _send(ws, {**_libero(40), "t2mem/observe": True})
        text, code = _error(ws, {**_libero(41), "t2mem/disable_writes": True})
    assert text.startswith("t2mem invalid_argument: t2mem/disable_writes: expected only with reset: true")
    assert code == 1011


# ---------------------------------------------------------------------------------------------
# VideoUnmask episodes: openpi's client beside the SDK


@dataclass(frozen=True)
class Episode:
    seed: int
    success: bool
    steps: int
    first_chunk: np.ndarray  # the first Act's actions [prediction_horizon, action_dim]


def libero(obs: Mapping[str, Any]) -> dict[str, Any]:
    """A VideoUnmask observation under LIBERO's keys (front -> image, wrist -> wrist_image)."""
    return {
        "observation/image": obs["images"]["front"],
        "observation/wrist_image": obs["images"]["wrist"],
        "observation/state": np.asarray(obs["state"], dtype=np.float64),  # as LIBERO's loop sends it
        "prompt": obs["prompt"],
    }


class RecordingPolicy:
    """``WebsocketClientPolicy.infer`` keeping the first actions it saw (the broker's inner policy)."""

    def __init__(self, policy: WebsocketClientPolicy) -> None:
        self.policy = policy
        self.first_chunk: np.ndarray | None = None

    def infer(self, obs: dict) -> dict:
        reply = self.policy.infer(obs)
        if self.first_chunk is None and "actions" in reply:
            self.first_chunk = np.array(reply["actions"])
        return reply

    def reset(self) -> None:
        self.policy.reset()


def openpi_episode(
    env: Any,
    policy: WebsocketClientPolicy,
    seed: int,
    sample_seed: int | None,
    meta: Mapping[str, Any],
    *,
    midpoint_writes: bool = True,
) -> Episode:
    """One episode through openpi's client: prefix as observe frames, then the broker's loop."""
    obs, info = env.reset(seed=seed, difficulty="easy")
    stride, execution = meta["write_stride"], meta["execution_horizon"]
    start = {"reset": True, "episode_id": f"openpi-test-{seed}-{sample_seed}"}
    for i in demo_frames(len(info["demo"]), stride):
        frame = {**info["demo"][i], "prompt": obs["prompt"]}
        policy.infer({**libero(frame), "t2mem/observe": True, **start})
        start = {}
    recorder = RecordingPolicy(policy)
    broker = ActionChunkBroker(recorder, action_horizon=execution)
    steps = 0
    while True:
        request = libero(obs)
        if sample_seed is not None:
            request["t2mem/noise_seed"] = sample_seed + steps
        if midpoint_writes and steps % execution != 0 and steps % stride == 0:
            policy.infer({**libero(obs), "t2mem/observe": True})
        action = broker.infer(request)["actions"]
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            assert recorder.first_chunk is not None
            return Episode(seed, bool(info["success"]), steps, recorder.first_chunk)


def sdk_episode(env: Any, client: T2MemClient, seed: int, sample_seed: int) -> Episode:
    first: list[np.ndarray] = []
    act = client.act

    def recording_act(obs: Mapping[str, Any]) -> np.ndarray:
        action = act(obs)
        if not first:
            first.append(np.array(client._chunk.actions))  # the chunk the first act executes
        return action

    client.act = recording_act  # type: ignore[method-assign]
    try:
        r = run_episode(env, client, seed, "easy", noise_seed=sample_seed)
    finally:
        del client.act
    return Episode(seed, r.success, r.steps, first[0])


def compare(
    served: Served, seeds: list[int], make_env: Callable[[], Any], plain: bool
) -> dict[str, list[Episode]]:
    """Each seed through the SDK (gRPC) and through openpi's client (and the plain loop if ``plain``)."""
    env = make_env()
    out: dict[str, list[Episode]] = {"sdk": [], "openpi": [], "openpi-plain": []}
    try:
        with T2MemClient(served.grpc_target, "grpc", token=TOKEN) as client:
            for seed in seeds:
                out["sdk"].append(sdk_episode(env, client, seed, noise_seed(seed, 0)))
        policy = WebsocketClientPolicy("127.0.0.1", served.port, api_key=TOKEN)
        meta = policy.get_server_metadata()
        for seed in seeds:
            out["openpi"].append(openpi_episode(env, policy, seed, noise_seed(seed, 0), meta))
            if plain:
                out["openpi-plain"].append(
                    openpi_episode(env, policy, seed, None, meta, midpoint_writes=False)
                )
        policy._ws.close()
    finally:
        env.close()
    return out


def _make_env() -> Any:
    from t2mem_client.tasks import make

    return make("VideoUnmask", image_size=64)


def test_openpi_client_succeeds_as_often_as_the_sdk(server) -> None:
    runs = compare(server, list(range(FIRST_SEED, FIRST_SEED + 3)), _make_env, plain=False)
    sdk, openpi = runs["sdk"], runs["openpi"]
    # The same calls (steps, writes, seeds, observations) reach the same engine: the first chunk of
    # every episode is the SDK's, and so is every outcome.
    for a, b in zip(sdk, openpi):
        np.testing.assert_allclose(b.first_chunk, a.first_chunk, rtol=0, atol=1e-5)
    assert [(e.success, e.steps) for e in openpi] == [(e.success, e.steps) for e in sdk]
    assert sum(e.success for e in sdk) >= 2  # the checkpoint's memory works (148/150 in its README)


@pytest.mark.slow
def test_a_checkpoint_with_more_cameras_than_the_preset_is_refused_at_start(tmp_path) -> None:
    from t2mem.checkpoint import save
    from t2mem.testing import tiny_policy

    ckpt = tmp_path / "four-cameras"
    save(tiny_policy(0, cameras=("a", "b", "c", "d")), ckpt)
    cmd = [str(Path(sys.executable).with_name("t2mem-serve")), "--ckpt", str(ckpt), "--threads", "1"]
    cmd += ["--grpc-port", "0", "--http-port", "0", "--openpi-port", "0", "--openpi-preset", "droid"]
    cmd += ["--fused-write", "off"]  # no start-up measurement: the refusal comes after it
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "--openpi-preset droid: has 3 camera slots" in done.stderr
    assert "checkpoint 'tiny': 4 cameras [a, b, c, d] at 64x64, state [5]" in done.stderr
    assert "listening" not in done.stdout  # refused before any port was bound


# ---------------------------------------------------------------------------------------------
# The drain (last: it stops the server)


def test_drain_closes_idle_connections_going_away_and_exits_0(server) -> None:
    with connect_ws(server.port) as ws:
        server.proc.send_signal(signal.SIGTERM)
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=30)
        assert ws.close_code == 1001
    assert server.proc.wait(30) == 0
    assert "t2mem-serve: stopped" in "".join(server.lines)


if __name__ == "__main__":
    import tempfile

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    with tempfile.TemporaryDirectory() as tmp:
        served = start_server(Path(tmp) / "ready.json", ["--token", TOKEN])
        try:
            started = time.perf_counter()
            result = compare(served, list(range(FIRST_SEED, FIRST_SEED + n)), _make_env, plain=True)
            wall = time.perf_counter() - started
        finally:
            served.stop()
    for name, episodes in result.items():
        print(f"{name:13s} {sum(e.success for e in episodes)}/{len(episodes)} succeeded")
    same = sum(a.success == b.success and a.steps == b.steps for a, b in zip(result["sdk"], result["openpi"]))
    print(f"sdk vs openpi: {same}/{n} episodes with the same outcome and length; {wall:.0f} s")
