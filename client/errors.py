"""The protocol's errors as Python exceptions: one class per error code, one base class.

Both transports turn a failed call into ``error_for(code, message, details)``; the server's
message is kept verbatim (it names the field and the expected value). The codes and their gRPC /
HTTP statuses are listed in ``protos/README.md``. ``Unavailable``, ``Overloaded`` and
``DeadlineExceeded`` are the failures the client retries (the request did not take effect, or a
repeat of its step is answered from the server's cache).
"""

from __future__ import annotations

from typing import Any, ClassVar


class T2MemError(Exception):
    """Base class: ``code`` is the protocol's error code, ``message`` the server's text."""

    code: ClassVar[str] = "unknown"

    def __init__(
        self, message: str, details: dict[str, Any] | None = None, retry_after_s: float | None = None
    ) -> None:
        super().__init__(message)
        self.message = message
        self.details: dict[str, Any] = dict(details or {})
        self.retry_after_s = retry_after_s  # the server's Retry-After hint, if it gave one
        self.attempts = 1  # calls made before this error surfaced (set by the retry loop)

    @property
    def field(self) -> str | None:
        """The request field the server named, if any."""
        value = self.details.get("field")
        return None if value is None else str(value)


class InvalidArgument(T2MemError):
    """A malformed field (shape, dtype, prompt length, episode ID, a snapshot that does not fit)."""

    code = "invalid_argument"


class PayloadTooLarge(T2MemError):
    """A request over the server's ``max_request_bytes`` (``max_restore_bytes`` for Restore)."""

    code = "payload_too_large"


class UnsupportedMediaType(T2MemError):
    """An HTTP body in a content type the server does not read."""

    code = "unsupported_media_type"


class EpisodeNotFound(T2MemError):
    """No episode with this ID (never reset, or ended)."""

    code = "not_found"


class EpisodeExpired(T2MemError):
    """The episode was idle past the server's TTL and its state was freed."""

    code = "expired"


class WrongStep(T2MemError):
    """A step that is neither the episode's next step nor a repeat of its last one."""

    code = "wrong_step"

    @property
    def expected(self) -> int | None:
        """The step the server expected, when it said so."""
        value = self.details.get("expected")
        return None if value is None else int(value)


class Overloaded(T2MemError):
    """The server's queue is full; try again later (retried)."""

    code = "overloaded"


class SessionBudgetExhausted(T2MemError):
    """No room for another episode's state on any tier."""

    code = "session_budget_exhausted"


class Unauthenticated(T2MemError):
    """A missing or wrong token."""

    code = "unauthenticated"


class Unavailable(T2MemError):
    """The server could not be reached, is shutting down, or the connection broke (retried)."""

    code = "unavailable"


class DeadlineExceeded(T2MemError):
    """No reply within the call's timeout (retried)."""

    code = "deadline_exceeded"


class InternalError(T2MemError):
    """The server failed while handling the call."""

    code = "internal"


ERRORS: dict[str, type[T2MemError]] = {
    cls.code: cls
    for cls in (
        InvalidArgument,
        PayloadTooLarge,
        UnsupportedMediaType,
        EpisodeNotFound,
        EpisodeExpired,
        WrongStep,
        Overloaded,
        SessionBudgetExhausted,
        Unauthenticated,
        Unavailable,
        DeadlineExceeded,
        InternalError,
    )
}


def error_for(
    code: str, message: str, details: dict[str, Any] | None = None, retry_after_s: float | None = None
) -> T2MemError:
    """The exception of protocol error ``code`` (``T2MemError`` itself for an unknown code)."""
    cls = ERRORS.get(code)
    if cls is None:
        return T2MemError(f"[{code}] {message}", details, retry_after_s)
    return cls(message, details, retry_after_s)
