"""The composition root: ``build_server(config)`` builds every part of a ``t2mem-serve`` process
from its ``ServerConfig`` and wires them through their constructors; ``Server.serve`` runs them.

    tokens                     read first: an unusable token file stops the start before the model
    policy                     the checkpoint on its device, torch threads set
    reply cache                the model's cached-reply format (``t2mem_server.replies``)
    session store   <- policy's fast-state spec and W0, the reply cache's check
    metrics         <- session store
    authenticator   <- tokens, metrics (its refusal counter)
    replica         <- session store, metrics (a fleet replica's write-through; else none)
    write plan, denoise loop   measured and warmed up on the policy before the server is ready
    recorder        <- the policy's shapes, the checkpoint's digest, metrics, authenticator
                       (``--record``: its directory opened and checked; else none)
    engine          <- policy, session store, reply cache, limits, metrics, replica, trace
    call runner     <- engine, the model's observation rules, limits, metrics, audit log, recorder
    front-ends      <- call runner, metrics, authenticator (gRPC, HTTP, openpi WebSocket)

Nothing is set on a built part from outside. ``run(config)`` is ``t2mem-serve``'s body: build,
serve until SIGTERM / SIGINT, drain, exit status (2: a server that cannot start).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import torch
from redis.exceptions import RedisError

from t2mem.checkpoint import CheckpointError, load
from t2mem.graphs import buckets_up_to
from t2mem.graphs import install as install_denoiser
from t2mem.policy import T2MemPolicy
from t2mem.runtime import freeze_long_lived_objects, require_device, resolve_device, tune_allocator
from t2mem_server.audit import AuditLog
from t2mem_server.auth import Authenticator, TokenError, TokenSet, is_loopback
from t2mem_server.calls import CallRunner
from t2mem_server.config import (
    AuthConfig,
    FleetConfig,
    ModelConfig,
    ProfileConfig,
    ServerConfig,
)
from t2mem_server.engine import Engine
from t2mem_server.frontend import Limits
from t2mem_server.grpc_service import GrpcFrontend, start_grpc
from t2mem_server.hooks import LOCAL, NO_RECORDER, NO_TRACE, BatchTrace
from t2mem_server.http_app import HttpFrontend, build_app, start_http
from t2mem_server.metadata import config_fingerprint, metadata_fields, server_version
from t2mem_server.metrics import ServerMetrics
from t2mem_server.observations import ObservationRules
from t2mem_server.openpi_presets import ObservationMap, PresetError, shapes_from_metadata
from t2mem_server.openpi_ws import OpenpiFrontend, start_openpi
from t2mem_server.profiling import TraceWindow
from t2mem_server.recorded import RecordSpec
from t2mem_server.recording import Recorder, RecordingError, checkpoint_digest, principal_name
from t2mem_server.replication import Replication
from t2mem_server.replies import ReplyCache
from t2mem_server.shared_store import SharedStore
from t2mem_server.write_replay import WriteReplay, record_mib
from t2mem_sessions import SessionError, SessionStore, StoreConfig

_MIB = 1 << 20


class StartupError(Exception):
    """A server that cannot start; the message is for the operator (``t2mem-serve`` exits 2)."""


def run(config: ServerConfig) -> int:
    """Build the server, serve until SIGTERM / SIGINT, drain; the process's exit status."""
    try:
        server = build_server(config)
    except StartupError as err:
        print(f"t2mem-serve: {err}", file=sys.stderr)
        return 2
    freeze_long_lived_objects()  # the modules and the model: no collector pass walks them again
    try:
        return asyncio.run(server.serve())
    finally:
        server.close()


def build_server(config: ServerConfig) -> Server:
    """Every part of the server, built from ``config`` (the module docstring's order); prints what
    the start-up prints. ``StartupError`` for a part that cannot be built."""
    tokens = _tokens(config.auth)
    _log_events()
    signal.signal(signal.SIGHUP, _hup_during_start)  # not fatal while the model loads
    allocator = tune_allocator()
    torch.set_num_threads(config.model.threads)
    policy, device = _load_policy(config.model)
    replies = ReplyCache.for_model(policy.cfg)
    store = _session_store(policy, config.sessions, replies)
    try:
        metrics = ServerMetrics(store)
        auth = _authenticator(config.auth, tokens, metrics)
        trace = _trace(config.profile)
        fleet = config.fleet
        replication = _replication(fleet, store, metrics, policy) if fleet is not None else None
        _announce_model(policy, config.model.ckpt, device, allocator)
        _prepare_policy(policy, config, metrics)
        recorder = _recorder(config, policy, device, metrics, auth) if config.record is not None else None
        limits = Limits.for_state(config.network.max_request_bytes, store.spec.nbytes)
        engine = Engine(
            policy, store, config.engine, metrics,
            replies=replies, limits=limits, replica=replication or LOCAL, trace=trace,
        )  # fmt: skip
        _announce_engine(engine, config)
        rules = ObservationRules.for_policy(policy)
        inflight = config.network.max_inflight_bytes
        runner = CallRunner(
            engine, rules, limits, metrics,
            max_inflight_bytes=inflight, audit=AuditLog(auth), recorder=recorder or NO_RECORDER,
            principals=auth.principal if auth is not None else None,
        )  # fmt: skip
        openpi_map = _openpi_map(config.network.openpi_preset, engine)
    except BaseException:
        store.close()
        raise
    return Server(config, store, engine, runner, metrics, auth, replication, openpi_map, recorder)


def _authenticator(auth: AuthConfig, tokens: TokenSet | None, metrics: ServerMetrics) -> Authenticator | None:
    """The token check (None where the server runs without tokens)."""
    if tokens is None:
        return None
    return Authenticator(auth.source, tokens=tokens, counter=metrics, backoff=auth.backoff)


def _tokens(auth: AuthConfig) -> TokenSet | None:
    try:
        return auth.source.load() if auth.source is not None else None
    except TokenError as err:
        raise StartupError(str(err)) from None


def _load_policy(model: ModelConfig) -> tuple[T2MemPolicy, torch.device]:
    """The checkpoint on its device (checked before anything is loaded)."""
    if (why := require_device(model.device)) is not None:
        raise SystemExit(f"t2mem-serve: {why}")
    device = resolve_device(model.device)
    if model.denoise_graphs == "graph" and device.type != "cuda":
        raise StartupError(f"--denoise-graphs graph: CUDA graphs need --device cuda, got {device}")
    try:
        return load(model.ckpt, device=device, memory=model.memory), device
    except CheckpointError as err:
        raise StartupError(str(err)) from None


def _session_store(policy: T2MemPolicy, sessions: StoreConfig, replies: ReplyCache) -> SessionStore:
    spec, init = Engine.state_spec(policy), policy.init_states()
    try:
        return SessionStore(spec, init, sessions, reply_check=replies.check)
    except SessionError as err:
        raise StartupError(f"session budget: {err}") from None


def _trace(profile: ProfileConfig | None) -> BatchTrace:
    if profile is None:
        return NO_TRACE
    try:
        return TraceWindow(profile.directory, skip=profile.skip, batches=profile.batches)
    except ValueError as err:
        raise StartupError(str(err)) from None


def _replication(
    fleet: FleetConfig, store: SessionStore, metrics: ServerMetrics, policy: T2MemPolicy
) -> Replication:
    """The write-through to the fleet's store (checked reachable now, before the replica is ready)."""
    try:
        shared = SharedStore(fleet.store, fleet.replica_id, timeout_s=fleet.replication.store_timeout_s)
        shared.ping()
        config = fleet.replication
        replay = WriteReplay(policy, threads=config.replay_threads)
        replication = Replication(shared, store, config, registry=metrics.registry, replay=replay)
        if replication.logged:
            record, k = record_mib(store.spec, policy.cfg.memory.num_tokens), config.snapshot_every
            how = (
                f"a write record per step ({record:.2f} MiB), a snapshot "
                f"({store.spec.nbytes / _MIB:.2f} MiB) "
                f"every {k} records; a restore replays up to {k - 1} records "
                f"({replay.measure_ms():.1f} ms each, {replay.threads} threads)"
            )
        else:
            how = f"a snapshot every {config.every} steps"
        where = f"{fleet.store} ({shared.server()})"
        print(f"t2mem-serve: replica {fleet.replica_id!r}: episodes stored in {where}: {how}")
        return replication
    except (ValueError, OSError, RedisError) as err:
        raise StartupError(f"--store {fleet.store}: {err}") from None


def _recorder(
    config: ServerConfig, policy: T2MemPolicy, device: torch.device, metrics: ServerMetrics,
    auth: Authenticator | None,
) -> Recorder:  # fmt: skip
    """``--record``: the recording hook, its directory opened (and checked to fit this model)."""
    record, cfg = config.record, policy.cfg
    spec = RecordSpec(tuple(cfg.cameras), (), cfg.proprio_dim, cfg.action_dim, cfg.horizon)
    serving = {
        "server_version": server_version(), "model": cfg.name, "memory": config.model.memory,
        "device": str(device), "threads": torch.get_num_threads(), "max_batch": config.engine.max_batch,
        "denoise_graphs": config.model.denoise_graphs, "write_plan": policy.write_plan.as_dict(),
    }  # fmt: skip
    digest = checkpoint_digest(config.model.ckpt)
    source = {"t2mem/checkpoint": digest, "t2mem/model_fingerprint": config_fingerprint(policy)}
    try:
        recorder = Recorder(
            record, spec, {**source, "t2mem/serving": serving},
            principal=principal_name(auth), registry=metrics.registry,
        )  # fmt: skip
    except (RecordingError, OSError) as err:
        raise StartupError(f"--record {record.directory}: {err}") from None
    bound = (
        f"at most {record.max_bytes / (1 << 30):g} GiB, then recording pauses"
        if record.max_bytes
        else "no bound"
    )
    dropped = recorder.dataset.dropped_partial
    print(
        f"t2mem-serve: recording every episode into {record.directory} as a LeRobotDataset v3.0 "
        f"({recorder.dataset.totals.episodes} there; {bound}; checkpoint {digest[:19]}"
        + (f"; {dropped} partial episode(s) of an earlier process dropped" if dropped else "")
        + ")",
        flush=True,
    )
    return recorder


def _prepare_policy(policy: T2MemPolicy, config: ServerConfig, metrics: ServerMetrics) -> None:
    """The serving write chosen (measured under auto) and the denoise loop warmed up, before ready."""
    max_batch = config.engine.max_batch
    policy.plan_writes(config.model.fused_write, max_batch=max_batch)
    print(f"t2mem-serve: memory writes: {policy.write_kernel()}", flush=True)
    metrics.set_write_plan(policy.write_plan.as_dict())
    print(
        "t2mem-serve: denoise loop: "
        + install_denoise_loop(policy, config.model.denoise_graphs, max_batch, _most_act_threads(config)),
        flush=True,
    )


def _most_act_threads(config: ServerConfig) -> int:
    """The most torch threads an Act batch may run on (``--threads``, or ``--act-threads`` above it)."""
    return max(config.model.threads, config.engine.act_threads or 0)


def install_denoise_loop(policy: T2MemPolicy, mode: str, max_batch: int, workers: int | None = None) -> str:
    """``--denoise-graphs``: set the policy's denoise loop and warm its buckets up (capturing
    the CUDA graphs) before the server is ready; returns what the start-up prints. ``workers``:
    the traced loop splits a batch over up to this many threads (the Act's most threads)."""
    graphs = install_denoiser(policy, mode, buckets_up_to(max_batch), workers=workers)
    if graphs is None:
        why = " (auto: the traced loop failed its check or was slower; see the log)" if mode == "auto" else ""
        return f"eager, unpadded{why}"
    warm = graphs.last_warm_up_ms
    per = "rows" if graphs.mode == "traced" else "bucket"
    return f"{graphs.summary()}; warm-up ms per {per}: " + ", ".join(
        f"{b}: {ms:.1f}" for b, ms in warm.items()
    )


def _openpi_map(preset: str, engine: Engine) -> ObservationMap:
    try:
        return ObservationMap(preset, shapes_from_metadata(metadata_fields(engine.served)))
    except PresetError as err:
        raise StartupError(str(err)) from None


def _announce_model(policy: T2MemPolicy, ckpt: Path, device: torch.device, allocator: str) -> None:
    n = sum(p.numel() for p in policy.parameters())
    dtype = str(policy.dtype).removeprefix("torch.")
    memory = "on" if policy.memory_on else "off"
    print(
        f"t2mem-serve: model {policy.cfg.name!r} from {ckpt}, memory {memory} ({n:,} parameters, "
        f"{dtype}, {device}, "
        f"{torch.get_num_threads()} threads; {allocator})",
        flush=True,
    )


def _act_threads_note(engine: Engine) -> str:
    options = engine.runner.act_threads.options
    if len(options) == 1:
        return f"Act batches on {options[0]} torch threads"
    return f"Act batches on {' or '.join(map(str, options))} torch threads, measured per batch size"


def _announce_engine(engine: Engine, config: ServerConfig) -> None:
    nbytes, budget, ec = engine.served.state_bytes, engine.served.session_budget, config.engine
    ttl = f"{budget.idle_ttl_s:g} s" if budget.idle_ttl_s else "never"
    print(
        f"t2mem-serve: fast state {nbytes:,} B per episode ({nbytes / _MIB:.2f} MiB); "
        f"budget {budget.device_sessions} device + {budget.host_sessions} host + {budget.disk_sessions} disk "
        f"sessions; idle expiry {ttl}",
        flush=True,
    )
    profile = config.profile
    print(
        f"t2mem-serve: batches of up to {ec.max_batch}, max queue delay {ec.max_queue_delay_ms:g} ms, "
        f"waiting up to {ec.return_wait_ms:g} ms for episodes that send again at once, "
        f"queue bound {ec.max_queue}; "
        + _act_threads_note(engine)
        + (f"; profiling {profile.batches} batches into {profile.directory}" if profile else ""),
        flush=True,
    )


# ---------------------------------------------------------------------------------------------
# Serving


@dataclass
class Frontends:
    grpc: GrpcFrontend
    http: HttpFrontend
    openpi: OpenpiFrontend | None


@dataclass
class Server:
    """A built server: its parts, wired (``build_server``)."""

    config: ServerConfig
    store: SessionStore
    engine: Engine
    runner: CallRunner
    metrics: ServerMetrics
    auth: Authenticator | None
    replication: Replication | None
    openpi_map: ObservationMap
    recorder: Recorder | None = None

    async def serve(self) -> int:
        """Serve until SIGTERM / SIGINT, then drain (module docstring of ``t2mem_server.cli``)."""
        stop = _take_signals(self.auth)
        parent = self.config.network.parent_pid
        watch = asyncio.create_task(_stop_when_orphaned(parent, stop)) if parent is not None else None
        for line in security_lines(self.config.network.host, self.auth):
            out = sys.stderr if line.startswith("WARNING") else sys.stdout
            print(f"t2mem-serve: {line}", file=out, flush=True)
        if self.recorder is not None:
            self.recorder.start()
        self.engine.start()
        fronts = await self._start_frontends()
        self._announce(fronts)
        print("t2mem-serve: ready", flush=True)
        await stop.wait()
        if watch is not None:
            watch.cancel()
        await self._drain(fronts)
        return 0

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        self.store.close()

    async def _start_frontends(self) -> Frontends:
        net, tls = self.config.network, self.config.network.tls
        grpc_fe = await start_grpc(
            self.runner, self.metrics, host=net.host, port=net.grpc_port, auth=self.auth, tls=tls
        )
        app = build_app(self.runner, self.metrics, self.auth)
        http_fe = await start_http(app, host=net.host, port=net.http_port, tls=tls, grace_s=net.grace_s)
        openpi_fe = None
        if net.openpi_port is not None:
            openpi_fe = await start_openpi(
                self.runner,
                self.metrics,
                self.openpi_map,
                host=net.host,
                port=net.openpi_port,
                auth=self.auth,
                tls=tls,
            )
        return Frontends(grpc_fe, http_fe, openpi_fe)

    def _announce(self, fronts: Frontends) -> None:
        """The listening lines, the in-flight budget, the ready file."""
        net = self.config.network
        host = f"[{net.host}]" if ":" in net.host else net.host
        tls, token_note = net.tls is not None, "token required" if self.auth is not None else "no token"
        security, scheme = ("tls", "https") if tls else ("insecure", "http")
        print(f"t2mem-serve: grpc listening on {host}:{fronts.grpc.port} ({security}, {token_note})")
        print(f"t2mem-serve: http listening on {scheme}://{host}:{fronts.http.port} ({token_note})")
        if fronts.openpi is not None:
            ws = f"{'wss' if tls else 'ws'}://{host}:{fronts.openpi.port}"
            print(
                f"t2mem-serve: openpi listening on {ws} (preset {self.openpi_map.describe()}; {token_note})"
            )
        limit = self.runner.budget.limit / _MIB
        print(
            f"t2mem-serve: at most {limit:.0f} MiB of requests in flight (larger floods: overloaded)",
            flush=True,
        )
        if net.ready_file is not None:
            write_ready_file(net.ready_file, self._ready(fronts))

    def _ready(self, fronts: Frontends) -> dict:
        net, tls = self.config.network, self.config.network.tls is not None
        info = {
            "pid": os.getpid(),
            "grpc": {"host": net.host, "port": fronts.grpc.port, "tls": tls},
            "http": {"host": net.host, "port": fronts.http.port, "tls": tls},
        }
        if fronts.openpi is not None:
            info["openpi"] = {
                "host": net.host,
                "port": fronts.openpi.port,
                "tls": tls,
                "preset": net.openpi_preset,
            }
        return info

    async def _drain(self, fronts: Frontends) -> None:
        grace_s, health_grace_s = self.config.network.grace_s, self.config.network.health_grace_s
        print("t2mem-serve: draining: no new calls; finishing in-flight requests and writes", flush=True)
        self.runner.stop_accepting()  # new calls: unavailable; health NOT_SERVING for a grace, then closed
        openpi_stop = [fronts.openpi.stop(grace_s)] if fronts.openpi is not None else []
        await asyncio.gather(
            fronts.grpc.stop(grace_s, health_grace_s), fronts.http.stop(health_grace_s), *openpi_stop
        )
        await self.engine.drain()
        if self.replication is not None:
            stored = await asyncio.to_thread(self.replication.drain)
            print(f"t2mem-serve: stored {stored} episodes with unstored steps; every write done", flush=True)
        if self.recorder is not None:
            written = await asyncio.to_thread(self.recorder.close)
            print(
                f"t2mem-serve: recorded {written} episodes into {self.recorder.config.directory}", flush=True
            )
        print("t2mem-serve: stopped", flush=True)


def security_lines(host: str, auth: Authenticator | None) -> list[str]:
    """What the start-up prints about authentication (fingerprints only, never a token)."""
    if auth is None:
        if is_loopback(host):
            return ["auth: no token (loopback only)"]
        return [
            f"WARNING: --allow-unauthenticated: serving {host} (not loopback) without a token; anyone "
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


def write_ready_file(path: Path, info: dict) -> None:
    """``info`` as JSON at ``path``, atomically (a reader sees the whole file or none)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(info, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _log_events() -> None:
    """Refusal (``t2mem.auth``), audit (``t2mem.audit``), recording (``t2mem.record``) and engine
    (``t2mem.engine``: the Act threads chosen) lines to stderr, one per event."""
    for name in ("t2mem.auth", "t2mem.audit", "t2mem.record", "t2mem.engine"):
        logger = logging.getLogger(name)
        if not logger.handlers:
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(logging.Formatter("t2mem-serve: %(name)s: %(message)s"))
            logger.addHandler(handler)
            logger.setLevel(logging.INFO)
            logger.propagate = False


def _take_signals(auth: Authenticator | None) -> asyncio.Event:
    """SIGTERM / SIGINT set the returned event; SIGHUP re-reads the tokens (also one that came
    while the model loaded)."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    loop.add_signal_handler(signal.SIGHUP, _reload_tokens, auth)
    if _HUP_PENDING.is_set():  # a rotation while the model loaded
        _HUP_PENDING.clear()
        _reload_tokens(auth)
    return stop


_HUP_PENDING = threading.Event()
_PARENT_POLL_S = 0.5


async def _stop_when_orphaned(parent_pid: int, stop: asyncio.Event) -> None:
    """Set ``stop`` (the drain SIGTERM starts) once ``parent_pid`` is no longer this process's
    parent: it exited and the process was handed to another (``--parent-pid``)."""
    while os.getppid() == parent_pid:
        await asyncio.sleep(_PARENT_POLL_S)
    stop.set()
    with contextlib.suppress(OSError):  # the parent may have held the other end of stdout
        print(f"t2mem-serve: parent process {parent_pid} exited; draining", flush=True)


def _hup_during_start(signum: int, frame: object) -> None:
    """SIGHUP before the server runs: remembered, acted on once ``serve`` takes the signal over."""
    _HUP_PENDING.set()


def _reload_tokens(auth: Authenticator | None) -> None:
    """SIGHUP: re-read the token file (calls in flight keep going; later calls see the new set)."""
    try:
        line = auth.reload() if auth is not None else "no tokens: nothing to reload"
    except Exception as err:  # a signal handler must not take the server down
        line = f"token reload failed ({type(err).__name__}); the previous tokens stay"
    print(f"t2mem-serve: {line}", flush=True)
