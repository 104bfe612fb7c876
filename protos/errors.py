"""The protocol's errors: one code table, one exception class per code, both transports' mappings.

Every failure a client can see has a stable code (``ErrorCode``: its name on the wire, its gRPC
status and its HTTP status), a message naming the field and what was expected, and JSON-safe
``details``. The server raises these classes; the client SDK raises the same classes when a call
fails, rebuilt from the gRPC trailing metadata (``grpc_error``) or the HTTP error body
(``http_error``). The table is written down in ``protos/README.md``.

``Unavailable``, ``Overloaded`` and ``DeadlineExceeded`` are the failures a client retries (the
request did not take effect, or a repeat of its step is answered from the server's cache).
"""

from __future__ import annotations

import enum
import json
from collections.abc import Mapping
from typing import Any, ClassVar

import grpc


class ErrorCode(str, enum.Enum):
    """An error's name on the wire (the enum's value: ``ErrorCode.WRONG_STEP == "wrong_step"``),
    with its gRPC and HTTP statuses."""

    INVALID_ARGUMENT = "invalid_argument"
    PAYLOAD_TOO_LARGE = "payload_too_large"
    UNSUPPORTED_MEDIA_TYPE = "unsupported_media_type"
    NOT_FOUND = "not_found"
    EXPIRED = "expired"
    WRONG_STEP = "wrong_step"
    OUT_OF_RANGE = "out_of_range"
    OVERLOADED = "overloaded"
    SESSION_BUDGET = "session_budget_exhausted"
    UNAUTHENTICATED = "unauthenticated"
    UNAVAILABLE = "unavailable"
    STATE_UNUSABLE = "state_unusable"
    DEADLINE_EXCEEDED = "deadline_exceeded"
    INTERNAL = "internal"

    def __str__(self) -> str:
        return self.value

    @property
    def label(self) -> str:
        return self.value

    @property
    def grpc_status(self) -> grpc.StatusCode:
        return _STATUSES[self][0]

    @property
    def http_status(self) -> int:
        return _STATUSES[self][1]


_STATUSES: dict[ErrorCode, tuple[grpc.StatusCode, int]] = {
    ErrorCode.INVALID_ARGUMENT: (grpc.StatusCode.INVALID_ARGUMENT, 422),
    ErrorCode.PAYLOAD_TOO_LARGE: (grpc.StatusCode.INVALID_ARGUMENT, 413),
    ErrorCode.UNSUPPORTED_MEDIA_TYPE: (grpc.StatusCode.INVALID_ARGUMENT, 415),
    ErrorCode.NOT_FOUND: (grpc.StatusCode.NOT_FOUND, 404),
    ErrorCode.EXPIRED: (grpc.StatusCode.NOT_FOUND, 410),
    ErrorCode.WRONG_STEP: (grpc.StatusCode.FAILED_PRECONDITION, 409),
    ErrorCode.OUT_OF_RANGE: (grpc.StatusCode.OUT_OF_RANGE, 422),
    ErrorCode.OVERLOADED: (grpc.StatusCode.RESOURCE_EXHAUSTED, 503),
    ErrorCode.SESSION_BUDGET: (grpc.StatusCode.RESOURCE_EXHAUSTED, 507),
    ErrorCode.UNAUTHENTICATED: (grpc.StatusCode.UNAUTHENTICATED, 401),
    ErrorCode.UNAVAILABLE: (grpc.StatusCode.UNAVAILABLE, 503),
    ErrorCode.STATE_UNUSABLE: (grpc.StatusCode.DATA_LOSS, 409),
    ErrorCode.DEADLINE_EXCEEDED: (grpc.StatusCode.DEADLINE_EXCEEDED, 504),
    ErrorCode.INTERNAL: (grpc.StatusCode.INTERNAL, 500),
}


# gRPC trailing-metadata keys of an error (HTTP carries the same facts in its body and headers).
CODE_KEY = "t2mem-error-code"
FIELD_KEY = "t2mem-error-field"
EXPECTED_STEP_KEY = "t2mem-expected-step"
RETRY_AFTER_KEY = "retry-after"


class T2MemError(Exception):
    """Base class: ``code`` is the protocol's error code, ``message`` the server's text.

    Every class below has its own code. The base class itself stands for an error whose code this
    version does not know (the SDK raises it for a newer server's code, the label kept in the
    message): it is reported as ``internal``. The session store's errors
    (``t2mem_sessions.errors``) are subclasses of the classes of their codes."""

    code: ClassVar[ErrorCode] = ErrorCode.INTERNAL

    def __init__(
        self, message: str, details: Mapping[str, Any] | None = None, retry_after_s: float | None = None
    ) -> None:
        super().__init__(message)
        self.message = message
        self.details: dict[str, Any] = {str(k): _json_safe(v) for k, v in (details or {}).items()}
        self.retry_after_s = retry_after_s  # the server's Retry-After hint, if it gave one
        self.attempts = 1  # calls made before this error surfaced (set by the client's retry loop)

    @property
    def field(self) -> str | None:
        """The request field the message names, if any."""
        value = self.details.get("field")
        return None if value is None else str(value)

    # -- the server side: this error on each transport -------------------------------------------

    def grpc_metadata(self) -> tuple[tuple[str, str], ...]:
        md = [(CODE_KEY, self.code.label)]
        if "field" in self.details:
            md.append((FIELD_KEY, str(self.details["field"])))
        if self.code is ErrorCode.WRONG_STEP and "expected" in self.details:
            md.append((EXPECTED_STEP_KEY, str(self.details["expected"])))
        if self.retry_after_s is not None:
            md.append((RETRY_AFTER_KEY, f"{self.retry_after_s:g}"))
        return tuple(md)

    def http_body(self) -> dict[str, Any]:
        return {"error": {"code": self.code.label, "message": self.message, "details": self.details}}

    def http_headers(self) -> dict[str, str]:
        headers = {}
        if self.retry_after_s is not None:
            headers["Retry-After"] = f"{self.retry_after_s:g}"
        if self.code is ErrorCode.UNAUTHENTICATED:
            headers["WWW-Authenticate"] = 'Bearer realm="t2mem"'
        return headers


def _error_class(name: str, code: ErrorCode, doc: str) -> type[T2MemError]:
    return type(name, (T2MemError,), {"code": code, "__doc__": doc})


InvalidArgument = _error_class(
    "InvalidArgument",
    ErrorCode.INVALID_ARGUMENT,
    "A malformed field (shape, dtype, prompt length, episode ID, a snapshot that does not fit).",
)
PayloadTooLarge = _error_class(
    "PayloadTooLarge",
    ErrorCode.PAYLOAD_TOO_LARGE,
    "A request over the server's ``max_request_bytes`` (``max_restore_bytes`` for Restore).",
)
UnsupportedMediaType = _error_class(
    "UnsupportedMediaType",
    ErrorCode.UNSUPPORTED_MEDIA_TYPE,
    "An HTTP body in a type the server does not read.",
)
EpisodeNotFound = _error_class(
    "EpisodeNotFound", ErrorCode.NOT_FOUND, "No episode with this ID (never reset, or ended)."
)
EpisodeExpired = _error_class(
    "EpisodeExpired", ErrorCode.EXPIRED, "The episode was idle past the server's TTL and its state was freed."
)
OutOfRange = _error_class(
    "OutOfRange",
    ErrorCode.OUT_OF_RANGE,
    "What the model computed is unusable: an Act's actions not finite, or a write whose result "
    "leaves the state range. Nothing changed; the same call fails again on the same state (not "
    "retried): repeat without the write, disable writes, or reset the episode.",
)
Overloaded = _error_class(
    "Overloaded",
    ErrorCode.OVERLOADED,
    "The server's queue or byte budget is full; try again later (retried).",
)
SessionBudgetExhausted = _error_class(
    "SessionBudgetExhausted", ErrorCode.SESSION_BUDGET, "No room for another episode's state on any tier."
)
Unauthenticated = _error_class("Unauthenticated", ErrorCode.UNAUTHENTICATED, "A missing or wrong token.")
Unavailable = _error_class(
    "Unavailable",
    ErrorCode.UNAVAILABLE,
    "The server could not be reached, is shutting down, or the connection broke (retried).",
)
StateUnusable = _error_class(
    "StateUnusable",
    ErrorCode.STATE_UNUSABLE,
    "The episode's stored state cannot be restored (a fleet's store holds it damaged, or made by "
    "another model): every call but Reset, Restore and End fails until one of them replaces it.",
)
DeadlineExceeded = _error_class(
    "DeadlineExceeded", ErrorCode.DEADLINE_EXCEEDED, "No reply within the call's timeout (retried)."
)
InternalError = _error_class(
    "InternalError", ErrorCode.INTERNAL, "The server failed while handling the call."
)


class WrongStep(T2MemError):
    """A step that is neither the episode's next step nor a repeat of its last one."""

    code = ErrorCode.WRONG_STEP

    @property
    def expected(self) -> int | None:
        """The step the server expected, when it said so."""
        value = self.details.get("expected")
        return None if value is None else int(value)


_BY_CODE: dict[ErrorCode, type[T2MemError]] = {
    cls.code: cls
    for cls in (
        InvalidArgument,
        PayloadTooLarge,
        UnsupportedMediaType,
        EpisodeNotFound,
        EpisodeExpired,
        WrongStep,
        OutOfRange,
        Overloaded,
        SessionBudgetExhausted,
        Unauthenticated,
        Unavailable,
        StateUnusable,
        DeadlineExceeded,
        InternalError,
    )
}
ERRORS: dict[str, type[T2MemError]] = {code.label: cls for code, cls in _BY_CODE.items()}


def protocol_error(
    code: ErrorCode, message: str, *, retry_after_s: float | None = None, **details: Any
) -> T2MemError:
    """The exception of ``code`` with ``message`` and ``details`` (the server's constructor)."""
    return _BY_CODE[code](message, details, retry_after_s)


def invalid(field: str, expected: str, got: object) -> T2MemError:
    """``invalid_argument``: "<field>: expected <expected>, got <got>"."""
    return InvalidArgument(f"{field}: expected {expected}, got {got}", {"field": field, "expected": expected})


def error_for(
    label: str, message: str, details: Mapping[str, Any] | None = None, retry_after_s: float | None = None
) -> T2MemError:
    """The exception of the error named ``label`` on the wire (``T2MemError`` itself when unknown)."""
    cls = ERRORS.get(label)
    if cls is None:
        return T2MemError(f"[{label}] {message}", details, retry_after_s)
    return cls(message, details, retry_after_s)


# ---------------------------------------------------------------------------------------------
# The client side: a failed call's error, rebuilt from what the transport carried

# gRPC statuses a call can fail with before the server's handler named an error code.
_GRPC_FALLBACK: dict[grpc.StatusCode, str] = {
    grpc.StatusCode.UNAVAILABLE: "unavailable",
    grpc.StatusCode.CANCELLED: "unavailable",  # a server (or proxy) stopping cut the call: retried
    grpc.StatusCode.DEADLINE_EXCEEDED: "deadline_exceeded",
    grpc.StatusCode.RESOURCE_EXHAUSTED: "payload_too_large",  # a message over a transport limit
    grpc.StatusCode.UNAUTHENTICATED: "unauthenticated",
}


def grpc_error(err: grpc.RpcError) -> T2MemError:
    """The typed error of a failed gRPC call (the server's trailing metadata names its code)."""
    call = err if isinstance(err, grpc.Call) else None
    trailing = dict(call.trailing_metadata() or ()) if call is not None else {}
    status = call.code() if call is not None else grpc.StatusCode.UNKNOWN
    message = (call.details() if call is not None else None) or str(err)
    label = trailing.get(CODE_KEY) or _GRPC_FALLBACK.get(status, "internal")
    details: dict[str, Any] = {"grpc_status": status.name}
    if FIELD_KEY in trailing:
        details["field"] = trailing[FIELD_KEY]
    if EXPECTED_STEP_KEY in trailing:
        details["expected"] = _int_or_none(trailing[EXPECTED_STEP_KEY])
    return error_for(str(label), message, details, _float_or_none(trailing.get(RETRY_AFTER_KEY)))


def http_error(status: int, headers: Mapping[str, str], body: bytes) -> T2MemError:
    """The typed error of a non-2xx HTTP reply (``{"error": {"code", "message", "details"}}``, JSON)."""
    try:
        error = json.loads(body)["error"]
        label, message = str(error["code"]), str(error["message"])
        details = dict(error.get("details") or {})
    except (ValueError, KeyError, TypeError):
        label = "unavailable" if status in (502, 503, 504) else "internal"
        message = f"HTTP {status}: {body[:200].decode('utf-8', 'replace')}"
        details = {}
    details["http_status"] = status
    return error_for(label, message, details, _float_or_none(headers.get("retry-after")))


def _float_or_none(text: str | None) -> float | None:
    try:
        return None if text is None else float(text)
    except ValueError:
        return None


def _int_or_none(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        return None


def _json_safe(value: Any) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    return repr(value)
