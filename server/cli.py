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

This module is the configuration's one builder: ``server_config(argv)`` reads the command line
(``FLAGS``) and the environment (``$T2MEM_TOKEN``, ``$T2MEM_TOKEN_FILE``, ``$T2MEM_FUSED_WRITE``,
the usable cores, the host name, the snapshot key file) into a frozen ``ServerConfig``
(``t2mem_server.config``); ``t2mem_server.app`` builds and runs the server from it.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from pathlib import Path
from typing import Any

from t2mem.kernels.dispatch import ENV_MODE, parse_mode
from t2mem.runtime import usable_cpus
from t2mem_server.app import run
from t2mem_server.auth import BackoffConfig, TokenSource, is_loopback
from t2mem_server.config import (
    AuthConfig,
    FleetConfig,
    ModelConfig,
    NetworkConfig,
    ProfileConfig,
    ServerConfig,
)
from t2mem_server.engine import EngineConfig
from t2mem_server.frontend import TlsFiles
from t2mem_server.openpi_presets import PRESET_NAMES
from t2mem_server.recording import RecordConfig
from t2mem_server.replication import SNAPSHOT_EVERY, ReplicationConfig
from t2mem_sessions import SessionError, StoreConfig
from t2mem_sessions.budget import read_snapshot_key

DEFAULT_CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-unmask-frozen-vlm"  # bundled
TOKEN_ENV = "T2MEM_TOKEN"
TOKEN_FILE_ENV = "T2MEM_TOKEN_FILE"
_MIB = 1 << 20


def default_threads() -> int:
    """torch intra-op threads without ``--threads``: every core this process may use but one,
    which the front-ends keep (event loop, gRPC and HTTP I/O); at least 1. When inference takes
    every core, its OpenMP workers and the front-end threads contend: measured on a 2-core CPU
    with the bundled tiny checkpoint, an Act took 130 ms (p50) at 2 threads and 52 ms at 1."""
    return max(1, usable_cpus() - 1)


# The command line: (names, argparse options) per flag, in --help's order.
FLAGS: tuple[tuple[tuple[str, ...], dict[str, Any]], ...] = (
    (("--ckpt",), dict(type=Path, default=DEFAULT_CKPT, help="checkpoint directory (default: bundled)")),
    (("--host",), dict(default="127.0.0.1", help="address both front-ends bind (default 127.0.0.1)")),
    (("--http-port",), dict(type=int, default=8000, help="0: a free port")),
    (("--grpc-port",), dict(type=int, default=50051, help="0: a free port")),
    (("--openpi-port",), dict(type=int, help="serve openpi's WebSocket protocol here (0: a free port)")),
    (
        ("--openpi-preset",),
        dict(choices=PRESET_NAMES, default="native", help="openpi request keys (default native)"),
    ),
    (("--device",), dict(choices=("auto", "cpu", "cuda"), default="auto")),
    (
        ("--memory",),
        dict(
            choices=("on", "off"),
            default="on",
            help="on: T2Mem; off: pi0.5 from the same checkpoint (no memory interface; writes change "
            "nothing)",
        ),
    ),
    (
        ("--threads",),
        dict(type=int, help="torch intra-op threads (default: every usable core but one, at least 1)"),
    ),
    (
        ("--act-threads",),
        dict(
            type=int,
            help="on a CPU, Act batches may run on up to this many torch threads: per batch size the "
            "engine measures --threads and this while serving and keeps the faster (default: every "
            "usable core; --threads' value: no choice)",
        ),
    ),
    (("--max-sessions",), dict(type=int, default=64, help="episodes in the device slot pool")),
    (("--host-mb",), dict(type=float, default=0.0, help="host-memory tier for idle episodes (0: off)")),
    (("--disk-mb",), dict(type=float, default=0.0, help="spill-file tier (0: off; needs --spill-dir)")),
    (("--spill-dir",), dict(type=Path)),
    (("--idle-ttl-s",), dict(type=float, help="expire episodes idle this long (default: never)")),
    (
        ("--snapshot-key-file",),
        dict(
            type=Path,
            help="secret key (>= 16 bytes) for the snapshots' HMAC-SHA256 tag: Restore then accepts only "
            "snapshots made with it (default: no key, an unkeyed sha256 digest)",
        ),
    ),
    (("--max-batch",), dict(type=int, default=16)),
    (("--max-queue-delay-ms",), dict(type=float, default=0.0)),
    (
        ("--return-wait-ms",),
        dict(
            type=float,
            default=20.0,
            help="a batch waits up to this long for episodes just answered whose requests come back "
            "within it (robots sending back to back); 0: never",
        ),
    ),
    (("--max-queue",), dict(type=int, default=256, help="waiting requests before 'overloaded'")),
    (("--max-request-mb",), dict(type=float, default=16.0, help="request size limit (Restore: a state)")),
    (
        ("--token-file",),
        dict(
            type=Path,
            help="file of accepted bearer tokens, one per line ('#' comments; '<token> admin' may act "
            "on every episode, others only on their principal's; '<token> principal=NAME' shares "
            f"episodes between tokens); SIGHUP re-reads it (default: ${TOKEN_FILE_ENV})",
        ),
    ),
    (
        ("--token",),
        dict(
            help=f"one accepted bearer token (default: ${TOKEN_ENV}); visible to ps and container "
            "inspection: prefer --token-file",
        ),
    ),
    (
        ("--allow-unauthenticated",),
        dict(
            action="store_true",
            help="serve a non-loopback --host without a token (anyone who can reach the ports may call "
            "everything, Restore and SetWrites included)",
        ),
    ),
    (
        ("--auth-backoff-max-s",),
        dict(
            type=float,
            default=BackoffConfig.max_s,
            help="longest delay of a refused call from an address with repeated failures (0: none)",
        ),
    ),
    (("--tls-cert",), dict(type=Path, help="PEM certificate for both front-ends (with --tls-key)")),
    (("--tls-key",), dict(type=Path)),
    (("--profile-dir",), dict(type=Path, help="write a torch profiler trace of a window of batches")),
    (("--profile-skip",), dict(type=int, default=2, help="batches skipped (then 1 warm-up)")),
    (("--profile-batches",), dict(type=int, default=20, help="batches in the profiled window")),
    (("--sync-timings",), dict(action="store_true", help="synchronize the device for timings")),
    (("--grace-s",), dict(type=float, default=30.0, help="drain time allowed on SIGTERM")),
    (
        ("--health-grace-s",),
        dict(
            type=float,
            default=1.0,
            help="on SIGTERM, seconds gRPC health says NOT_SERVING and /readyz 503 before new calls are "
            "refused, so a balancer's probe moves traffic away first (0: a server with no balancer)",
        ),
    ),
    (
        ("--fused-write",),
        dict(
            help="serving write: auto (measured at start-up: the faster of the fused CPU kernel and the "
            "torch closed form per batch size), on (fused kernel), off (torch); default $T2MEM_FUSED_WRITE "
            "(0|1|auto), else auto",
        ),
    ),
    (
        ("--denoise-graphs",),
        dict(
            choices=("auto", "graph", "eager", "traced", "off"),
            default="auto",
            help="the denoise loop: graph (one CUDA graph per batch bucket 1, 2, 4, ... --max-batch, "
            "captured at start-up; CUDA only), eager (the same padded buckets, no graphs), traced "
            "(CPU: one TorchScript trace, a batch's rows split across the Act's threads), off "
            "(unpadded eager); auto: graph on CUDA, on a CPU traced where it matches the eager loop "
            "bit for bit and is not slower at start-up, else off",
        ),
    ),
    (
        ("--max-inflight-mb",),
        dict(
            type=float,
            help="request bytes handled at once over every front-end (default: 1/16 of the memory)",
        ),
    ),
    (
        ("--ready-file",),
        dict(
            type=Path,
            help="when ready, write the bound addresses here as JSON (pid, grpc/http/openpi host, port, tls)",
        ),
    ),
    (
        ("--parent-pid",),
        dict(
            type=int,
            help="drain and exit once this process, the server's parent, has exited (a launcher's "
            "crash leaves no server behind; t2mem_client.local_server passes it)",
        ),
    ),
    (
        ("--store",),
        dict(
            help="a fleet replica: write every episode through to this shared store (redis://HOST:PORT/DB, "
            "rediss://, unix://PATH) and restore episodes it does not hold from it "
            "(t2mem_server.replication)",
        ),
    ),
    (
        ("--store-every",),
        dict(
            type=int,
            default=1,
            help="with --store: store an episode every N committed steps (1: every step; larger: cheaper, "
            "but a replica's death then loses up to N-1 steps, which fails the episode); drain stores all",
        ),
    ),
    (
        ("--snapshot-every",),
        dict(
            type=int,
            default=SNAPSHOT_EVERY,
            help="with --store: a step stores its write record; a full snapshot every K records "
            f"(default {SNAPSHOT_EVERY}: the store's bytes per step and a restore's replay, README)",
        ),
    ),
    (
        ("--store-backlog-mb",),
        dict(
            type=float,
            default=512.0,
            help="with --store: refuse calls that store (overloaded) while this much waits to be written",
        ),
    ),
    (
        ("--store-wait-s",),
        dict(
            type=float,
            default=10.0,
            help="with --store: how long a call waits for its episode's last step to be stored "
            "(then overloaded)",
        ),
    ),
    (
        ("--replay-threads",),
        dict(
            type=int,
            default=None,
            help="with --store: threads of a restore's replay of the write log (default: every CPU "
            "this process may use; a restore is rare and delays the episode's next call)",
        ),
    ),
    (("--replica-id",), dict(help="this replica's name in the store's leases (default: host-pid)")),
    (
        ("--record",),
        dict(
            type=Path,
            help="record every served episode into this directory as a LeRobotDataset v3.0 (observations, "
            "actions, writes, interventions, timings, noise seeds; t2mem_server.recording); default: off",
        ),
    ),
    (
        ("--record-max-gb",),
        dict(
            type=float,
            default=10.0,
            help="with --record: at most this many GiB on disk; there recording pauses (later episodes are "
            "not recorded: t2mem_record_paused); 0: no bound",
        ),
    ),
    (
        ("--record-queue-mb",),
        dict(
            type=float,
            default=256.0,
            help="with --record: MiB of calls waiting for the writer; past it a call is not recorded (its "
            "episode is marked incomplete), never delayed",
        ),
    ),
    (
        ("--record-idle-s",),
        dict(type=float, default=600.0, help="with --record: an episode idle this long is finished"),
    ),
)  # fmt: skip


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line with the environment's defaults filled in (exits 2 on a usage error)."""
    p = argparse.ArgumentParser(prog="t2mem-serve", description="Serve a T2Mem checkpoint (gRPC and HTTP).")
    for names, options in FLAGS:
        p.add_argument(*names, **options)
    args = p.parse_args(argv)
    try:
        _check_flags(args)
        _environment_defaults(args)
        _check_exposure(args)
    except ValueError as err:
        p.error(str(err))
    return args


def _check_flags(args: argparse.Namespace) -> None:
    for flag in ("grace_s", "health_grace_s"):
        if not (value := getattr(args, flag)) >= 0:
            raise ValueError(f"--{flag.replace('_', '-')}: expected a number >= 0, got {value:g}")
    if args.store_every < 1:
        raise ValueError(f"--store-every: expected an integer >= 1, got {args.store_every}")
    for flag in ("threads", "act_threads"):
        if (value := getattr(args, flag)) is not None and value < 1:
            raise ValueError(f"--{flag.replace('_', '-')}: expected an integer >= 1, got {value}")
    if args.replay_threads is not None and args.replay_threads < 1:
        raise ValueError(f"--replay-threads: expected an integer >= 1, got {args.replay_threads}")
    if args.snapshot_every < 1:
        raise ValueError(f"--snapshot-every: expected an integer >= 1, got {args.snapshot_every}")
    if not args.store_backlog_mb > 0 or not args.store_wait_s > 0:
        got = f"{args.store_backlog_mb}, {args.store_wait_s}"
        raise ValueError(f"--store-backlog-mb, --store-wait-s: expected > 0, got {got}")
    if args.fused_write is not None:
        args.fused_write = parse_mode(args.fused_write, "--fused-write")
    else:
        args.fused_write = parse_mode(os.environ.get(ENV_MODE), f"${ENV_MODE}")
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ValueError("--tls-cert and --tls-key go together")
    if args.parent_pid is not None and args.parent_pid != os.getppid():
        raise ValueError(
            f"--parent-pid: expected this process's parent ({os.getppid()}), got {args.parent_pid}"
        )
    if args.token is not None and args.token_file is not None:
        raise ValueError("--token and --token-file: expected one of them, got both")


def _environment_defaults(args: argparse.Namespace) -> None:
    """The token file, else the token, from the environment when neither flag names one."""
    if args.token_file is None and args.token is None:
        env_file = os.environ.get(TOKEN_FILE_ENV)
        args.token_file = Path(env_file) if env_file else None
    args.token_origin = "--token" if args.token is not None else f"${TOKEN_ENV}"
    if args.token is None and args.token_file is None:
        args.token = os.environ.get(TOKEN_ENV) or None


def _check_exposure(args: argparse.Namespace) -> None:
    if args.auth_backoff_max_s < 0:
        raise ValueError(f"--auth-backoff-max-s: expected a number >= 0, got {args.auth_backoff_max_s:g}")
    if args.token is None and args.token_file is None and not args.allow_unauthenticated:
        if not is_loopback(args.host):
            raise ValueError(
                f"--host {args.host} is not a loopback address and no token is set: anyone who can reach "
                "the ports could call everything, Restore and SetWrites included. Either require a token "
                f"(--token-file PATH, or --token / ${TOKEN_ENV}) or pass --allow-unauthenticated to serve "
                "without one"
            )


def token_source(args: argparse.Namespace) -> TokenSource | None:
    """Where the accepted tokens come from: ``--token-file``, else ``--token`` / ``$T2MEM_TOKEN``,
    else None (no token). ``TokenError`` for an unusable token."""
    if args.token_file is not None:
        return TokenSource.from_file(args.token_file)
    if args.token is not None:
        return TokenSource.from_value(args.token, args.token_origin)
    return None


def server_config(argv: list[str] | None = None) -> ServerConfig:
    """The ``ServerConfig`` of a command line (and the environment). Exits 2 on a usage error;
    raises ``ValueError`` (``TokenError`` among them) for values no server can start with."""
    a = parse_args(argv)
    fleet = None
    if a.store is not None:
        replica_id = a.replica_id or f"{socket.gethostname()}-{os.getpid()}"
        replication = ReplicationConfig(
            every=a.store_every,
            snapshot_every=a.snapshot_every,
            max_backlog_bytes=round(a.store_backlog_mb * (1 << 20)),
            store_wait_s=a.store_wait_s,
            replay_threads=a.replay_threads,
        )
        fleet = FleetConfig(a.store, replica_id, replication)
    return ServerConfig(
        model=ModelConfig(
            a.ckpt, a.device, a.threads or default_threads(), a.fused_write, a.denoise_graphs, a.memory
        ),
        sessions=_sessions(a),
        engine=EngineConfig(
            max_batch=a.max_batch,
            max_queue_delay_ms=a.max_queue_delay_ms,
            return_wait_ms=a.return_wait_ms,
            act_threads=a.act_threads or usable_cpus(),
            max_queue=a.max_queue,
            sync_timings=a.sync_timings,
        ),
        network=_network(a),
        auth=AuthConfig(token_source(a), BackoffConfig(max_s=a.auth_backoff_max_s)),
        fleet=fleet,
        profile=ProfileConfig(a.profile_dir, a.profile_skip, a.profile_batches) if a.profile_dir else None,
        record=_record(a),
    )


def _record(a: argparse.Namespace) -> RecordConfig | None:
    """``--record``'s config (None: off); ``ValueError`` for a bound out of range."""
    if a.record is None:
        return None
    if a.record_max_gb < 0:
        raise ValueError(f"--record-max-gb: expected a number >= 0, got {a.record_max_gb:g}")
    max_bytes = int(a.record_max_gb * (1 << 30)) or None
    return RecordConfig(a.record, max_bytes, int(a.record_queue_mb * _MIB), a.record_idle_s)


def _sessions(a: argparse.Namespace) -> StoreConfig:
    """The session store's config; the snapshot key read from its file (``ValueError`` if it
    cannot be read or is short)."""
    try:
        key = read_snapshot_key(a.snapshot_key_file) if a.snapshot_key_file else None
    except SessionError as err:
        raise ValueError(f"session budget: {err}") from None
    return StoreConfig(
        max_sessions=a.max_sessions,
        host_bytes=int(a.host_mb * _MIB),
        disk_bytes=int(a.disk_mb * _MIB),
        spill_dir=a.spill_dir,
        idle_ttl_s=a.idle_ttl_s,
        snapshot_key=key,
    )


def _network(a: argparse.Namespace) -> NetworkConfig:
    return NetworkConfig(
        host=a.host,
        grpc_port=a.grpc_port,
        http_port=a.http_port,
        openpi_port=a.openpi_port,
        openpi_preset=a.openpi_preset,
        tls=TlsFiles(a.tls_cert, a.tls_key) if a.tls_cert else None,
        max_request_bytes=int(a.max_request_mb * _MIB),
        max_inflight_bytes=int(a.max_inflight_mb * _MIB) if a.max_inflight_mb else None,
        grace_s=a.grace_s,
        health_grace_s=a.health_grace_s,
        ready_file=a.ready_file,
        parent_pid=a.parent_pid,
    )


def main(argv: list[str] | None = None) -> int:
    try:
        config = server_config(argv)
    except ValueError as err:  # a token that cannot be used, an engine setting out of range
        print(f"t2mem-serve: {err}", file=sys.stderr)
        return 2
    return run(config)


if __name__ == "__main__":
    sys.exit(main())
