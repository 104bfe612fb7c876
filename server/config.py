"""The configuration of a ``t2mem-serve`` process: one frozen ``ServerConfig`` of frozen parts.

``t2mem_server.cli.server_config`` builds it from the command line and the environment (the only
place either is read); ``t2mem_server.app.build_server`` builds every part of the server from it.
Each part is the configuration of one component:

    model     the checkpoint, device, threads, the serving write and the denoise loop
    sessions  the session store's budgets, idle expiry and snapshot key (``StoreConfig``)
    engine    batching and queueing (``EngineConfig``)
    network   addresses, ports, TLS, request limits, the openpi port, drain time, ready file
    auth      where the accepted tokens come from, the backoff of refused calls
    fleet     a fleet replica's shared store (None: a single server)
    profile   a profiler window over batches (None: no profiling)
    record    where served episodes are recorded, and its bounds (None: recording off)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from t2mem_server.auth import BackoffConfig, TokenSource
from t2mem_server.engine import EngineConfig
from t2mem_server.frontend import TlsFiles
from t2mem_server.recording import RecordConfig
from t2mem_server.replication import ReplicationConfig
from t2mem_sessions import StoreConfig

_MIB = 1 << 20


@dataclass(frozen=True)
class ModelConfig:
    ckpt: Path
    device: str = "auto"  # "auto" | "cpu" | "cuda"
    threads: int = 1  # torch intra-op threads (t2mem-serve: every usable core but one)
    fused_write: str = "auto"  # the serving write: "auto" (measured) | "on" | "off"
    denoise_graphs: str = "auto"  # "auto" | "graph" | "eager" | "off"
    memory: str = "on"  # "on": T2Mem; "off": pi0.5 from the same weights (t2mem.policy.MEMORY_MODES)


@dataclass(frozen=True)
class NetworkConfig:
    host: str = "127.0.0.1"  # every front-end binds it
    grpc_port: int = 50051  # 0: a free port
    http_port: int = 8000
    openpi_port: int | None = None  # None: no openpi front-end
    openpi_preset: str = "native"
    tls: TlsFiles | None = None
    max_request_bytes: int = 16 * _MIB  # Restore: a state more (``Limits.for_state``)
    max_inflight_bytes: int | None = None  # None: a sixteenth of the memory
    grace_s: float = 30.0  # drain time on SIGTERM
    health_grace_s: float = 1.0  # health / readiness say draining this long before calls are refused
    ready_file: Path | None = None
    parent_pid: int | None = None  # drain and exit once this parent process has exited


@dataclass(frozen=True)
class AuthConfig:
    source: TokenSource | None = None  # None: no token (loopback, or --allow-unauthenticated)
    backoff: BackoffConfig = field(default_factory=BackoffConfig)


@dataclass(frozen=True)
class FleetConfig:
    store: str  # redis://HOST:PORT/DB, rediss://, unix://PATH
    replica_id: str
    replication: ReplicationConfig = field(default_factory=ReplicationConfig)


@dataclass(frozen=True)
class ProfileConfig:
    directory: Path
    skip: int = 2  # batches skipped (then 1 warm-up)
    batches: int = 20  # batches recorded


@dataclass(frozen=True)
class ServerConfig:
    model: ModelConfig
    sessions: StoreConfig = field(default_factory=lambda: StoreConfig(max_sessions=64))
    engine: EngineConfig = field(default_factory=EngineConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    fleet: FleetConfig | None = None
    profile: ProfileConfig | None = None
    record: RecordConfig | None = None
