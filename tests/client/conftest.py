"""A live ``tiny`` server for the SDK tests: one ``t2mem-serve`` subprocess on loopback per session.

It runs a fresh random ``tiny`` checkpoint with a bearer token; ``make_client`` builds clients
for either transport (closed at the end of the test).
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from client import T2MemClient, T2MemError
from client.local_server import LocalServer

TOKEN = "test-token"


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ckpt") / "tiny"
    subprocess.run(
        [sys.executable, "-m", "t2mem.checkpoint", "--config", "tiny", "--seed", "0", "--out", str(out)],
        check=True,
        capture_output=True,
    )
    return out


@pytest.fixture(scope="session")
def live_server(tiny_ckpt: Path) -> Iterator[LocalServer]:
    server = LocalServer.start(tiny_ckpt, ["--token", TOKEN, "--threads", "1"])
    try:
        yield server
    finally:
        assert server.stop() == 0, "\n".join(server.output)


@pytest.fixture
def server_token() -> str:
    return TOKEN


@pytest.fixture
def make_client(live_server: LocalServer) -> Iterator[Callable[..., T2MemClient]]:
    clients: list[T2MemClient] = []

    def make(transport: str, address: str | None = None, **kwargs: Any) -> T2MemClient:
        kwargs.setdefault("token", TOKEN)
        client = T2MemClient(address or live_server.address(transport), transport, **kwargs)
        clients.append(client)
        return client

    yield make
    for client in clients:
        with contextlib.suppress(T2MemError):  # a test may leave its episode unknown to the server
            client.close()
