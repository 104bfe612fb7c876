"""Per-episode fast state: a budgeted, tiered store (device slots, host memory, disk) with snapshots.

See ``sessions/README.md``. Entry point: ``SessionStore(spec, init, StoreConfig(...))``.
"""

from t2mem_sessions.batch import Batcher, StateBatch
from t2mem_sessions.budget import StoreConfig
from t2mem_sessions.errors import (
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
from t2mem_sessions.placement import Tier
from t2mem_sessions.pool import SlotPool, Staging, contiguous_range
from t2mem_sessions.session import Session, StepKind
from t2mem_sessions.snapshot import Snapshot, decode_snapshot, encode_snapshot
from t2mem_sessions.spec import StateSpec
from t2mem_sessions.store import SessionStore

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
