"""A connection cut after the server has run a request but before its reply arrives: the client
re-sends the same step, the server answers from its cache, and nothing is written twice.

``CuttingProxy`` forwards TCP between the client and the live server; once armed, it drops both
connections at the first byte of the next reply (HTTP/1.1: any byte from the server; HTTP/2: the
next HEADERS frame of a stream, so the server's SETTINGS, PINGs and WINDOW_UPDATEs pass).
"""

from __future__ import annotations

import socket
import struct
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from safetensors.numpy import load as load_safetensors

from client import CallRecord, RetryPolicy, T2MemClient
from client.local_server import LocalServer

MakeClient = Callable[..., T2MemClient]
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


def fast_state(client: T2MemClient) -> dict[str, np.ndarray]:
    tensors = load_safetensors(client.snapshot().data)
    tensors.pop("reply", None)
    return tensors


def run_calls(
    client: T2MemClient, observations: list[dict[str, Any]], cut: CuttingProxy | None, at: str
) -> Any:
    """Act (step 0, with its write), Observe (step 1), Observe (step 2); cut the reply of ``at``."""
    client.reset(prompt="lift the cup hiding the red cube")
    assert client.metadata.prediction_horizon == 64  # fetched before the cut
    if cut is not None and at == "Act":
        cut.armed.set()
    chunk = client.infer(observations[0], write=True, noise_seed=11)
    if cut is not None and at == "Observe":
        cut.armed.set()
    client.observe(observations[1])
    client.observe(observations[2])
    return chunk


@pytest.mark.parametrize("at", ["Act", "Observe"])
def test_cut_connection_is_retried_once_and_writes_once(
    make_client: MakeClient, proxy: CuttingProxy, transport: str, at: str, observations: list[dict[str, Any]]
) -> None:
    address = f"127.0.0.1:{proxy.port}"
    records: list[CallRecord] = []
    policy = RetryPolicy(retries=5, base_s=0.05, max_s=0.5)
    cut_client = make_client(transport, address=address, retry_policy=policy, on_call=records.append)
    cut_chunk = run_calls(cut_client, observations, proxy, at)
    assert proxy.cuts == 1

    (retried,) = [r for r in records if r.attempts > 1]
    assert retried.method == at and retried.replayed  # the repeat was answered from the cache
    assert [r.step for r in records if r.step is not None] == [0, 1, 2]
    assert cut_client.snapshot().next_step == 3  # three steps, not four

    clean = make_client(transport)
    clean_chunk = run_calls(clean, observations, None, at)
    np.testing.assert_array_equal(cut_chunk, clean_chunk)
    cut_state, clean_state = fast_state(cut_client), fast_state(clean)
    assert all(np.array_equal(cut_state[k], clean_state[k]) for k in clean_state)

    # One more write changes the state, so a double write would have shown above.
    clean.observe(observations[1])
    assert not all(np.array_equal(cut_state[k], v) for k, v in fast_state(clean).items())
