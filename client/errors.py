"""The protocol's errors as the SDK raises them: one class per error code, one base class.

They are defined once, in the protocol module (``t2mem_protos.errors``), which the server raises from
too; this module is the SDK's name for them. Both transports turn a failed call into one of these
classes, with the server's message kept verbatim (it names the field and the expected value).
``Unavailable``, ``Overloaded`` and ``DeadlineExceeded`` are the failures the client retries.
"""

from t2mem_protos.errors import (
    ERRORS,
    DeadlineExceeded,
    EpisodeExpired,
    EpisodeNotFound,
    InternalError,
    InvalidArgument,
    OutOfRange,
    Overloaded,
    PayloadTooLarge,
    SessionBudgetExhausted,
    StateUnusable,
    T2MemError,
    Unauthenticated,
    Unavailable,
    UnsupportedMediaType,
    WrongStep,
    error_for,
)

__all__ = [
    "ERRORS",
    "DeadlineExceeded",
    "EpisodeExpired",
    "EpisodeNotFound",
    "InternalError",
    "InvalidArgument",
    "OutOfRange",
    "Overloaded",
    "PayloadTooLarge",
    "SessionBudgetExhausted",
    "StateUnusable",
    "T2MemError",
    "Unauthenticated",
    "Unavailable",
    "UnsupportedMediaType",
    "WrongStep",
    "error_for",
]
