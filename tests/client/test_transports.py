"""Error mapping of both transports, without a server: status + metadata or body -> typed exception."""

from __future__ import annotations

import grpc
import httpx
import pytest

from t2mem_client.errors import (
    ERRORS,
    EpisodeExpired,
    InternalError,
    Overloaded,
    PayloadTooLarge,
    T2MemError,
    Unavailable,
    WrongStep,
    error_for,
)
from t2mem_client.transports import grpc_error, http_error, make_transport


class FailedCall(grpc.RpcError, grpc.Call):
    """What a failed unary call raises: a status, details and trailing metadata."""

    def __init__(
        self, status: grpc.StatusCode, details: str, trailing: tuple[tuple[str, str], ...] = ()
    ) -> None:
        self._status, self._details, self._trailing = status, details, trailing

    def code(self) -> grpc.StatusCode:
        return self._status

    def details(self) -> str:
        return self._details

    def trailing_metadata(self) -> tuple[tuple[str, str], ...]:
        return self._trailing

    def initial_metadata(self) -> tuple[tuple[str, str], ...]:
        return ()

    def is_active(self) -> bool:
        return False

    def time_remaining(self) -> float | None:
        return None

    def cancel(self) -> bool:
        return False

    def add_callback(self, callback: object) -> bool:
        return False


def test_grpc_error_reads_the_code_step_and_hint_from_trailing_metadata() -> None:
    message = "step: episode 'e' expected step 4 (or 3 to repeat), got 9"
    err = grpc_error(
        FailedCall(
            grpc.StatusCode.FAILED_PRECONDITION,
            message,
            (("t2mem-error-code", "wrong_step"), ("t2mem-expected-step", "4"), ("t2mem-error-field", "step")),
        )
    )
    assert isinstance(err, WrongStep) and err.expected == 4 and err.field == "step"
    assert err.message == message and str(err) == message
    err = grpc_error(
        FailedCall(
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "queue full",
            (("t2mem-error-code", "overloaded"), ("retry-after", "1")),
        )
    )
    assert isinstance(err, Overloaded) and err.retry_after_s == 1.0


@pytest.mark.parametrize(
    ("status", "cls"),
    [
        (grpc.StatusCode.UNAVAILABLE, Unavailable),
        (grpc.StatusCode.CANCELLED, Unavailable),  # a stopping server or proxy cut the call
        (grpc.StatusCode.RESOURCE_EXHAUSTED, PayloadTooLarge),  # a transport message-size limit
        (grpc.StatusCode.UNIMPLEMENTED, InternalError),
    ],
)
def test_grpc_status_without_a_server_code(status: grpc.StatusCode, cls: type[T2MemError]) -> None:
    err = grpc_error(FailedCall(status, "no code from the handler"))
    assert type(err) is cls and err.details["grpc_status"] == status.name


def test_http_error_reads_the_json_body_and_retry_after() -> None:
    body = b'{"error": {"code": "expired", "message": "episode_id: e expired", "details": {"ttl_s": 5}}}'
    response = httpx.Response(410, content=body, headers={"content-type": "application/json"})
    err = http_error(response)
    assert isinstance(err, EpisodeExpired) and err.details == {"ttl_s": 5, "http_status": 410}
    assert err.message == "episode_id: e expired"
    response = httpx.Response(
        503, content=b'{"error": {"code": "overloaded", "message": "m"}}', headers={"retry-after": "2"}
    )
    assert isinstance(http_error(response), Overloaded) and http_error(response).retry_after_s == 2.0


def test_http_error_without_a_protocol_body() -> None:
    err = http_error(httpx.Response(502, content=b"<html>bad gateway</html>"))
    assert isinstance(err, Unavailable) and "HTTP 502" in err.message
    assert isinstance(http_error(httpx.Response(500, content=b"oops")), InternalError)


def test_every_code_has_its_own_class_with_a_common_base() -> None:
    assert len(set(ERRORS.values())) == len(ERRORS)
    for code, cls in ERRORS.items():
        err = error_for(code, "m")
        assert type(err) is cls and isinstance(err, T2MemError) and err.code == code
    unknown = error_for("brand_new", "m")
    assert type(unknown) is T2MemError and "brand_new" in str(unknown)


def test_unknown_transport_is_refused() -> None:
    with pytest.raises(ValueError, match="transport: expected 'grpc' or 'http'"):
        make_transport("udp", "127.0.0.1:1")
