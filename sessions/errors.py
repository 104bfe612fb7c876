"""Typed errors of the session store.

Every error derives from ``SessionError`` and from the protocol's error class of its code
(``t2mem_protos.errors``): ``NotFound`` is an ``EpisodeNotFound``, ``StorageError`` an
``Unavailable``, and so on, so its ``code`` is an ``ErrorCode`` and a front-end sends it as it is.
``details`` holds the fields named in the message.

    class                 code                         protocol class
    InvalidArgument       invalid_argument             InvalidArgument
    SnapshotMismatch      invalid_argument (``data``)  InvalidArgument
    InvalidSnapshot       invalid_argument (``data``)  InvalidArgument
    NotFound              not_found                    EpisodeNotFound
    Expired               expired                      EpisodeExpired
    WrongStep             wrong_step                   WrongStep
    ResourceExhausted     session_budget_exhausted     SessionBudgetExhausted
    StorageError          unavailable                  Unavailable
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from t2mem_protos import errors as protocol
from t2mem_protos.errors import T2MemError


class SessionError(T2MemError):
    """Base class of the store's errors; each is also the protocol error class of its code."""

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message, details)


class InvalidArgument(SessionError, protocol.InvalidArgument):
    """A caller-supplied value is malformed: names the field, what was expected and what came."""

    def __init__(self, field: str, expected: str, got: object) -> None:
        super().__init__(
            f"{field}: expected {expected}, got {got!r}", field=field, expected=expected, got=got
        )


class NotFound(SessionError, protocol.EpisodeNotFound):
    """No episode with this ID (never reset, or ended)."""

    def __init__(self, episode_id: str) -> None:
        super().__init__(
            f"episode_id: no episode {episode_id!r} (expected an ID passed to reset and not yet ended)",
            episode_id=episode_id,
        )
        self.episode_id = episode_id


class WrongStep(SessionError, protocol.WrongStep):
    """A request's step is neither the expected step nor a repeat of the last completed one."""

    def __init__(self, episode_id: str, expected: int, got: object) -> None:
        super().__init__(
            f"step: episode {episode_id!r} expected step {expected}"
            f"{f' (or {expected - 1} to repeat)' if expected > 0 else ''}, got {got!r}",
            episode_id=episode_id,
            expected=expected,
            got=got,
        )
        self.episode_id = episode_id  # ``expected`` is the protocol class's (from ``details``)
        self.got = got


class Expired(SessionError, protocol.EpisodeExpired):
    """The episode was idle longer than the store's TTL; its state has been freed."""

    def __init__(self, episode_id: str, ttl_s: float) -> None:
        super().__init__(
            f"episode_id: episode {episode_id!r} expired after more than {ttl_s:g} s idle "
            "(its state was freed; reset it to start again)",
            episode_id=episode_id,
            ttl_s=ttl_s,
        )
        self.episode_id = episode_id


class ResourceExhausted(SessionError, protocol.SessionBudgetExhausted):
    """No room for another state on a tier: names the tier, its capacity and how many are busy."""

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


class SnapshotMismatch(SessionError, protocol.InvalidArgument):
    """A snapshot does not fit this store: lists every field that differs (expected vs. got).

    Its field is ``data`` (the snapshot bytes handed to ``import_snapshot``, and Restore's field)."""

    def __init__(self, differences: Sequence[tuple[str, object, object]]) -> None:
        text = "; ".join(f"{name}: expected {exp!r}, got {got!r}" for name, exp, got in differences)
        super().__init__(
            f"data: snapshot does not match this store: {text}", field="data", differences=list(differences)
        )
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
            f"data: snapshot refused: {part}: expected {expected}, got {got}",
            field="data",
            differences=[(part, expected, got)],
            part=part,
        )
        self.differences = [(part, expected, got)]
        self.part = part


class StorageError(SessionError, protocol.Unavailable):
    """The disk tier failed (a spill file could not be written or read back); the episode stays
    where it was. The message names the operation and the OS's reason, never a server path."""

    def __init__(self, operation: str, reason: str) -> None:
        super().__init__(f"disk tier: {operation} failed ({reason})", tier="disk", operation=operation)
        self.operation = operation
