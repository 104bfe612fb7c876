"""Typed errors of the server and their gRPC / HTTP status codes (one table for both front-ends).

Every failure a client can see is a ``ServeError`` with a stable ``code`` (``ErrorCode``), a
message naming the field and what was expected, and JSON-safe ``details``. ``as_serve_error``
turns the session store's errors, wire-codec errors, observation errors and anything unexpected
into one. The table is written down in ``protos/README.md``.
"""

from __future__ import annotations

import enum
import logging
from typing import Any

import grpc

from client.wire import WireError
from sessions.errors import SessionError
from t2mem.observation import ObservationError

log = logging.getLogger("t2mem.server")


class ErrorCode(enum.Enum):
    """(stable name, gRPC status, HTTP status)."""

    INVALID_ARGUMENT = ("invalid_argument", grpc.StatusCode.INVALID_ARGUMENT, 422)
    PAYLOAD_TOO_LARGE = ("payload_too_large", grpc.StatusCode.INVALID_ARGUMENT, 413)
    UNSUPPORTED_MEDIA_TYPE = ("unsupported_media_type", grpc.StatusCode.INVALID_ARGUMENT, 415)
    NOT_FOUND = ("not_found", grpc.StatusCode.NOT_FOUND, 404)
    EXPIRED = ("expired", grpc.StatusCode.NOT_FOUND, 410)
    WRONG_STEP = ("wrong_step", grpc.StatusCode.FAILED_PRECONDITION, 409)
    OVERLOADED = ("overloaded", grpc.StatusCode.RESOURCE_EXHAUSTED, 503)
    SESSION_BUDGET = ("session_budget_exhausted", grpc.StatusCode.RESOURCE_EXHAUSTED, 507)
    UNAUTHENTICATED = ("unauthenticated", grpc.StatusCode.UNAUTHENTICATED, 401)
    UNAVAILABLE = ("unavailable", grpc.StatusCode.UNAVAILABLE, 503)
    INTERNAL = ("internal", grpc.StatusCode.INTERNAL, 500)

    @property
    def label(self) -> str:
        return self.value[0]

    @property
    def grpc_status(self) -> grpc.StatusCode:
        return self.value[1]

    @property
    def http_status(self) -> int:
        return self.value[2]


# gRPC trailing-metadata keys of an error.
CODE_KEY = "t2mem-error-code"
FIELD_KEY = "t2mem-error-field"
EXPECTED_STEP_KEY = "t2mem-expected-step"
RETRY_AFTER_KEY = "retry-after"

_SESSION_CODES = {
    "invalid_argument": ErrorCode.INVALID_ARGUMENT,
    "snapshot_mismatch": ErrorCode.INVALID_ARGUMENT,
    "not_found": ErrorCode.NOT_FOUND,
    "expired": ErrorCode.EXPIRED,
    "wrong_step": ErrorCode.WRONG_STEP,
    "resource_exhausted": ErrorCode.SESSION_BUDGET,
    "storage_error": ErrorCode.INTERNAL,
}


class ServeError(Exception):
    """A failure reported to the client: code, message (field + expected), JSON-safe details."""

    def __init__(
        self,
        code: ErrorCode,
        message: str,
        *,
        retry_after_s: int | None = None,
        **details: Any,
    ) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.retry_after_s = retry_after_s
        self.details = {k: _json_safe(v) for k, v in details.items()}

    def grpc_metadata(self) -> tuple[tuple[str, str], ...]:
        md = [(CODE_KEY, self.code.label)]
        if "field" in self.details:
            md.append((FIELD_KEY, str(self.details["field"])))
        if self.code is ErrorCode.WRONG_STEP and "expected" in self.details:
            md.append((EXPECTED_STEP_KEY, str(self.details["expected"])))
        if self.retry_after_s is not None:
            md.append((RETRY_AFTER_KEY, str(self.retry_after_s)))
        return tuple(md)

    def http_body(self) -> dict[str, Any]:
        return {"error": {"code": self.code.label, "message": self.message, "details": self.details}}

    def http_headers(self) -> dict[str, str]:
        headers = {}
        if self.retry_after_s is not None:
            headers["Retry-After"] = str(self.retry_after_s)
        if self.code is ErrorCode.UNAUTHENTICATED:
            headers["WWW-Authenticate"] = 'Bearer realm="t2mem"'
        return headers


def invalid(field: str, expected: str, got: object) -> ServeError:
    return ServeError(
        ErrorCode.INVALID_ARGUMENT, f"{field}: expected {expected}, got {got}", field=field, expected=expected
    )


def as_serve_error(exc: BaseException) -> ServeError:
    """The client-facing error for ``exc`` (unexpected exceptions are logged and become INTERNAL)."""
    if isinstance(exc, ServeError):
        return exc
    if isinstance(exc, WireError):
        return ServeError(
            ErrorCode.INVALID_ARGUMENT, str(exc), field=exc.field, expected=exc.expected, got=exc.got
        )
    if isinstance(exc, ObservationError):
        return ServeError(ErrorCode.INVALID_ARGUMENT, str(exc), field="observation")
    if isinstance(exc, SessionError):
        code = _SESSION_CODES.get(exc.code, ErrorCode.INTERNAL)
        if exc.code == "snapshot_mismatch":
            return ServeError(code, f"data: {exc.message}", field="data", **exc.details)
        return ServeError(code, exc.message, **exc.details)
    log.error("internal error", exc_info=exc)
    return ServeError(ErrorCode.INTERNAL, f"internal error ({type(exc).__name__}); see the server log")


def _json_safe(value: Any) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    return repr(value)
