"""The machine's own gRPC floor for ``make bench-server``: a bare ``grpc.aio`` echo server.

A separate process runs a ``grpc.aio`` server with one generic unary method and no t2mem code:
it takes the request bytes and answers a fixed reply of the size of an Act reply. The client
sends the same serialized ActRequest the overhead measurement sends, with the same channel
options as the SDK and the same spacing. Its round trip is what any Python gRPC server pays on
this machine for that request (loopback, HTTP/2 framing of the payload, thread wake-ups), so it
bounds from below what the server overhead can be here.

Run as ``python -m loadtest.bench_floor --reply-bytes N``: serves on a free loopback port and
prints ``port <n>`` once listening.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import subprocess
import sys
import time

import grpc

from client.transports import GRPC_OPTIONS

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


def echo_floor(
    request: bytes, reply_bytes: int, requests: int, warmup: int, gap_s: float
) -> dict[str, float]:
    """p50 and p99 round trip (ms) of ``request`` through a bare ``grpc.aio`` echo server."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "loadtest.bench_floor", "--reply-bytes", str(reply_bytes)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        if not line.startswith("port "):
            raise RuntimeError(f"echo server did not start (got {line!r}, exit {proc.poll()})")
        with grpc.insecure_channel(f"127.0.0.1:{line.split()[1]}", options=list(GRPC_OPTIONS)) as channel:
            call = channel.unary_unary(METHOD)
            times = []
            for i in range(warmup + requests):
                started = time.perf_counter()
                call(request)
                if i >= warmup:
                    times.append((time.perf_counter() - started) * 1e3)
                time.sleep(gap_s)
    finally:
        proc.terminate()
        proc.wait(10)
    ordered = sorted(times)
    return {
        "p50": statistics.median(times),
        "p99": ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))],
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m loadtest.bench_floor", description=__doc__.splitlines()[0])
    p.add_argument("--reply-bytes", type=int, default=1500)
    args = p.parse_args(argv)
    try:
        asyncio.run(_serve(args.reply_bytes))
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
