"""The SDK over TLS on both transports: ``T2MemClient(..., root_certs=PATH)`` (or ``tls=True``)."""

from __future__ import annotations

import pytest

from t2mem_client import T2MemClient
from t2mem_client.errors import Unavailable


@pytest.fixture(scope="module")
def tls_server(serve, self_signed_cert):
    cert, key = self_signed_cert
    server = serve("--tls-cert", str(cert), "--tls-key", str(key))
    yield server
    server.terminate()


def _address(server, transport: str) -> str:
    if transport == "grpc":
        return server.grpc_target
    return server.http_url.removeprefix("https://")  # the SDK picks https from its TLS options


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_an_episode_over_tls_with_a_private_ca(tls_server, self_signed_cert, make_obs, transport):
    with T2MemClient(
        _address(tls_server, transport), transport=transport, root_certs=self_signed_cert[0], retries=0
    ) as policy:
        assert policy.metadata.model_name == "tiny"
        policy.reset(episode_id=f"tls-{transport}")
        assert policy.infer(make_obs(0)).shape == (64, 5)
        policy.end()


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_a_server_the_roots_do_not_vouch_for_is_refused(tls_server, transport):
    """``tls=True`` trusts only the system's roots: the self-signed server fails the handshake."""
    with T2MemClient(
        _address(tls_server, transport), transport=transport, tls=True, retries=0, timeout_s=5
    ) as policy:
        with pytest.raises(Unavailable):
            _ = policy.metadata


def test_an_unreadable_root_bundle_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="root_certs: expected a readable PEM file"):
        T2MemClient("127.0.0.1:1", transport="grpc", root_certs=tmp_path / "missing.pem")
