"""The machine's own floors for ``make bench-server``: bare ``grpc.aio`` and uvicorn echo servers.

A separate process runs a ``grpc.aio`` server with one generic unary method and no t2mem code:
it takes the request bytes and answers a fixed reply of the size of an Act reply. The client
sends the same serialized ActRequest the overhead measurement sends, with the same channel
options as the SDK and the same spacing. Its round trip is what any Python gRPC server pays on
this machine for that request (loopback, HTTP/2 framing of the payload, thread wake-ups), so it
bounds from below what the server overhead can be here.

With ``--compute-ms D`` the echo first waits for a worker thread that computes for D ms (torch
matrix products on ``--threads`` intra-op threads, the server's count: the same library and
thread pool as the model's compute, the GIL released inside each product), then answers; its
reply's first 8 bytes carry the compute's measured ms, which the client subtracts. That is a
server that computes as long as an Act and does nothing else: what waking from a compute costs
(the handoff back to the event loop, caches the compute evicted), which the bare echo never pays
and every server that computes does.

The HTTP floors are the same for the HTTP front-end: a bare ASGI app on uvicorn (the server the
front-end runs on, with the same options) that reads the whole msgpack body and answers a fixed
body of an Act reply's size, timed with an ``httpx.Client`` as the SDK uses it; with
``--compute-ms``, it computes first as the gRPC echo does.

Run as ``python -m t2mem_loadtest.bench_floor [--http] --reply-bytes N [--compute-ms D --threads
T]``: serves on a free loopback port and prints ``port <n>`` once listening (with ``--compute-ms``:
``port <n> threads <t>``, the compute's torch threads).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import statistics
import struct
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable, Iterator, Sequence
from contextlib import contextmanager

import grpc
import httpx
import torch

from t2mem_client.transports import GRPC_OPTIONS

METHOD = "/t2mem.bench.Echo/Echo"


def _compute(ms: float) -> float:
    """Matrix products for ``ms`` milliseconds on this thread; returns the ms it took."""
    a = torch.full((192, 192), 1e-3)  # [192,192] float32: ~0.1 ms a product, in L2
    started = time.perf_counter()
    end = started + ms / 1e3
    while time.perf_counter() < end:
        a = a @ a + 1e-3  # [192,192]
    return (time.perf_counter() - started) * 1e3


def _replier(reply_bytes: int, compute_ms: float, threads: int) -> Callable[[], Awaitable[bytes]]:
    """Both echoes' reply: fixed bytes; computing, the compute's ms (first 8 bytes) after
    ``compute_ms`` of it on one worker thread (as the engine's) with ``threads`` torch threads."""
    reply = b"\x00" * _reply_size(reply_bytes, compute_ms)
    if compute_ms <= 0:

        async def bare() -> bytes:
            return reply

        return bare
    torch.set_num_threads(threads)  # as the server's --threads
    worker = concurrent.futures.ThreadPoolExecutor(1)

    async def answer() -> bytes:
        took = await asyncio.get_running_loop().run_in_executor(worker, _compute, compute_ms)
        return struct.pack("<d", took) + reply[8:]

    return answer


def _reply_size(reply_bytes: int, compute_ms: float) -> int:
    """An echo's reply size: ``reply_bytes``, at least 8 when computing (the compute's ms)."""
    return max(reply_bytes, 8) if compute_ms > 0 else reply_bytes


def _busy_ms(reply: bytes, compute_ms: float) -> float:
    """The compute's ms an echo's reply reports (0 for a bare echo)."""
    return struct.unpack_from("<d", reply)[0] if compute_ms > 0 else 0.0


async def _serve(reply_bytes: int, compute_ms: float = 0.0, threads: int = 1) -> None:
    answer = _replier(reply_bytes, compute_ms, threads)

    async def echo(request: bytes, context: grpc.aio.ServicerContext) -> bytes:
        return await answer()

    handler = grpc.method_handlers_generic_handler(
        "t2mem.bench.Echo", {"Echo": grpc.unary_unary_rpc_method_handler(echo)}
    )
    server = grpc.aio.server(options=[("grpc.max_receive_message_length", -1)])
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    _announce(port, compute_ms)
    await server.wait_for_termination()


def _announce(port: int, compute_ms: float) -> None:
    """The line starters wait for: ``port <n>`` (computing: ``port <n> threads <t>``, torch's count)."""
    threads_note = f" threads {torch.get_num_threads()}" if compute_ms > 0 else ""
    print(f"port {port}{threads_note}", flush=True)


def _serve_http(reply_bytes: int, compute_ms: float = 0.0, threads: int = 1) -> None:
    import socket

    import uvicorn

    answer = _replier(reply_bytes, compute_ms, threads)

    async def app(scope: dict, receive, send) -> None:
        if scope["type"] != "http":
            return
        more = True
        while more:  # the whole body, as the front-end reads it
            message = await receive()
            more = message.get("more_body", False)
        body = await answer()
        headers = [(b"content-type", b"application/msgpack"), (b"content-length", str(len(body)).encode())]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)  # as the front-end
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)  # connections queue from now on, before uvicorn takes the socket
    _announce(sock.getsockname()[1], compute_ms)
    config = uvicorn.Config(app, log_config=None, log_level="warning", access_log=False, lifespan="off")
    uvicorn.Server(config).run(sockets=[sock])


def _start(
    reply_bytes: int, http: bool, compute_ms: float = 0.0, threads: int = 1
) -> tuple[subprocess.Popen, int]:
    command = [sys.executable, "-m", "t2mem_loadtest.bench_floor", "--reply-bytes", str(reply_bytes)]
    command += ["--compute-ms", f"{compute_ms:g}", "--threads", str(threads)] if compute_ms > 0 else []
    proc = subprocess.Popen([*command, *(["--http"] if http else [])], stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if not line.startswith("port "):
        proc.kill()
        raise RuntimeError(f"echo server did not start (got {line!r}, exit {proc.poll()})")
    return proc, int(line.split()[1])


Sender = Callable[[], float]  # one request's round trip: returns the ms the server reports busy


def percentiles(times: Sequence[float]) -> dict[str, float]:
    """p50 (the median) and p99 (the nearest rank) of ``times``."""
    ordered = sorted(times)
    return {
        "p50": statistics.median(ordered),
        "p99": ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))],
    }


def round_trip(send: Sender) -> float:
    """One ``send()``'s round trip (ms), less the compute ms it returns (0 for a bare echo)."""
    started = time.perf_counter()
    busy_ms = send() or 0.0
    return (time.perf_counter() - started) * 1e3 - busy_ms


def _percentiles(send: Sender, requests: int, warmup: int, gap_s: float) -> dict[str, float]:
    """p50 / p99 of ``send()``'s round trip (ms), less what it returns (the server's compute ms)."""
    times = []
    for i in range(warmup + requests):
        took = round_trip(send)
        if i >= warmup:
            times.append(took)
        time.sleep(gap_s)
    return percentiles(times)


@contextmanager
def grpc_echo(
    request: bytes, reply_bytes: int, compute_ms: float = 0.0, threads: int = 1
) -> Iterator[Sender]:
    """A bare ``grpc.aio`` echo process (with ``compute_ms``: one that computes that long on a
    worker thread first, on ``threads`` torch threads) and a sender of ``request`` to it, returning
    the compute's measured ms."""
    proc, port = _start(reply_bytes, http=False, compute_ms=compute_ms, threads=threads)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}", options=list(GRPC_OPTIONS)) as channel:
            call = channel.unary_unary(METHOD)

            def send() -> float:
                return _busy_ms(call(request), compute_ms)

            yield send
    finally:
        proc.terminate()
        proc.wait(10)


@contextmanager
def http_echo(body: bytes, reply_bytes: int, compute_ms: float = 0.0, threads: int = 1) -> Iterator[Sender]:
    """A bare uvicorn echo process (with ``compute_ms``: one that computes that long on a worker
    thread first, on ``threads`` torch threads) and a sender POSTing ``body`` to it (each reply's
    size checked), returning the compute's measured ms."""
    reply_bytes = _reply_size(reply_bytes, compute_ms)
    proc, port = _start(reply_bytes, http=True, compute_ms=compute_ms, threads=threads)
    try:
        headers = {"content-type": "application/msgpack", "accept": "application/msgpack"}
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers) as http:

            def send() -> float:
                r = http.post("/v1/act", content=body)
                if len(r.content) != reply_bytes:
                    raise RuntimeError(f"echo reply: expected {reply_bytes} bytes, got {len(r.content)}")
                return _busy_ms(r.content, compute_ms)

            yield send
    finally:
        proc.terminate()
        proc.wait(10)


def echo_floor(
    request: bytes,
    reply_bytes: int,
    requests: int,
    warmup: int,
    gap_s: float,
    compute_ms: float = 0.0,
    threads: int = 1,
) -> dict[str, float]:
    """p50 and p99 round trip (ms) of ``request`` through a bare ``grpc.aio`` echo server; with
    ``compute_ms``, through one that computes that long on a worker thread first (the compute's
    measured time is left out, as the overhead leaves out the model's) on ``threads`` torch threads."""
    with grpc_echo(request, reply_bytes, compute_ms, threads) as send:
        return _percentiles(send, requests, warmup, gap_s)


def http_echo_floor(
    body: bytes, reply_bytes: int, requests: int, warmup: int, gap_s: float
) -> dict[str, float]:
    """p50 and p99 round trip (ms) of POSTing ``body`` to a bare uvicorn echo app."""
    with http_echo(body, reply_bytes) as send:
        return _percentiles(send, requests, warmup, gap_s)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.bench_floor", description=__doc__.splitlines()[0]
    )
    p.add_argument("--reply-bytes", type=int, default=1500)
    p.add_argument("--http", action="store_true", help="a bare uvicorn echo app instead of grpc.aio")
    p.add_argument("--compute-ms", type=float, default=0.0, help="compute this long before replying")
    p.add_argument("--threads", type=int, default=1, help="torch threads of --compute-ms's compute")
    args = p.parse_args(argv)
    if args.threads < 1:
        p.error(f"--threads: expected >= 1, got {args.threads}")
    try:
        if args.http:
            _serve_http(args.reply_bytes, args.compute_ms, args.threads)
        else:
            asyncio.run(_serve(args.reply_bytes, args.compute_ms, args.threads))
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
