"""Per-episode fast state: a budgeted, tiered store (device slots, host memory, disk) with snapshots.

See ``sessions/README.md``. Entry point: ``SessionStore(spec, init, StoreConfig(...))``.
"""

from sessions.batch import Batcher, StateBatch
from sessions.budget import StoreConfig
from sessions.errors import (
    Expired,
    InvalidArgument,
    InvalidSnapshot,
    NotFound,
    ResourceExhausted,
    SessionError,
    SnapshotMismatch,
    StorageError,
    WrongStep,
)
from sessions.placement import Tier
from sessions.pool import SlotPool, Staging, contiguous_range
from sessions.session import Session, StepKind
from sessions.snapshot import Snapshot, decode_snapshot, encode_snapshot
from sessions.spec import StateSpec
from sessions.store import SessionStore

__all__ = [
    "Batcher",
    "StateBatch",
    "Expired",
    "InvalidArgument",
    "InvalidSnapshot",
    "NotFound",
    "ResourceExhausted",
    "SessionError",
    "SessionStore",
    "Session",
    "SlotPool",
    "Snapshot",
    "SnapshotMismatch",
    "Staging",
    "StateSpec",
    "StepKind",
    "StorageError",
    "StoreConfig",
    "Tier",
    "WrongStep",
    "contiguous_range",
    "decode_snapshot",
    "encode_snapshot",
]
