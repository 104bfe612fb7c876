"""Fixtures of the server tests: a tiny checkpoint, real ``t2mem-serve`` processes on loopback, and
one client interface over both front-ends (gRPC and HTTP) so each test runs against both.

Test modules are imported with --import-mode=importlib and cannot import this file: helpers are
handed out as fixtures (``serve``, ``clients``, ``make_obs``, ...).
"""

from __future__ import annotations

import json
import os
import signal
import ssl
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_protos import wire

SERVE = Path(sys.executable).with_name("t2mem-serve")
START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 30.0


# ---------------------------------------------------------------------------------------------
# A server process


@dataclass
class ServerProcess:
    proc: subprocess.Popen
    grpc_target: str
    http_url: str
    lines: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)  # what its --ready-file said

    def terminate(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGTERM and wait; returns the exit code (kills it past ``timeout_s``)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def output_when(self, ready: Callable[[str], bool], timeout_s: float = 10.0) -> str:
        """The output once ``ready(output)`` holds: lines reach it through a reader thread, after
        the reply that caused them (an audit line is written as the call returns). Raises past
        ``timeout_s`` with the output so far."""
        deadline = time.monotonic() + timeout_s
        while not ready(out := self.output):
            if time.monotonic() > deadline:
                raise AssertionError(f"no such output in {timeout_s:g} s:\n{out[-3000:]}")
            time.sleep(0.02)
        return out


def _start(args: list[str], env: dict[str, str] | None = None) -> ServerProcess:
    """Start t2mem-serve and wait for its ``--ready-file`` (the machine-readable bound addresses)."""
    assert SERVE.exists(), f"{SERVE} missing: install the project (make setup) to get the t2mem-serve script"
    ready_file = Path(tempfile.mkdtemp(prefix="t2mem-test-")) / "ready.json"
    cmd = [str(SERVE), "--grpc-port", "0", "--http-port", "0", "--threads", "1"]
    if "--health-grace-s" not in args:  # no balancer: refuse calls at once on SIGTERM (test_drain sets one)
        cmd += ["--health-grace-s", "0"]
    if "--act-threads" not in args:  # two test workers share the cores: one thread per server
        cmd += ["--act-threads", "1"]
    cmd += ["--ready-file", str(ready_file), *args]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, **(env or {})},
    )
    lines: list[str] = []

    def pump() -> None:
        for line in proc.stdout:
            lines.append(line)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not ready_file.exists():
        if proc.poll() is not None:
            time.sleep(0.1)  # the last lines
            raise RuntimeError(f"t2mem-serve exited with {proc.returncode}:\n" + "".join(lines))
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("t2mem-serve did not become ready:\n" + "".join(lines))
        time.sleep(0.05)
    info = json.loads(ready_file.read_text())
    ready_file.unlink()
    ready_file.parent.rmdir()
    host = info["grpc"]["host"]
    host = f"[{host}]" if ":" in host else host
    scheme = "https" if info["http"]["tls"] else "http"
    return ServerProcess(
        proc, f"{host}:{info['grpc']['port']}", f"{scheme}://{host}:{info['http']['port']}", lines, info
    )


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    """The tiny config with every path carrying signal (``t2mem.testing.perturb``), saved once."""
    from t2mem.checkpoint import save
    from t2mem.testing import tiny_policy

    out = tmp_path_factory.mktemp("ckpt") / "tiny"
    save(tiny_policy(0), out)
    return out


@pytest.fixture(scope="session")
def serve(checkpoint) -> Iterator[Callable[..., ServerProcess]]:
    """``serve(*args, env=None)``: a ``t2mem-serve`` of the test checkpoint on free loopback ports."""
    started: list[ServerProcess] = []

    def start(*args: str, env: dict[str, str] | None = None) -> ServerProcess:
        server = _start(["--ckpt", str(checkpoint), *args], env)
        started.append(server)
        return server

    yield start
    for server in started:
        if server.proc.poll() is None:
            server.terminate()


@pytest.fixture(scope="session")
def self_signed_cert(tmp_path_factory) -> tuple[Path, Path]:
    """(cert.pem, key.pem): a self-signed certificate for localhost and 127.0.0.1 (openssl)."""
    d = tmp_path_factory.mktemp("tls")
    subprocess.run(
        [
            "openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
            "-nodes", "-keyout", str(d / "key.pem"), "-out", str(d / "cert.pem"), "-days", "2",
            "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
        ],
        check=True,
        capture_output=True,
    )  # fmt: skip
    return d / "cert.pem", d / "key.pem"


@pytest.fixture(scope="session")
def reference_policy(checkpoint):
    """The same checkpoint loaded in this process (the unbatched reference)."""
    from t2mem.checkpoint import load

    return load(checkpoint)


@pytest.fixture
def one_thread() -> Iterator[None]:
    """torch on one intra-op thread for the test (as the servers run): on a shared 2-core machine
    two threads are an order of magnitude slower. Restored afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---------------------------------------------------------------------------------------------
# One client interface over both front-ends


class CallError(Exception):
    """A failed call: the error code label, the transport status and the message."""

    def __init__(self, code: str, status: object, message: str, extra: dict[str, str]) -> None:
        super().__init__(f"{code} ({status}): {message}")
        self.code = code
        self.status = status
        self.message = message
        self.extra = extra


def _timings(msg: pb.Timings) -> dict[str, float]:
    return {f.name: getattr(msg, f.name) for f in pb.Timings.DESCRIPTOR.fields}


class GrpcClient:
    frontend = "grpc"

    def __init__(self, target: str, *, token: str | None = None, root_cert: bytes | None = None) -> None:
        if root_cert is None:
            self.channel = grpc.insecure_channel(target)
        else:
            self.channel = grpc.secure_channel(
                target, grpc.ssl_channel_credentials(root_certificates=root_cert)
            )
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self.metadata = (("authorization", f"Bearer {token}"),) if token else ()

    def _call(self, name: str, request: Any) -> Any:
        try:
            return getattr(self.stub, name)(request, metadata=self.metadata, timeout=60)
        except grpc.RpcError as err:
            extra = dict(err.trailing_metadata() or ())
            raise CallError(
                extra.get("t2mem-error-code", ""), err.code(), err.details() or "", extra
            ) from None

    def meta(self) -> dict[str, Any]:
        from google.protobuf import json_format

        reply = self._call("Metadata", pb.MetadataRequest())
        return json_format.MessageToDict(reply, preserving_proto_field_name=True)

    def reset(self, ep: str, *, disable_writes: bool = False, keep_step: bool = False) -> dict[str, Any]:
        r = self._call(
            "Reset", pb.ResetRequest(episode_id=ep, disable_writes=disable_writes, keep_step=keep_step)
        )
        return {"next_step": r.next_step, "writes_enabled": r.writes_enabled, "timings": _timings(r.timings)}

    def observe(self, ep: str, step: int, obs: dict[str, Any]) -> dict[str, Any]:
        req = pb.ObserveRequest(episode_id=ep, step=step)
        wire.observation_to_proto(obs, req.observation)
        r = self._call("Observe", req)
        return {"step": r.step, "wrote": r.wrote, "replayed": r.replayed, "timings": _timings(r.timings)}

    def act(
        self, ep: str, step: int, obs: dict[str, Any], *, write: bool = False, noise_seed: int | None = None
    ) -> dict[str, Any]:
        req = pb.ActRequest(episode_id=ep, step=step, write=write)
        if noise_seed is not None:
            req.noise_seed = noise_seed
        wire.observation_to_proto(obs, req.observation)
        r = self._call("Act", req)
        return {
            "step": r.step,
            "actions": wire.tensor_from_proto(r.actions),
            "wrote": r.wrote,
            "replayed": r.replayed,
            "timings": _timings(r.timings),
        }

    def end(self, ep: str) -> dict[str, Any]:
        r = self._call("End", pb.EndRequest(episode_id=ep))
        return {"timings": _timings(r.timings)}

    def snapshot(self, ep: str) -> dict[str, Any]:
        r = self._call("Snapshot", pb.SnapshotRequest(episode_id=ep))
        return {"data": r.data, "next_step": r.next_step}

    def restore(self, ep: str, data: bytes, *, keep_step: bool = False) -> dict[str, Any]:
        r = self._call("Restore", pb.RestoreRequest(episode_id=ep, data=data, keep_step=keep_step))
        return {"next_step": r.next_step, "writes_enabled": r.writes_enabled}

    def set_writes(self, ep: str, enabled: bool) -> dict[str, Any]:
        r = self._call("SetWrites", pb.SetWritesRequest(episode_id=ep, enabled=enabled))
        return {"enabled": r.enabled}

    def close(self) -> None:
        self.channel.close()


class HttpClient:
    frontend = "http"

    def __init__(self, url: str, *, token: str | None = None, root_cert: Path | None = None) -> None:
        verify: ssl.SSLContext | bool = (
            ssl.create_default_context(cafile=str(root_cert)) if root_cert else True
        )
        headers = {"authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=url, headers=headers, verify=verify, timeout=60)

    def post(self, path: str, body: dict[str, Any]) -> dict[str, Any]:
        r = self.http.post(path, content=wire.packb(body), headers={"content-type": "application/msgpack"})
        return self.decode(r)

    @staticmethod
    def decode(r: httpx.Response) -> dict[str, Any]:
        if r.status_code != 200:
            err = r.json()["error"]
            extra = {k: v for k, v in r.headers.items() if k in ("retry-after", "www-authenticate")}
            raise CallError(err["code"], r.status_code, err["message"], {**extra, **err["details"]})
        return wire.unpackb(r.content) if "msgpack" in r.headers["content-type"] else r.json()

    def meta(self) -> dict[str, Any]:
        return self.decode(self.http.get("/v1/metadata"))

    def reset(self, ep: str, *, disable_writes: bool = False, keep_step: bool = False) -> dict[str, Any]:
        return self.post(
            "/v1/reset", {"episode_id": ep, "disable_writes": disable_writes, "keep_step": keep_step}
        )

    def observe(self, ep: str, step: int, obs: dict[str, Any]) -> dict[str, Any]:
        return self.post("/v1/observe", {"episode_id": ep, "step": step, "observation": obs})

    def act(
        self, ep: str, step: int, obs: dict[str, Any], *, write: bool = False, noise_seed: int | None = None
    ) -> dict[str, Any]:
        body = {"episode_id": ep, "step": step, "observation": obs, "write": write}
        if noise_seed is not None:
            body["noise_seed"] = noise_seed
        return self.post("/v1/act", body)

    def end(self, ep: str) -> dict[str, Any]:
        return self.post("/v1/end", {"episode_id": ep})

    def snapshot(self, ep: str) -> dict[str, Any]:
        return self.post("/v1/snapshot", {"episode_id": ep})

    def restore(self, ep: str, data: bytes, *, keep_step: bool = False) -> dict[str, Any]:
        return self.post("/v1/restore", {"episode_id": ep, "data": data, "keep_step": keep_step})

    def set_writes(self, ep: str, enabled: bool) -> dict[str, Any]:
        return self.post("/v1/set_writes", {"episode_id": ep, "enabled": enabled})

    def close(self) -> None:
        self.http.close()


@pytest.fixture(scope="session")
def connect() -> Callable[..., GrpcClient | HttpClient]:
    """``connect(server, "grpc" | "http", token=None, root_cert=None)``: a client of one front-end."""

    def make(
        server: ServerProcess, frontend: str, *, token: str | None = None, root_cert: Path | None = None
    ):
        if frontend == "grpc":
            cert = root_cert.read_bytes() if root_cert else None
            return GrpcClient(server.grpc_target, token=token, root_cert=cert)
        return HttpClient(server.http_url, token=token, root_cert=root_cert)

    return make


@pytest.fixture(scope="session")
def call_error() -> type[CallError]:
    return CallError


# ---------------------------------------------------------------------------------------------
# Observations


@pytest.fixture(scope="session")
def make_obs() -> Callable[..., dict[str, Any]]:
    """``make_obs(seed, size=64, cameras=("front", "wrist"), prompt=...)``: one observation dict."""

    def make(
        seed: int, size: int = 64, cameras: tuple[str, ...] = ("front", "wrist"), prompt: str | None = None
    ):
        rng = np.random.default_rng(seed)
        return {
            "images": {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in cameras},
            "state": rng.normal(size=5).astype(np.float32),
            "prompt": prompt if prompt is not None else f"pick the cube {seed % 7}",
        }

    return make


@pytest.fixture(scope="session")
def metric_value() -> Callable[[str, str], float]:
    """``metric_value(text, 'name{labels}')``: a sample of a Prometheus exposition (0 if absent)."""

    def value(text: str, sample: str) -> float:
        for line in text.splitlines():
            if line.startswith(sample + " "):
                return float(line.rsplit(" ", 1)[1])
        return 0.0

    return value


@pytest.fixture(scope="session")
def snapshot_content() -> Callable[[bytes], tuple[dict[str, np.ndarray], dict[str, str]]]:
    """A snapshot's tensors (state and cached reply) and its metadata. Compare these, not the bytes:
    safetensors writes the metadata keys in no fixed order."""
    from safetensors.numpy import load

    def content(data: bytes) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        n = int.from_bytes(data[:8], "little")
        return load(data), json.loads(data[8 : 8 + n])["__metadata__"]

    return content


@pytest.fixture(scope="session")
def snapshot_state(snapshot_content) -> Callable[[bytes], dict[str, np.ndarray]]:
    """The fast-state tensors (``layers.{l}.{w1,b1,w2,b2}``) of a snapshot's bytes."""

    def state(data: bytes) -> dict[str, np.ndarray]:
        return {k: v for k, v in snapshot_content(data)[0].items() if k.startswith("layers.")}

    return state
