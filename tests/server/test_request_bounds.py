"""What one request may cost a real ``t2mem-serve`` (gRPC, HTTP and the openpi port, a 32 MiB
in-flight byte budget): openpi frames count against the byte budget and the server reads at most
one frame ahead per connection, so a flood of large frames grows the server's memory by about what
the same bytes over HTTP do; and no request within the size limit, however it is built, keeps the
server from answering its health checks and other episodes' calls meanwhile.

The responsiveness bound (2 s) is generous on purpose: it holds on a loaded 2-core machine and
says that the server stays responsive, not how fast it is. Each test prints what it measured.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from openpi_client import msgpack_numpy
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect as ws_connect

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_protos import wire

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")

MIB = 1 << 20
BUDGET_MB = 32
RESPONSIVE_S = 2.0  # health and other episodes' calls answer within this while a request is decoded
LIMIT = 16 * MIB  # the default request size limit


@pytest.fixture(scope="module")
def server(serve):
    server = serve("--openpi-port", "0", "--openpi-preset", "libero", "--max-inflight-mb", str(BUDGET_MB))
    yield server
    server.terminate()


def _status(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    raise AssertionError(key)


def _libero(seed: int, size: int = 48) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (48, 48, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=5),
        "prompt": "pick the cube",
    }


# ---------------------------------------------------------------------------------------------
# The byte budget covers openpi frames (first: it measures the server's peak memory)

CONNECTIONS = 8
FRAMES = 16
FRAME_SIDE = 1950  # an [1950,1950,3] uint8 image: 10.9 MiB frames


def _flood(send_all: Callable[[int], None]) -> float:
    """``send_all(i)`` on ``CONNECTIONS`` threads at once; the seconds until all are done."""
    threads = [threading.Thread(target=send_all, args=(i,)) for i in range(CONNECTIONS)]
    started = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
        assert not t.is_alive()
    return time.perf_counter() - started


def test_a_flood_of_large_http_requests_for_comparison(server) -> None:
    body = wire.packb(
        {
            "episode_id": "flood",
            "step": 0,
            "observation": {
                "images": {
                    "front": np.zeros((FRAME_SIDE, FRAME_SIDE, 3), np.uint8),
                    "wrist": np.zeros((48, 48, 3), np.uint8),
                },
                "state": np.zeros(5, np.float32),
                "prompt": "pick",
            },
        }
    )
    peak_before = _status(server.proc.pid, "VmHWM")
    codes: list[int] = []

    def send_all(i: int) -> None:
        with httpx.Client(base_url=server.http_url, timeout=120) as http:
            for _ in range(FRAMES):
                r = http.post("/v1/act", content=body, headers={"content-type": "application/msgpack"})
                codes.append(r.status_code)

    seconds = _flood(send_all)
    growth = _status(server.proc.pid, "VmHWM") - peak_before
    counts = {k: codes.count(k) for k in sorted(set(codes))}
    print(f"http: the same flood: peak RSS +{growth / MIB:.0f} MiB in {seconds:.1f} s; statuses {counts}")
    assert set(counts) <= {404, 503}  # no such episode, or overloaded


def test_openpi_frames_count_against_the_byte_budget(server) -> None:
    port = server.info["openpi"]["port"]
    frame = msgpack_numpy.packb(_libero(0, size=FRAME_SIDE))
    assert 10 * MIB < len(frame) < 12 * MIB
    # One connection's frames answered one by one first: the peak of answering one such frame
    # (decoding, the model's preprocessing of a 1950x1950 image), which the flood then exceeds
    # only by what it holds at once.
    peak_start = _status(server.proc.pid, "VmHWM")
    with ws_connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=60) as ws:
        ws.recv(timeout=60)
        for _ in range(3):
            ws.send(frame)
            assert isinstance(ws.recv(timeout=120), bytes)
    peak_before = _status(server.proc.pid, "VmHWM")
    outcomes: list[str] = []

    def send_frames(ws) -> None:
        with contextlib.suppress(ConnectionClosed):
            for _ in range(FRAMES):
                ws.send(frame)

    def send_all(i: int) -> None:
        """Sends every frame on a thread of its own while this one reads the answers (an error
        frame, then the close, may come while frames are still being sent)."""
        with ws_connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=60) as ws:
            ws.recv(timeout=60)  # metadata
            sender = threading.Thread(target=send_frames, args=(ws,), daemon=True)
            sender.start()
            try:
                for _ in range(FRAMES):
                    reply = ws.recv(timeout=120)
                    outcomes.append("reply" if isinstance(reply, bytes) else reply.split(":")[0])
                    if not isinstance(reply, bytes):
                        break
            except ConnectionClosed:
                pass
            except TimeoutError:
                outcomes.append("timeout")
            sender.join(120)

    seconds = _flood(send_all)
    growth = _status(server.proc.pid, "VmHWM") - peak_before
    counts = {k: outcomes.count(k) for k in sorted(set(outcomes))}
    print(
        f"openpi: one frame at a time: peak RSS +{(peak_before - peak_start) / MIB:.0f} MiB; "
        f"{CONNECTIONS} connections x {FRAMES} frames of {len(frame) / MIB:.1f} MiB, budget "
        f"{BUDGET_MB} MiB: peak RSS +{growth / MIB:.0f} MiB more in {seconds:.1f} s; outcomes {counts}"
    )
    assert "timeout" not in counts
    assert counts.get("t2mem overloaded", 0) >= 1  # the budget refused what did not fit
    # Every connection holds at most the frame it reads plus the one it is answered for; the
    # budget bounds the frames being answered. Before the budget covered openpi frames, a
    # connection read up to 16 frames ahead: +818 MiB.
    assert growth < CONNECTIONS * 3 * len(frame) + 4 * BUDGET_MB * MIB


# ---------------------------------------------------------------------------------------------
# Responsiveness while one request is decoded


class Probes:
    """Polls, each on a thread of its own, the HTTP ``/healthz``, gRPC health, the openpi port's
    ``/healthz`` and an Act of another episode, and keeps each answer's latency."""

    def __init__(self, server) -> None:
        self.server = server
        self.latencies: dict[str, list[float]] = {}
        self.failures: list[str] = []
        self.stop = threading.Event()
        self.channel = grpc.insecure_channel(server.grpc_target)
        health = health_pb2_grpc.HealthStub(self.channel)
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self.http = httpx.Client(timeout=300)
        self.obs = {
            "images": {c: np.zeros((48, 48, 3), np.uint8) for c in ("front", "wrist")},
            "state": np.zeros(5, np.float32),
            "prompt": "pick",
        }
        self.stub.Reset(pb.ResetRequest(episode_id="bystander"), timeout=60)
        self.step = 0
        openpi = f"http://127.0.0.1:{server.info['openpi']['port']}/healthz"
        probes: dict[str, Callable[[], object]] = {
            "http": lambda: self.http.get(f"{server.http_url}/healthz").raise_for_status(),
            "grpc": lambda: health.Check(health_pb2.HealthCheckRequest(), timeout=300),
            "openpi": lambda: self.http.get(openpi).raise_for_status(),
            "act": self._act,
        }
        self.threads = [
            threading.Thread(target=self._poll, args=(name, probe), daemon=True)
            for name, probe in probes.items()
        ]

    def _poll(self, name: str, probe: Callable[[], object]) -> None:
        times = self.latencies.setdefault(name, [])
        while not self.stop.is_set():
            started = time.perf_counter()
            try:
                probe()
            except Exception as err:  # noqa: BLE001 - reported by the test
                self.failures.append(f"{name}: {err!r}"[:300])
            times.append(time.perf_counter() - started)
            time.sleep(0.02)

    def _act(self) -> None:
        req = pb.ActRequest(episode_id="bystander", step=self.step, noise_seed=1)
        wire.observation_to_proto(self.obs, req.observation)
        self.stub.Act(req, timeout=300)
        self.step += 1

    def __enter__(self) -> Probes:
        for t in self.threads:
            t.start()
        time.sleep(0.2)
        return self

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.2)  # a probe after the request too
        self.stop.set()
        for t in self.threads:
            t.join(600)
        self.channel.close()
        self.http.close()

    def worst(self) -> dict[str, float]:
        return {k: max(v) for k, v in self.latencies.items() if v}


def _nils() -> bytes:
    """A msgpack list of ~16.7 M nils: 16 MiB."""
    n = LIMIT - 16
    return b"\xdd" + n.to_bytes(4, "big") + b"\xc0" * n


def _empty_maps() -> bytes:
    """16 MiB of msgpack lists of 64 empty maps (each map a Python dict once decoded: ~1 GiB)."""
    inner = b"\xdc\x00\x40" + b"\x80" * 64
    n = (LIMIT - 16) // len(inner)
    return b"\xdd" + n.to_bytes(4, "big") + inner * n


def _json_zeros() -> bytes:
    n = LIMIT // 2 - 4
    return b"[" + b"0," * n + b"0]"


def _grpc_images(n: int) -> bytes:
    """An ActRequest whose observation has ``n`` image entries (key "i<k>", an empty Tensor)."""
    req = pb.ActRequest(episode_id="cost", step=0)
    for i in range(n):
        req.observation.images[f"i{i}"].dtype = "u"
    return req.SerializeToString()


def _grpc_unknown_fields() -> bytes:
    return b"\x78\x01" * (LIMIT // 2 - 8)  # field 15 (unknown), a varint, ~8 M times


def _big_act() -> bytes:
    side = 2300  # a 15.1 MiB image: a valid Act near the limit
    body = {
        "episode_id": "cost",
        "step": 0,
        "observation": {
            "images": {"front": np.zeros((side, side, 3), np.uint8), "wrist": np.zeros((8, 8, 3), np.uint8)},
            "state": np.zeros(5, np.float32),
            "prompt": "pick",
        },
    }
    return wire.packb(body)


HTTP_CASES = {
    "msgpack nils": (_nils, "application/msgpack", 422),
    "msgpack empty maps": (_empty_maps, "application/msgpack", 422),
    "json zeros": (_json_zeros, "application/json", 422),
    "msgpack Act near the limit": (_big_act, "application/msgpack", 200),
}


@pytest.fixture(scope="module")
def cost_episode(server, connect) -> Iterator[Any]:
    client = connect(server, "grpc")
    yield client
    client.close()


def _report(label: str, seconds: float, probes: Probes, computed: bool = False) -> None:
    """Every probe answered, and within ``RESPONSIVE_S``; where the request is valid and runs the
    model (``computed``), another episode's Act waits its turn behind that compute, so only the
    health probes are held to the bound then (the bystander's Act must still be answered)."""
    worst = {k: f"{v:.2f}" for k, v in probes.worst().items()}
    print(f"{label}: answered in {seconds:.2f} s; slowest probe answers (s): {worst}")
    assert not probes.failures, probes.failures
    assert all(len(v) >= 1 for v in probes.latencies.values()), probes.latencies
    bounded = {k: v for k, v in probes.worst().items() if not (computed and k == "act")}
    assert max(bounded.values()) < RESPONSIVE_S, worst


@pytest.mark.parametrize("case", sorted(HTTP_CASES))
def test_http_stays_responsive_while_decoding(server, cost_episode, case) -> None:
    make, media, status = HTTP_CASES[case]
    body = make()
    assert len(body) <= LIMIT
    cost_episode.reset("cost")
    with Probes(server) as probes:
        started = time.perf_counter()
        r = httpx.post(
            f"{server.http_url}/v1/act", content=body, headers={"content-type": media}, timeout=300
        )
        seconds = time.perf_counter() - started
    assert r.status_code == status, r.text[:300]
    if status != 200:
        assert r.json()["error"]["code"] == "invalid_argument"
    _report(f"http {case}", seconds, probes, computed=status == 200)


GRPC_CASES = {
    "1 M image entries": (lambda: _grpc_images(1_000_000), grpc.StatusCode.INVALID_ARGUMENT),
    "500 k image entries": (lambda: _grpc_images(500_000), grpc.StatusCode.INVALID_ARGUMENT),
    "8 M unknown fields": (_grpc_unknown_fields, grpc.StatusCode.INVALID_ARGUMENT),
}


@pytest.mark.parametrize("case", sorted(GRPC_CASES))
def test_grpc_stays_responsive_while_decoding(server, cost_episode, case) -> None:
    make, code = GRPC_CASES[case]
    body = make()
    assert len(body) <= LIMIT
    channel = grpc.insecure_channel(server.grpc_target, options=[("grpc.max_send_message_length", -1)])
    act = channel.unary_unary("/t2mem.v1.PolicyService/Act", lambda b: b, lambda b: b)
    with Probes(server) as probes:
        started = time.perf_counter()
        with pytest.raises(grpc.RpcError) as err:
            act(body, timeout=300)
        seconds = time.perf_counter() - started
    channel.close()
    assert err.value.code() == code, err.value.details()
    _report(f"grpc {case}", seconds, probes)


def _openpi_float_image() -> bytes:
    side = 830  # a float64 [830,830,3] image: 15.8 MiB, converted to uint8 by the preset
    return msgpack_numpy.packb({**_libero(1), "observation/image": np.full((side, side, 3), 0.5)})


OPENPI_CASES = {
    "msgpack nils": (_nils, "invalid_argument"),
    "msgpack empty maps": (_empty_maps, "invalid_argument"),
    "float image near the limit": (_openpi_float_image, None),
}


@pytest.mark.parametrize("case", sorted(OPENPI_CASES))
def test_openpi_stays_responsive_while_decoding(server, case) -> None:
    make, code = OPENPI_CASES[case]
    frame = make()
    assert len(frame) <= LIMIT
    port = server.info["openpi"]["port"]
    with ws_connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
        ws.recv(timeout=60)
        with Probes(server) as probes:
            started = time.perf_counter()
            ws.send(frame)
            reply = ws.recv(timeout=300)
            seconds = time.perf_counter() - started
    if code is None:
        assert isinstance(reply, bytes), reply
    else:
        assert isinstance(reply, str) and reply.startswith(f"t2mem {code}: "), reply[:300]
    _report(f"openpi {case}", seconds, probes)


def test_no_internal_errors_or_tracebacks(server) -> None:
    text = httpx.get(f"{server.http_url}/metrics").text
    internal = [line for line in text.splitlines() if 'code="internal"' in line and not line.endswith(" 0.0")]
    assert not internal, internal
    assert "Traceback" not in server.output, server.output[-3000:]
