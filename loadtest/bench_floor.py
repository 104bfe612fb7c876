"""The machine's own floors for ``make bench-server``: bare ``grpc.aio`` and uvicorn echo servers.

A separate process runs a ``grpc.aio`` server with one generic unary method and no t2mem code:
it takes the request bytes and answers a fixed reply of the size of an Act reply. The client
sends the same serialized ActRequest the overhead measurement sends, with the same channel
options as the SDK and the same spacing. Its round trip is what any Python gRPC server pays on
this machine for that request (loopback, HTTP/2 framing of the payload, thread wake-ups), so it
bounds from below what the server overhead can be here.

The HTTP floor is the same for the HTTP front-end: a bare ASGI app on uvicorn (the server the
front-end runs on, with the same options) that reads the whole msgpack body and answers a fixed
body of an Act reply's size, timed with an ``httpx.Client`` as the SDK uses it.

Run as ``python -m t2mem_loadtest.bench_floor [--http] --reply-bytes N``: serves on a free loopback
port and prints ``port <n>`` once listening.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import subprocess
import sys
import time

import grpc
import httpx

from t2mem_client.transports import GRPC_OPTIONS

METHOD = "/t2mem.bench.Echo/Echo"


async def _serve(reply_bytes: int) -> None:
    reply = b"\x00" * reply_bytes

    async def echo(request: bytes, context: grpc.aio.ServicerContext) -> bytes:
        return reply

    handler = grpc.method_handlers_generic_handler(
        "t2mem.bench.Echo", {"Echo": grpc.unary_unary_rpc_method_handler(echo)}
    )
    server = grpc.aio.server(options=[("grpc.max_receive_message_length", -1)])
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    print(f"port {port}", flush=True)
    await server.wait_for_termination()


def _serve_http(reply_bytes: int) -> None:
    import socket

    import uvicorn

    reply = b"\x00" * reply_bytes

    async def app(scope: dict, receive, send) -> None:
        if scope["type"] != "http":
            return
        more = True
        while more:  # the whole body, as the front-end reads it
            message = await receive()
            more = message.get("more_body", False)
        headers = [(b"content-type", b"application/msgpack"), (b"content-length", str(len(reply)).encode())]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": reply})

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)  # as the front-end
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)  # connections queue from now on, before uvicorn takes the socket
    print(f"port {sock.getsockname()[1]}", flush=True)
    config = uvicorn.Config(app, log_config=None, log_level="warning", access_log=False, lifespan="off")
    uvicorn.Server(config).run(sockets=[sock])


def _start(reply_bytes: int, http: bool) -> tuple[subprocess.Popen, int]:
    command = [sys.executable, "-m", "t2mem_loadtest.bench_floor", "--reply-bytes", str(reply_bytes)]
    proc = subprocess.Popen([*command, *(["--http"] if http else [])], stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if not line.startswith("port "):
        proc.kill()
        raise RuntimeError(f"echo server did not start (got {line!r}, exit {proc.poll()})")
    return proc, int(line.split()[1])


def _percentiles(send, requests: int, warmup: int, gap_s: float) -> dict[str, float]:
    times = []
    for i in range(warmup + requests):
        started = time.perf_counter()
        send()
        if i >= warmup:
            times.append((time.perf_counter() - started) * 1e3)
        time.sleep(gap_s)
    ordered = sorted(times)
    return {
        "p50": statistics.median(times),
        "p99": ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))],
    }


def echo_floor(
    request: bytes, reply_bytes: int, requests: int, warmup: int, gap_s: float
) -> dict[str, float]:
    """p50 and p99 round trip (ms) of ``request`` through a bare ``grpc.aio`` echo server."""
    proc, port = _start(reply_bytes, http=False)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}", options=list(GRPC_OPTIONS)) as channel:
            call = channel.unary_unary(METHOD)
            return _percentiles(lambda: call(request), requests, warmup, gap_s)
    finally:
        proc.terminate()
        proc.wait(10)


def http_echo_floor(
    body: bytes, reply_bytes: int, requests: int, warmup: int, gap_s: float
) -> dict[str, float]:
    """p50 and p99 round trip (ms) of POSTing ``body`` to a bare uvicorn echo app."""
    proc, port = _start(reply_bytes, http=True)
    try:
        headers = {"content-type": "application/msgpack", "accept": "application/msgpack"}
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers) as http:

            def send() -> None:
                r = http.post("/v1/act", content=body)
                if len(r.content) != reply_bytes:
                    raise RuntimeError(f"echo reply: expected {reply_bytes} bytes, got {len(r.content)}")

            return _percentiles(send, requests, warmup, gap_s)
    finally:
        proc.terminate()
        proc.wait(10)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.bench_floor", description=__doc__.splitlines()[0]
    )
    p.add_argument("--reply-bytes", type=int, default=1500)
    p.add_argument("--http", action="store_true", help="a bare uvicorn echo app instead of grpc.aio")
    args = p.parse_args(argv)
    try:
        if args.http:
            _serve_http(args.reply_bytes)
        else:
            asyncio.run(_serve(args.reply_bytes))
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
