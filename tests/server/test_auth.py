"""Bearer token and TLS on both front-ends (one server: token from $T2MEM_TOKEN, a self-signed cert)."""

from __future__ import annotations

import ssl
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from t2mem_server.cli import parse_args

TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def cert(self_signed_cert):
    return self_signed_cert


@pytest.fixture(scope="module")
def server(serve, cert):
    server = serve("--tls-cert", str(cert[0]), "--tls-key", str(cert[1]), env={"T2MEM_TOKEN": TOKEN})
    yield server
    server.terminate()


def test_token_flag_and_environment(monkeypatch):
    monkeypatch.delenv("T2MEM_TOKEN", raising=False)
    assert parse_args([]).token is None
    assert parse_args(["--token", "a"]).token == "a"
    monkeypatch.setenv("T2MEM_TOKEN", "b")
    assert parse_args([]).token == "b"
    assert parse_args(["--token", "a"]).token == "a"
    assert parse_args([]).host == "127.0.0.1"
    monkeypatch.setenv("T2MEM_TOKEN_FILE", "/run/secrets/t2mem_tokens")
    args = parse_args([])
    assert args.token_file == Path("/run/secrets/t2mem_tokens") and args.token is None  # a file wins
    assert parse_args(["--token", "a"]).token_file is None  # so does an explicit --token
    with pytest.raises(SystemExit) as exit_:
        parse_args(["--token", "a", "--token-file", "t"])
    assert exit_.value.code == 2


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_calls_need_the_token(server, connect, call_error, cert, make_obs, frontend):
    for token in (None, "wrong"):
        c = connect(server, frontend, token=token, root_cert=cert[0])
        with pytest.raises(call_error) as err:
            c.reset("auth-ep")
        assert err.value.code == "unauthenticated"
        assert err.value.status in (grpc.StatusCode.UNAUTHENTICATED, 401)
        if frontend == "http":
            assert err.value.extra["www-authenticate"].startswith("Bearer")
        c.close()
    c = connect(server, frontend, token=TOKEN, root_cert=cert[0])
    assert c.meta()["model_name"] == "tiny"
    c.reset("auth-ep")
    assert c.act("auth-ep", 0, make_obs(0))["actions"].shape == (64, 5)
    c.end("auth-ep")
    c.close()


def test_probes_are_open_and_the_rest_is_not(server, cert):
    ctx = ssl.create_default_context(cafile=str(cert[0]))
    with httpx.Client(base_url=server.http_url, verify=ctx) as http:
        assert server.http_url.startswith("https://")
        assert http.get("/healthz").status_code == 200
        assert http.get("/readyz").status_code == 200
        assert http.get("/metrics").status_code == 401
        assert http.get("/metrics", headers={"authorization": f"Bearer {TOKEN}"}).status_code == 200
    creds = grpc.ssl_channel_credentials(root_certificates=cert[0].read_bytes())
    with grpc.secure_channel(server.grpc_target, creds) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""))
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        with pytest.raises(grpc.RpcError) as err:
            list(stub.ServerReflectionInfo(iter([request])))
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        names = {
            s.name
            for r in stub.ServerReflectionInfo(
                iter([request]), metadata=(("authorization", f"Bearer {TOKEN}"),)
            )
            for s in r.list_services_response.service
        }
        assert "t2mem.v1.PolicyService" in names


def test_plaintext_is_refused(server):
    with pytest.raises(httpx.HTTPError):
        httpx.get(server.http_url.replace("https://", "http://") + "/healthz", timeout=5)
    with grpc.insecure_channel(server.grpc_target) as channel:
        with pytest.raises(grpc.RpcError) as err:
            health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
