"""Store configuration and the per-tier capacities (in episodes) that follow from its budgets."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from t2mem_sessions.errors import InvalidArgument
from t2mem_sessions.host import plan_chunks
from t2mem_sessions.snapshot import MIN_KEY_BYTES
from t2mem_sessions.spec import StateSpec


@dataclass(frozen=True)
class StoreConfig:
    """Budgets of the three tiers and the idle TTL.

    Device tier: ``min(max_sessions, device_bytes // spec.nbytes)`` slots (at least one of the two).
    Host tier: ``host_bytes`` of host memory (pinned when the device is CUDA), including one
    transfer-reserve buffer; 0 disables it. Disk tier: ``disk_bytes`` of spill files under
    ``spill_dir``; 0 disables it; needs the host tier. ``idle_ttl_s``: None keeps idle episodes
    forever; otherwise an episode with no request in flight or queued for longer than that
    expires. An expired ID answers ``Expired`` (not ``NotFound``) for ``expired_retention_ttls``
    TTLs, at most ``max_expired_ids`` IDs (the oldest are forgotten first).

    ``snapshot_key``: secret bytes (at least 16) for the snapshots' HMAC-SHA256 integrity tag;
    None: a plain sha256 digest. Never shown in the config's repr.
    """

    max_sessions: int | None = None
    device_bytes: int | None = None
    host_bytes: int = 0
    disk_bytes: int = 0
    spill_dir: str | os.PathLike[str] | None = None
    idle_ttl_s: float | None = None
    preallocate_host: bool = False
    expired_retention_ttls: float = 10.0
    max_expired_ids: int = 65_536
    snapshot_key: bytes | None = field(default=None, repr=False)


@dataclass(frozen=True)
class Capacities:
    """Episodes each tier may hold (host excludes the transfer reserve) and the host chunk plan."""

    device_slots: int
    host_chunks: tuple[int, ...]
    host_capacity: int
    disk_capacity: int


def capacities(spec: StateSpec, config: StoreConfig) -> Capacities:
    """Turn byte budgets into episode counts; raise ``InvalidArgument`` naming a budget that cannot work."""
    device_slots = _device_slots(spec, config)
    chunks: tuple[int, ...] = ()
    host_capacity = 0
    if config.host_bytes:
        chunks = tuple(plan_chunks(spec.nbytes, config.host_bytes, pinned=spec.device.type == "cuda"))
        if sum(chunks) < 2:
            raise InvalidArgument(
                "host_bytes",
                f"0 or room for 2 states of {spec.nbytes} B (one is the transfer reserve)",
                config.host_bytes,
            )
        host_capacity = sum(chunks) - 1
    disk_capacity = 0
    if config.disk_bytes:
        disk_capacity = config.disk_bytes // spec.nbytes
        if disk_capacity < 1:
            raise InvalidArgument(
                "disk_bytes", f"0 or at least one state ({spec.nbytes} B)", config.disk_bytes
            )
        if host_capacity == 0:
            raise InvalidArgument("host_bytes", "a host tier when disk_bytes > 0 (spills pass through it)", 0)
        if config.spill_dir is None:
            raise InvalidArgument("spill_dir", "a directory when disk_bytes > 0", None)
    if config.idle_ttl_s is not None and not config.idle_ttl_s > 0:
        raise InvalidArgument("idle_ttl_s", "None or a positive number of seconds", config.idle_ttl_s)
    if not config.expired_retention_ttls > 1:
        raise InvalidArgument(
            "expired_retention_ttls",
            "a number of TTLs > 1 (expiry outlives one TTL)",
            config.expired_retention_ttls,
        )
    if isinstance(config.max_expired_ids, bool) or not (
        isinstance(config.max_expired_ids, int) and config.max_expired_ids >= 1
    ):
        raise InvalidArgument("max_expired_ids", "an integer >= 1", config.max_expired_ids)
    key = config.snapshot_key
    if key is not None and (not isinstance(key, bytes) or len(key) < MIN_KEY_BYTES):
        got = f"{len(key)} bytes" if isinstance(key, bytes) else type(key).__name__
        raise InvalidArgument("snapshot_key", f"None or at least {MIN_KEY_BYTES} bytes", got)
    return Capacities(device_slots, chunks, host_capacity, disk_capacity)


def _device_slots(spec: StateSpec, config: StoreConfig) -> int:
    limits = []
    if config.max_sessions is not None:
        limits.append(config.max_sessions)
    if config.device_bytes is not None:
        limits.append(config.device_bytes // spec.nbytes)
    if not limits:
        raise InvalidArgument("max_sessions", "max_sessions and/or device_bytes", None)
    slots = min(limits)
    if slots < 1:
        raise InvalidArgument(
            "max_sessions / device_bytes", f"room for at least one state ({spec.nbytes} B)", slots
        )
    return slots


def read_snapshot_key(path: str | os.PathLike[str]) -> bytes:
    """The snapshot key in the file at ``path`` (surrounding whitespace stripped; >= 16 bytes)."""
    try:
        with open(path, "rb") as f:
            key = f.read(1 << 16).strip()
    except OSError as exc:
        raise InvalidArgument(
            "snapshot_key_file", "a readable file", exc.strerror or type(exc).__name__
        ) from None
    if len(key) < MIN_KEY_BYTES:
        raise InvalidArgument(
            "snapshot_key_file", f"a key of at least {MIN_KEY_BYTES} bytes", f"{len(key)} bytes"
        )
    return key
