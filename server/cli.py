"""``t2mem-serve``: one model, one engine, gRPC and HTTP front-ends; drains on SIGTERM.

    t2mem-serve [--ckpt DIR] [--http-port 8000] [--grpc-port 50051] [--device auto|cpu|cuda]
                [--max-sessions N] [--max-batch N] [--max-queue-delay-ms X] [--token-file F]
                [--profile-dir D] [--denoise-graphs auto|graph|eager|off] ...  (``--help`` lists all)

Without ``--ckpt`` it serves the bundled default checkpoint. Port 0 picks a free port; the
bound ports are printed (``grpc listening on HOST:PORT``, ``http listening on URL``), then
``ready``. SIGTERM or SIGINT: both front-ends stop accepting, in-flight requests and pending
writes finish, then the process exits 0.

A ``--host`` other than loopback needs a token (``--token-file``, ``--token``, ``$T2MEM_TOKEN``)
or an explicit ``--allow-unauthenticated``; otherwise the process exits 2 before loading anything.
SIGHUP re-reads the token file (``t2mem_server.auth``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import socket
import sys
import threading
from pathlib import Path

import torch
from redis.exceptions import RedisError

from t2mem.checkpoint import CheckpointError, load
from t2mem.graphs import buckets_up_to
from t2mem.graphs import install as install_denoiser
from t2mem.kernels.dispatch import ENV_MODE, parse_mode
from t2mem.runtime import require_device, resolve_device, tune_allocator
from t2mem_server.audit import AuditLog
from t2mem_server.auth import Authenticator, BackoffConfig, TokenError, TokenSource, is_loopback
from t2mem_server.calls import CallTable
from t2mem_server.engine import Engine, EngineConfig
from t2mem_server.frontend import Limits, TlsFiles
from t2mem_server.grpc_service import start_grpc
from t2mem_server.http_app import build_app, start_http
from t2mem_server.metrics import ServerMetrics
from t2mem_server.openpi_presets import PRESET_NAMES, ObservationMap, PresetError, shapes_from_metadata
from t2mem_server.openpi_ws import start_openpi
from t2mem_server.profiling import TraceWindow
from t2mem_server.replication import Replication, ReplicationConfig
from t2mem_server.shared_store import SharedStore
from t2mem_sessions import SessionError, SessionStore, StoreConfig
from t2mem_sessions.budget import read_snapshot_key

DEFAULT_CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-unmask"
TOKEN_ENV = "T2MEM_TOKEN"
TOKEN_FILE_ENV = "T2MEM_TOKEN_FILE"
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
    p.add_argument("--openpi-port", type=int, help="serve openpi's WebSocket protocol here (0: a free port)")
    p.add_argument(
        "--openpi-preset", choices=PRESET_NAMES, default="native", help="openpi request keys (default native)"
    )
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument(
        "--memory",
        choices=("on", "off"),
        default="on",
        help="on: T2Mem; off: pi0.5 from the same checkpoint (no memory interface; writes change nothing)",
    )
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
    p.add_argument(
        "--snapshot-key-file",
        type=Path,
        help="secret key (>= 16 bytes) for the snapshots' HMAC-SHA256 tag: Restore then accepts only "
        "snapshots made with it (default: no key, an unkeyed sha256 digest)",
    )
    p.add_argument("--max-batch", type=int, default=16)
    p.add_argument("--max-queue-delay-ms", type=float, default=0.0)
    p.add_argument("--max-queue", type=int, default=256, help="waiting requests before 'overloaded'")
    p.add_argument("--max-request-mb", type=float, default=16.0, help="request size limit (Restore: a state)")
    p.add_argument(
        "--token-file",
        type=Path,
        help="file of accepted bearer tokens, one per line ('#' comments); SIGHUP re-reads it "
        f"(default: ${TOKEN_FILE_ENV})",
    )
    p.add_argument(
        "--token",
        help=f"one accepted bearer token (default: ${TOKEN_ENV}); visible to ps and container "
        "inspection: prefer --token-file",
    )
    p.add_argument(
        "--allow-unauthenticated",
        action="store_true",
        help="serve a non-loopback --host without a token (anyone who can reach the ports may call "
        "everything, Restore and SetWrites included)",
    )
    p.add_argument(
        "--auth-backoff-max-s",
        type=float,
        default=BackoffConfig.max_s,
        help="longest delay of a refused call from an address with repeated failures (0: none)",
    )
    p.add_argument("--tls-cert", type=Path, help="PEM certificate for both front-ends (with --tls-key)")
    p.add_argument("--tls-key", type=Path)
    p.add_argument("--profile-dir", type=Path, help="write a torch profiler trace of a window of batches")
    p.add_argument("--profile-skip", type=int, default=2, help="batches skipped (then 1 warm-up)")
    p.add_argument("--profile-batches", type=int, default=20, help="batches in the profiled window")
    p.add_argument("--sync-timings", action="store_true", help="synchronize the device for timings")
    p.add_argument("--grace-s", type=float, default=30.0, help="drain time allowed on SIGTERM")
    p.add_argument(
        "--fused-write",
        help="serving write: auto (measured at start-up: the faster of the fused CPU kernel and the "
        "torch closed form per batch size), on (fused kernel), off (torch); default $T2MEM_FUSED_WRITE "
        "(0|1|auto), else auto",
    )
    p.add_argument(
        "--denoise-graphs",
        choices=("auto", "graph", "eager", "off"),
        default="auto",
        help="the denoise loop: graph (one CUDA graph per batch bucket 1, 2, 4, ... --max-batch, captured "
        "at start-up; CUDA only), eager (the same padded buckets, no graphs), off (unpadded); auto: graph "
        "on CUDA, off elsewhere",
    )
    p.add_argument(
        "--max-inflight-mb",
        type=float,
        help="request bytes handled at once over every front-end (default: 1/16 of the memory)",
    )
    p.add_argument(
        "--ready-file",
        type=Path,
        help="when ready, write the bound addresses here as JSON (pid, grpc/http/openpi host, port, tls)",
    )
    p.add_argument(
        "--store",
        help="a fleet replica: write every episode through to this shared store (redis://HOST:PORT/DB, "
        "rediss://, unix://PATH) and restore episodes it does not hold from it (t2mem_server.replication)",
    )
    p.add_argument(
        "--store-every",
        type=int,
        default=1,
        help="with --store: store an episode every N committed steps (1: every step; larger: cheaper, "
        "but a replica's death then loses up to N-1 steps, which fails the episode); drain stores all",
    )
    p.add_argument("--replica-id", help="this replica's name in the store's leases (default: host-pid)")
    args = p.parse_args(argv)
    if args.store_every < 1:
        p.error(f"--store-every: expected an integer >= 1, got {args.store_every}")
    try:
        if args.fused_write is not None:
            args.fused_write = parse_mode(args.fused_write, "--fused-write")
        else:
            args.fused_write = parse_mode(os.environ.get(ENV_MODE), f"${ENV_MODE}")
    except ValueError as err:
        p.error(str(err))
    if (args.tls_cert is None) != (args.tls_key is None):
        p.error("--tls-cert and --tls-key go together")
    if args.token is not None and args.token_file is not None:
        p.error("--token and --token-file: expected one of them, got both")
    if args.token_file is None and args.token is None:
        env_file = os.environ.get(TOKEN_FILE_ENV)
        args.token_file = Path(env_file) if env_file else None
    args.token_origin = "--token" if args.token is not None else f"${TOKEN_ENV}"
    if args.token is None and args.token_file is None:
        args.token = os.environ.get(TOKEN_ENV) or None
    if args.auth_backoff_max_s < 0:
        p.error(f"--auth-backoff-max-s: expected a number >= 0, got {args.auth_backoff_max_s:g}")
    if args.token is None and args.token_file is None and not args.allow_unauthenticated:
        if not is_loopback(args.host):
            p.error(
                f"--host {args.host} is not a loopback address and no token is set: anyone who can reach "
                "the ports could call everything, Restore and SetWrites included. Either require a token "
                f"(--token-file PATH, or --token / ${TOKEN_ENV}) or pass --allow-unauthenticated to serve "
                "without one"
            )
    return args


def token_source(args: argparse.Namespace) -> TokenSource | None:
    """Where the accepted tokens come from: ``--token-file``, else ``--token`` / ``$T2MEM_TOKEN``,
    else None (no token). ``TokenError`` for an unusable token."""
    if args.token_file is not None:
        return TokenSource.from_file(args.token_file)
    if args.token is not None:
        return TokenSource.from_value(args.token, args.token_origin)
    return None


def _security_lines(args: argparse.Namespace, auth: Authenticator | None) -> list[str]:
    """What the start-up prints about authentication (fingerprints only, never a token)."""
    if auth is None:
        if is_loopback(args.host):
            return ["auth: no token (loopback only)"]
        return [
            f"WARNING: --allow-unauthenticated: serving {args.host} (not loopback) without a token; anyone "
            "who can reach the ports can call everything, Restore and SetWrites included"
        ]
    source = auth.source
    lines = [f"auth: {auth.tokens.describe()} from {source.origin}"]
    if source.path is not None:
        lines[0] += "; SIGHUP re-reads it"
    else:
        lines[0] += " (visible to ps and container inspection; --token-file is not)"
    lines += [
        f"WARNING: token {fp} is short: use long random tokens (openssl rand -hex 32)"
        for fp in auth.tokens.short()
    ]
    return lines


def _log_security_events() -> None:
    """Refusal (``t2mem.auth``) and audit (``t2mem.audit``) lines to stderr, one per event."""
    for name in ("t2mem.auth", "t2mem.audit"):
        logger = logging.getLogger(name)
        if not logger.handlers:
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(logging.Formatter("t2mem-serve: %(name)s: %(message)s"))
            logger.addHandler(handler)
            logger.setLevel(logging.INFO)
            logger.propagate = False


def _device(name: str) -> torch.device:
    if (why := require_device(name)) is not None:
        raise SystemExit(f"t2mem-serve: {why}")
    return resolve_device(name)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        source = token_source(args)
        auth = (
            Authenticator(source, backoff=BackoffConfig(max_s=args.auth_backoff_max_s))
            if source is not None
            else None
        )
    except TokenError as err:
        print(f"t2mem-serve: {err}", file=sys.stderr)
        return 2
    _log_security_events()
    signal.signal(signal.SIGHUP, _hup_during_start)  # not fatal while the model loads
    allocator = tune_allocator()
    torch.set_num_threads(args.threads or default_threads())
    device = _device(args.device)
    if args.denoise_graphs == "graph" and device.type != "cuda":
        print(
            f"t2mem-serve: --denoise-graphs graph: CUDA graphs need --device cuda, got {device}",
            file=sys.stderr,
        )
        return 2
    try:
        policy = load(args.ckpt, device=device, memory=args.memory)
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
                snapshot_key=read_snapshot_key(args.snapshot_key_file) if args.snapshot_key_file else None,
            ),
        )
    except SessionError as err:
        print(f"t2mem-serve: session budget: {err}", file=sys.stderr)
        return 2
    try:
        metrics = ServerMetrics(store)
        if auth is not None:
            auth.counter = metrics
        try:
            trace = (
                TraceWindow(args.profile_dir, skip=args.profile_skip, batches=args.profile_batches)
                if args.profile_dir
                else None
            )
            config = EngineConfig(
                # half the prediction horizon, at most the default 32 (a pi0.5 import predicts 10
                # to 50 actions)
                execution_horizon=min(EngineConfig.execution_horizon, max(1, policy.cfg.horizon // 2)),
                max_batch=args.max_batch,
                max_queue_delay_ms=args.max_queue_delay_ms,
                max_queue=args.max_queue,
                sync_timings=args.sync_timings,
            )
            engine = Engine(policy, store, config, metrics, trace=trace)
        except ValueError as err:
            print(f"t2mem-serve: {err}", file=sys.stderr)
            return 2
        if args.store is not None:
            try:
                engine.replication = _replication(args, store, metrics)
            except (ValueError, OSError, RedisError) as err:
                print(f"t2mem-serve: --store {args.store}: {err}", file=sys.stderr)
                return 2
        n = sum(p.numel() for p in policy.parameters())
        info = engine.info
        print(
            f"t2mem-serve: model {info.model_name!r} from {args.ckpt}, memory {args.memory} "
            f"({n:,} parameters, "
            f"{str(policy.dtype).removeprefix('torch.')}, {device}, {torch.get_num_threads()} threads; "
            f"{allocator})",
            flush=True,
        )
        policy.plan_writes(args.fused_write, max_batch=args.max_batch)  # measured here, before ready
        print(f"t2mem-serve: memory writes: {policy.write_kernel()}", flush=True)
        metrics.set_write_plan(policy.write_plan.as_dict())
        print(f"t2mem-serve: denoise loop: {_install_denoiser(policy, args)}", flush=True)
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
        return asyncio.run(_serve(args, engine, metrics, auth))
    finally:
        store.close()


async def _serve(
    args: argparse.Namespace, engine: Engine, metrics: ServerMetrics, auth: Authenticator | None = None
) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    loop.add_signal_handler(signal.SIGHUP, _reload_tokens, auth)
    if _HUP_PENDING.is_set():  # a rotation while the model loaded
        _HUP_PENDING.clear()
        _reload_tokens(auth)
    limits = Limits.for_state(int(args.max_request_mb * _MIB), engine.info.state_bytes)
    tls = TlsFiles(args.tls_cert, args.tls_key) if args.tls_cert else None
    token_note = "token required" if auth is not None else "no token"
    for line in _security_lines(args, auth):
        out = sys.stderr if line.startswith("WARNING") else sys.stdout
        print(f"t2mem-serve: {line}", file=out, flush=True)
    inflight = int(args.max_inflight_mb * _MIB) if args.max_inflight_mb else None
    table = CallTable(engine, limits, metrics, max_inflight_bytes=inflight, audit=AuditLog(auth))
    try:
        openpi_map = ObservationMap(args.openpi_preset, shapes_from_metadata(table.metadata_fields))
    except PresetError as err:
        print(f"t2mem-serve: {err}", file=sys.stderr)
        return 2
    engine.start()
    grpc_fe = await start_grpc(table, metrics, host=args.host, port=args.grpc_port, auth=auth, tls=tls)
    http_fe = await start_http(
        build_app(table, metrics, auth),
        host=args.host,
        port=args.http_port,
        tls=tls,
        grace_s=args.grace_s,
    )
    openpi_fe = None
    if args.openpi_port is not None:
        openpi_fe = await start_openpi(
            table, metrics, openpi_map, host=args.host, port=args.openpi_port, auth=auth, tls=tls
        )
    host = f"[{args.host}]" if ":" in args.host else args.host
    security = "tls" if tls else "insecure"
    print(f"t2mem-serve: grpc listening on {host}:{grpc_fe.port} ({security}, {token_note})")
    print(
        f"t2mem-serve: http listening on {'https' if tls else 'http'}://{host}:{http_fe.port} ({token_note})"
    )
    if openpi_fe is not None:
        ws = f"{'wss' if tls else 'ws'}://{host}:{openpi_fe.port}"
        print(f"t2mem-serve: openpi listening on {ws} (preset {openpi_map.describe()}; {token_note})")
    print(
        f"t2mem-serve: at most {table.budget.limit / _MIB:.0f} MiB of requests in flight "
        f"(larger floods: overloaded)",
        flush=True,
    )
    openpi_ready = {}
    if openpi_fe is not None:
        openpi_ready["openpi"] = {"host": args.host, "port": openpi_fe.port, "tls": tls is not None}
        openpi_ready["openpi"]["preset"] = args.openpi_preset
    if args.ready_file is not None:
        write_ready_file(
            args.ready_file,
            {
                "pid": os.getpid(),
                "grpc": {"host": args.host, "port": grpc_fe.port, "tls": tls is not None},
                "http": {"host": args.host, "port": http_fe.port, "tls": tls is not None},
                **openpi_ready,
            },
        )
    print("t2mem-serve: ready", flush=True)
    await stop.wait()
    print("t2mem-serve: draining: no new calls; finishing in-flight requests and writes", flush=True)
    table.stop_accepting()  # new calls: unavailable; health NOT_SERVING for a grace, then closed
    openpi_stop = [openpi_fe.stop(args.grace_s)] if openpi_fe is not None else []
    await asyncio.gather(grpc_fe.stop(args.grace_s), http_fe.stop(), *openpi_stop)
    await engine.drain()
    if engine.replication is not None:
        stored = await asyncio.to_thread(engine.replication.drain)
        print(f"t2mem-serve: stored {stored} episodes with unstored steps; every write done", flush=True)
    print("t2mem-serve: stopped", flush=True)
    return 0


def _replication(args: argparse.Namespace, store: SessionStore, metrics: ServerMetrics) -> Replication:
    """The write-through to ``--store`` (checked reachable now, before the replica is ready)."""
    replica_id = args.replica_id or f"{socket.gethostname()}-{os.getpid()}"
    shared = SharedStore(args.store, replica_id)
    shared.ping()
    every = args.store_every
    print(f"t2mem-serve: replica {replica_id!r}: episodes stored in {args.store} every {every} steps")
    return Replication(shared, store, ReplicationConfig(every=args.store_every), registry=metrics.registry)


def _install_denoiser(policy, args: argparse.Namespace) -> str:
    """``--denoise-graphs``: set the policy's denoise loop and warm its buckets up (capturing
    the CUDA graphs) before the server is ready; returns what the start-up prints."""
    buckets = buckets_up_to(args.max_batch)
    graphs = install_denoiser(policy, args.denoise_graphs, buckets)
    if graphs is None:
        why = " (CUDA graphs need a CUDA device; no warm-up)" if args.denoise_graphs == "auto" else ""
        return f"eager, unpadded{why}"
    warm = graphs.last_warm_up_ms
    return f"{graphs.summary()}; warm-up ms per bucket: " + ", ".join(
        f"{b}: {ms:.1f}" for b, ms in warm.items()
    )


def write_ready_file(path: Path, info: dict) -> None:
    """``info`` as JSON at ``path``, atomically (a reader sees the whole file or none)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(info, sort_keys=True) + "\n")
    os.replace(tmp, path)


_HUP_PENDING = threading.Event()


def _hup_during_start(signum: int, frame: object) -> None:
    """SIGHUP before the server runs: remembered, acted on once ``_serve`` takes the signal over."""
    _HUP_PENDING.set()


def _reload_tokens(auth: Authenticator | None) -> None:
    """SIGHUP: re-read the token file (calls in flight keep going; later calls see the new set)."""
    try:
        line = auth.reload() if auth is not None else "no tokens: nothing to reload"
    except Exception as err:  # a signal handler must not take the server down
        line = f"token reload failed ({type(err).__name__}); the previous tokens stay"
    print(f"t2mem-serve: {line}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
