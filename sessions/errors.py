"""Typed errors of the session store.

Every error derives from ``SessionError`` and carries a stable ``code`` string, which the server
maps to gRPC / HTTP status codes, and a ``details`` dict with the fields named in the message.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar


class SessionError(Exception):
    """Base class. ``code`` is stable; ``details`` holds the structured fields of the message."""

    code: ClassVar[str] = "session_error"

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        self.message = message
        self.details = details


class InvalidArgument(SessionError):
    """A caller-supplied value is malformed: names the field, what was expected and what came."""

    code = "invalid_argument"

    def __init__(self, field: str, expected: str, got: object) -> None:
        super().__init__(
            f"{field}: expected {expected}, got {got!r}", field=field, expected=expected, got=got
        )
        self.field = field


class NotFound(SessionError):
    """No episode with this ID (never reset, or ended)."""

    code = "not_found"

    def __init__(self, episode_id: str) -> None:
        super().__init__(
            f"episode_id: no episode {episode_id!r} (expected an ID passed to reset and not yet ended)",
            episode_id=episode_id,
        )
        self.episode_id = episode_id


class WrongStep(SessionError):
    """A request's step is neither the expected step nor a repeat of the last completed one."""

    code = "wrong_step"

    def __init__(self, episode_id: str, expected: int, got: object) -> None:
        super().__init__(
            f"step: episode {episode_id!r} expected step {expected}"
            f"{f' (or {expected - 1} to repeat)' if expected > 0 else ''}, got {got!r}",
            episode_id=episode_id,
            expected=expected,
            got=got,
        )
        self.episode_id = episode_id
        self.expected = expected
        self.got = got


class Expired(SessionError):
    """The episode was idle longer than the store's TTL; its state has been freed."""

    code = "expired"

    def __init__(self, episode_id: str, ttl_s: float) -> None:
        super().__init__(
            f"episode_id: episode {episode_id!r} expired after more than {ttl_s:g} s idle "
            "(its state was freed; reset it to start again)",
            episode_id=episode_id,
            ttl_s=ttl_s,
        )
        self.episode_id = episode_id


class ResourceExhausted(SessionError):
    """No room for another state on a tier: names the tier, its capacity and how many are busy."""

    code = "resource_exhausted"

    def __init__(self, tier: str, capacity: int, capacity_bytes: int, busy: int, reason: str) -> None:
        super().__init__(
            f"{tier} tier: {reason} (capacity {capacity} episodes = {capacity_bytes / 2**20:.1f} MiB, "
            f"{busy} busy)",
            tier=tier,
            capacity=capacity,
            capacity_bytes=capacity_bytes,
            busy=busy,
        )
        self.tier = tier
        self.capacity = capacity
        self.busy = busy


class SnapshotMismatch(SessionError):
    """A snapshot does not fit this store: lists every field that differs (expected vs. got)."""

    code = "snapshot_mismatch"

    def __init__(self, differences: Sequence[tuple[str, object, object]]) -> None:
        text = "; ".join(f"{name}: expected {exp!r}, got {got!r}" for name, exp, got in differences)
        super().__init__(f"snapshot does not match this store: {text}", differences=list(differences))
        self.differences = list(differences)


class InvalidSnapshot(SnapshotMismatch):
    """Snapshot bytes that are damaged or hostile: malformed structure, a failed integrity check,
    non-finite values, bookkeeping out of range, or a cached reply this model could not have sent.

    A ``SnapshotMismatch`` (same code, so the server answers ``invalid_argument`` on ``data``);
    ``part`` names what is wrong (``format``, ``header``, ``integrity``, ``layers.3.w1``,
    ``next_step``, ``reply``, ...).
    """

    def __init__(self, part: str, expected: str, got: str) -> None:
        SessionError.__init__(
            self,
            f"snapshot refused: {part}: expected {expected}, got {got}",
            differences=[(part, expected, got)],
            part=part,
        )
        self.differences = [(part, expected, got)]
        self.part = part


class StorageError(SessionError):
    """The disk tier failed (a spill file could not be written or read back); the episode stays
    where it was. The message names the operation and the OS's reason, never a server path."""

    code = "storage_error"

    def __init__(self, operation: str, reason: str) -> None:
        super().__init__(f"disk tier: {operation} failed ({reason})", tier="disk", operation=operation)
        self.operation = operation
