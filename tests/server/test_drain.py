"""Draining on SIGTERM is observable: health and readiness say so before the server goes away."""

from __future__ import annotations

import signal
import time

import grpc
import httpx
from grpc_health.v1 import health_pb2, health_pb2_grpc


def _poll_until_gone(check, timeout_s: float = 20.0) -> list:
    """Results of ``check()`` in a loop until it raises (the server is gone) or the timeout."""
    seen = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            seen.append(check())
        except (grpc.RpcError, httpx.TransportError):
            break
    return seen


def test_a_new_grpc_health_probe_sees_not_serving_while_draining(serve):
    server = serve("--health-grace-s", "1")

    def probe():
        with grpc.insecure_channel(server.grpc_target) as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=2)
            return reply.status

    assert probe() == health_pb2.HealthCheckResponse.SERVING
    server.proc.send_signal(signal.SIGTERM)
    seen = _poll_until_gone(probe)
    assert health_pb2.HealthCheckResponse.NOT_SERVING in seen, seen
    assert server.proc.wait(30) == 0


def test_readyz_says_503_while_draining_and_calls_are_refused_as_unavailable(serve):
    server = serve("--health-grace-s", "1")
    http = httpx.Client(base_url=server.http_url, timeout=2)
    assert http.get("/readyz").status_code == 200
    server.proc.send_signal(signal.SIGTERM)

    def check():
        ready = http.get("/readyz")
        meta = http.get("/v1/metadata")
        return ready.status_code, meta.status_code, meta.json().get("error", {}).get("code")

    seen = _poll_until_gone(check)
    assert (503, 503, "unavailable") in seen, seen
    http.close()
    assert server.proc.wait(30) == 0
