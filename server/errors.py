"""What the server reports when a call fails: anything raised while handling it, as a protocol error.

The protocol's codes, exception classes and their gRPC / HTTP statuses live in ``t2mem_protos.errors``;
this module only maps the server's own failures onto them: the session store's typed errors, the
model's observation errors, and anything unexpected (logged once per cause with its traceback,
reported as ``internal`` without server details).
"""

from __future__ import annotations

import logging

from t2mem.observation import ObservationError
from t2mem_protos.errors import ErrorCode, T2MemError, protocol_error
from t2mem_sessions.errors import SessionError

log = logging.getLogger("t2mem.server")

# The session store's error codes (t2mem_sessions.errors) as protocol errors.
SESSION_CODES: dict[str, ErrorCode] = {
    "invalid_argument": ErrorCode.INVALID_ARGUMENT,
    "snapshot_mismatch": ErrorCode.INVALID_ARGUMENT,
    "not_found": ErrorCode.NOT_FOUND,
    "expired": ErrorCode.EXPIRED,
    "wrong_step": ErrorCode.WRONG_STEP,
    "resource_exhausted": ErrorCode.SESSION_BUDGET,
    "storage_error": ErrorCode.UNAVAILABLE,  # the disk tier failed; the episode stays where it was
}
_LOGGED: set[tuple[str, str]] = set()  # causes of internal errors already logged with a traceback
_MAX_LOGGED = 256


def as_protocol_error(exc: BaseException) -> T2MemError:
    """The client-facing error for ``exc`` (unexpected exceptions are logged and become INTERNAL)."""
    if isinstance(exc, T2MemError):
        return exc
    if isinstance(exc, ObservationError):
        return protocol_error(ErrorCode.INVALID_ARGUMENT, str(exc), field="observation")
    if isinstance(exc, SessionError):
        code = SESSION_CODES.get(exc.code, ErrorCode.INTERNAL)
        if exc.code == "snapshot_mismatch":
            return protocol_error(code, f"data: {exc.message}", **{"field": "data", **exc.details})
        return protocol_error(code, exc.message, **exc.details)
    log_internal(exc)
    return internal_error(exc)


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
