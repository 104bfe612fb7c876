"""``t2mem-serve``: one model, one engine, gRPC and HTTP front-ends; drains on SIGTERM.

    t2mem-serve [--ckpt DIR] [--http-port 8000] [--grpc-port 50051] [--device auto|cpu|cuda]
                [--max-sessions N] [--max-batch N] [--max-queue-delay-ms X] [--token T]
                [--profile-dir D] ...        (``t2mem-serve --help`` lists every option)

Without ``--ckpt`` it serves the bundled default checkpoint. Port 0 picks a free port; the
bound ports are printed (``grpc listening on HOST:PORT``, ``http listening on URL``), then
``ready``. SIGTERM or SIGINT: both front-ends stop accepting, in-flight requests and pending
writes finish, then the process exits 0.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
from pathlib import Path

import torch

from server.engine import Engine, EngineConfig
from server.frontend import Limits, TlsFiles
from server.grpc_service import start_grpc
from server.http_app import build_app, start_http
from server.metrics import ServerMetrics
from server.profiling import TraceWindow
from sessions import SessionError, SessionStore, StoreConfig
from t2mem.checkpoint import CheckpointError, load
from t2mem.runtime import tune_allocator

DEFAULT_CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-videounmask"
TOKEN_ENV = "T2MEM_TOKEN"
_MIB = 1 << 20


def default_threads() -> int:
    """torch intra-op threads without ``--threads``: every core this process may use but one,
    which the front-ends keep (event loop, gRPC and HTTP I/O); at least 1. When inference takes
    every core, its OpenMP workers and the front-end threads contend: measured on a 2-core CPU
    with the bundled tiny checkpoint, an Act took 130 ms (p50) at 2 threads and 52 ms at 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, cores - 1)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="t2mem-serve", description="Serve a T2Mem checkpoint (gRPC and HTTP).")
    p.add_argument("--ckpt", type=Path, default=DEFAULT_CKPT, help="checkpoint directory (default: bundled)")
    p.add_argument("--host", default="127.0.0.1", help="address both front-ends bind (default 127.0.0.1)")
    p.add_argument("--http-port", type=int, default=8000, help="0: a free port")
    p.add_argument("--grpc-port", type=int, default=50051, help="0: a free port")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument(
        "--threads",
        type=int,
        help="torch intra-op threads (default: every usable core but one, at least 1)",
    )
    p.add_argument("--max-sessions", type=int, default=64, help="episodes in the device slot pool")
    p.add_argument("--host-mb", type=float, default=0.0, help="host-memory tier for idle episodes (0: off)")
    p.add_argument("--disk-mb", type=float, default=0.0, help="spill-file tier (0: off; needs --spill-dir)")
    p.add_argument("--spill-dir", type=Path)
    p.add_argument("--idle-ttl-s", type=float, help="expire episodes idle this long (default: never)")
    p.add_argument("--max-batch", type=int, default=16)
    p.add_argument("--max-queue-delay-ms", type=float, default=0.0)
    p.add_argument("--max-queue", type=int, default=256, help="waiting requests before 'overloaded'")
    p.add_argument("--max-request-mb", type=float, default=16.0, help="request size limit (Restore: a state)")
    p.add_argument("--token", help=f"bearer token required on every call (default: ${TOKEN_ENV})")
    p.add_argument("--tls-cert", type=Path, help="PEM certificate for both front-ends (with --tls-key)")
    p.add_argument("--tls-key", type=Path)
    p.add_argument("--profile-dir", type=Path, help="write a torch profiler trace of a window of batches")
    p.add_argument("--profile-skip", type=int, default=2, help="batches skipped (then 1 warm-up)")
    p.add_argument("--profile-batches", type=int, default=20, help="batches in the profiled window")
    p.add_argument("--sync-timings", action="store_true", help="synchronize the device for timings")
    p.add_argument("--grace-s", type=float, default=30.0, help="drain time allowed on SIGTERM")
    args = p.parse_args(argv)
    if (args.tls_cert is None) != (args.tls_key is None):
        p.error("--tls-cert and --tls-key go together")
    if args.token is None:
        args.token = os.environ.get(TOKEN_ENV) or None
    return args


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("t2mem-serve: --device cuda: no CUDA device is available")
    return torch.device(name)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    allocator = tune_allocator()
    torch.set_num_threads(args.threads or default_threads())
    device = _device(args.device)
    try:
        policy = load(args.ckpt, device=device)
    except CheckpointError as err:
        print(f"t2mem-serve: {err}", file=sys.stderr)
        return 2
    try:
        store = SessionStore(
            Engine.state_spec(policy),
            policy.init_states(),
            StoreConfig(
                max_sessions=args.max_sessions,
                host_bytes=int(args.host_mb * _MIB),
                disk_bytes=int(args.disk_mb * _MIB),
                spill_dir=args.spill_dir,
                idle_ttl_s=args.idle_ttl_s,
            ),
        )
    except SessionError as err:
        print(f"t2mem-serve: session budget: {err}", file=sys.stderr)
        return 2
    try:
        metrics = ServerMetrics(store)
        try:
            trace = (
                TraceWindow(args.profile_dir, skip=args.profile_skip, batches=args.profile_batches)
                if args.profile_dir
                else None
            )
            config = EngineConfig(
                max_batch=args.max_batch,
                max_queue_delay_ms=args.max_queue_delay_ms,
                max_queue=args.max_queue,
                sync_timings=args.sync_timings,
            )
            engine = Engine(policy, store, config, metrics, trace=trace)
        except ValueError as err:
            print(f"t2mem-serve: {err}", file=sys.stderr)
            return 2
        n = sum(p.numel() for p in policy.parameters())
        info = engine.info
        print(
            f"t2mem-serve: model {info.model_name!r} from {args.ckpt} ({n:,} parameters, "
            f"{str(policy.dtype).removeprefix('torch.')}, {device}, {torch.get_num_threads()} threads; "
            f"{allocator})",
            flush=True,
        )
        print(f"t2mem-serve: memory writes: {policy.write_kernel()}", flush=True)
        ttl = f"{info.idle_ttl_s:g} s" if info.idle_ttl_s else "never"
        mib = info.state_bytes / _MIB
        print(
            f"t2mem-serve: fast state {info.state_bytes:,} B per episode ({mib:.2f} MiB); "
            f"budget {info.device_sessions} device + {info.host_sessions} host + {info.disk_sessions} disk "
            f"sessions; idle expiry {ttl}",
            flush=True,
        )
        print(
            f"t2mem-serve: batches of up to {config.max_batch}, "
            f"max queue delay {config.max_queue_delay_ms:g} ms, "
            f"queue bound {config.max_queue}"
            + (f"; profiling {args.profile_batches} batches into {args.profile_dir}" if trace else ""),
            flush=True,
        )
        return asyncio.run(_serve(args, engine, metrics))
    finally:
        store.close()


async def _serve(args: argparse.Namespace, engine: Engine, metrics: ServerMetrics) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    limits = Limits.for_state(int(args.max_request_mb * _MIB), engine.info.state_bytes)
    tls = TlsFiles(args.tls_cert, args.tls_key) if args.tls_cert else None
    token_note = "token required" if args.token else "no token"
    engine.start()
    grpc_fe = await start_grpc(
        engine, metrics, limits, host=args.host, port=args.grpc_port, token=args.token, tls=tls
    )
    http_fe = await start_http(
        build_app(engine, metrics, limits, args.token),
        host=args.host,
        port=args.http_port,
        tls=tls,
        grace_s=args.grace_s,
    )
    host = f"[{args.host}]" if ":" in args.host else args.host
    security = "tls" if tls else "insecure"
    print(f"t2mem-serve: grpc listening on {host}:{grpc_fe.port} ({security}, {token_note})")
    print(
        f"t2mem-serve: http listening on {'https' if tls else 'http'}://{host}:{http_fe.port} ({token_note})"
    )
    print("t2mem-serve: ready", flush=True)
    await stop.wait()
    print("t2mem-serve: draining: no new calls; finishing in-flight requests and writes", flush=True)
    await asyncio.gather(grpc_fe.stop(args.grace_s), http_fe.stop())
    await engine.drain()
    print("t2mem-serve: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
