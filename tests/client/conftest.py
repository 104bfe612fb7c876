"""A live ``tiny`` server for the SDK tests: one ``t2mem-serve`` subprocess on loopback per session.

It runs a fresh random ``tiny`` checkpoint with a bearer token; ``make_client`` builds clients
for either transport (closed at the end of the test). For the live retry tests, ``proxy`` is a
``CuttingProxy`` in front of the server on the test's ``transport``: it forwards TCP and, once
armed, drops both connections at the first byte of the next reply (HTTP/1.1: any byte from the
server; HTTP/2: the next HEADERS frame of a stream, so SETTINGS, PINGs and WINDOW_UPDATEs pass);
``observations`` are three fixed observations of the tiny config.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from t2mem_client import T2MemClient, T2MemError
from t2mem_client.local_server import LocalServer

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


# ---------------------------------------------------------------------------------------------
# Cutting replies (the live retry tests): a TCP proxy between the client and the live server

HTTP2_HEADERS = 0x1


class CuttingProxy:
    def __init__(self, upstream: tuple[str, int], http2: bool) -> None:
        self.upstream = upstream
        self.http2 = http2
        self.armed = threading.Event()
        self.cuts = 0
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._sockets: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            server = socket.create_connection(self.upstream)
            self._sockets += [client, server]
            threading.Thread(target=self._forward, args=(client, server), daemon=True).start()
            threading.Thread(target=self._replies, args=(server, client), daemon=True).start()

    def _forward(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        _close(src, dst)

    def _replies(self, server: socket.socket, client: socket.socket) -> None:
        pending = b""
        try:
            while data := server.recv(65536):
                pending += data
                ready, pending = self._split(pending)
                client.sendall(ready)
                if pending and self.armed.is_set() and self._is_reply(pending):
                    self.armed.clear()
                    self.cuts += 1
                    break
        except OSError:
            pass
        _close(server, client)

    def _split(self, buffer: bytes) -> tuple[bytes, bytes]:
        """(bytes to forward now, bytes held back: from a reply's start while armed)."""
        if not self.armed.is_set():
            return buffer, b""
        if not self.http2:
            return b"", buffer
        at = 0
        while len(buffer) - at >= 9:
            length = int.from_bytes(buffer[at : at + 3], "big")
            kind = buffer[at + 3]
            stream = struct.unpack(">I", buffer[at + 5 : at + 9])[0] & 0x7FFFFFFF
            if kind == HTTP2_HEADERS and stream:
                return buffer[:at], buffer[at:]
            if len(buffer) - at < 9 + length:
                break
            at += 9 + length
        return buffer[:at], buffer[at:]

    def _is_reply(self, held: bytes) -> bool:
        return not self.http2 or (len(held) >= 9 and held[3] == HTTP2_HEADERS)

    def close(self) -> None:
        self._listener.close()
        for sock in self._sockets:
            _close(sock)


def _close(*socks: socket.socket) -> None:
    for sock in socks:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        sock.close()


@pytest.fixture(params=["grpc", "http"])
def transport(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def proxy(live_server: LocalServer, transport: str) -> Iterator[CuttingProxy]:
    host, port = live_server.address(transport).removeprefix("http://").rsplit(":", 1)
    proxy = CuttingProxy((host, int(port)), http2=transport == "grpc")
    yield proxy
    proxy.close()


@pytest.fixture(scope="module")
def observations() -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    return [
        {
            "images": {cam: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for cam in ("front", "wrist")},
            "state": rng.standard_normal(5).astype(np.float32),
            "prompt": "lift the cup hiding the red cube",
        }
        for _ in range(3)
    ]
