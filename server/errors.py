"""What the server reports when a call fails: anything raised while handling it, as a protocol error.

The protocol's codes, exception classes and their gRPC / HTTP statuses live in ``t2mem_protos.errors``;
the session store's errors are subclasses of them (``t2mem_sessions.errors``) and pass as they are.
This module maps the rest: the model's observation errors, the engine queue's refusals, and
anything unexpected (logged once per cause with its traceback, reported as ``internal`` without
server details).
"""

from __future__ import annotations

import logging

from t2mem.observation import ObservationError
from t2mem_protos.errors import ErrorCode, T2MemError, protocol_error
from t2mem_server.batching import QueueClosed, QueueFull

log = logging.getLogger("t2mem.server")

_LOGGED: set[tuple[str, str]] = set()  # causes of internal errors already logged with a traceback
_MAX_LOGGED = 256


def as_protocol_error(exc: BaseException) -> T2MemError:
    """The client-facing error for ``exc`` (unexpected exceptions are logged and become INTERNAL)."""
    if isinstance(exc, T2MemError):  # the protocol's, the session store's
        return exc
    if isinstance(exc, ObservationError):
        return protocol_error(ErrorCode.INVALID_ARGUMENT, str(exc), field="observation")
    log_internal(exc)
    return internal_error(exc)


def queue_refusal(refused: QueueFull | QueueClosed) -> T2MemError:
    """A request the engine's queue did not take: ``overloaded`` (retry in 1 s) or ``unavailable``."""
    if isinstance(refused, QueueClosed):
        return protocol_error(ErrorCode.UNAVAILABLE, "server: shutting down, accepting no new requests")
    return protocol_error(
        ErrorCode.OVERLOADED,
        f"queue: expected fewer than {refused.limit} waiting requests, got {refused.depth}; retry later",
        retry_after_s=1,
        field="queue",
        depth=refused.depth,
        limit=refused.limit,
    )


def internal_error(exc: BaseException) -> T2MemError:
    return protocol_error(ErrorCode.INTERNAL, f"internal error ({type(exc).__name__}); see the server log")


def log_internal(exc: BaseException, what: str = "internal error") -> None:
    """Log ``exc`` with its traceback once per (type, place), then as one line without it."""
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    where = f"{tb.tb_frame.f_code.co_filename}:{tb.tb_lineno}" if tb is not None else "?"
    cause = (type(exc).__name__, where)
    if cause in _LOGGED:
        log.warning("%s (%s at %s; traceback logged before)", what, cause[0], where)
        return
    if len(_LOGGED) < _MAX_LOGGED:
        _LOGGED.add(cause)
    log.error(what, exc_info=exc)
