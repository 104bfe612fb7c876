"""Two ways to the server, one interface: ``call(method, request, timeout_s) -> reply``.

``method`` is a ``PolicyService`` call name (``"Act"``, ``"Observe"``, ...); ``request`` holds the
proto's field names with the observation as a dict of numpy arrays; the reply is the matching
``client.messages`` dataclass. A failed call raises the ``client.errors`` class of its code.

- ``GrpcTransport``: one channel (HTTP/2, keepalive pings while a call is in flight, quick
  reconnects after a dropped connection), errors from the ``t2mem-error-*`` trailing metadata.
- ``HttpTransport``: one ``httpx.Client`` (a keep-alive connection pool), msgpack bodies
  (``client.wire``), ``POST /v1/<call>``, errors from the ``{"error": {...}}`` body.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import grpc
import httpx

from client import wire
from client.errors import DeadlineExceeded, T2MemError, Unavailable, error_for
from client.messages import reply_from_mapping, reply_from_proto
from protos import t2mem_pb2 as pb
from protos import t2mem_pb2_grpc as pb_grpc

MSGPACK = "application/msgpack"
# The HTTP path of each call (the gRPC method name in snake case).
HTTP_PATHS: dict[str, str] = {
    "Metadata": "metadata",
    "Reset": "reset",
    "Observe": "observe",
    "Act": "act",
    "End": "end",
    "Snapshot": "snapshot",
    "Restore": "restore",
    "SetWrites": "set_writes",
}


class Transport(Protocol):
    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any: ...

    def close(self) -> None: ...


# ---------------------------------------------------------------------------------------------
# gRPC

# Status codes a call can fail with before the server's handler named an error code.
_GRPC_FALLBACK: dict[grpc.StatusCode, str] = {
    grpc.StatusCode.UNAVAILABLE: "unavailable",
    grpc.StatusCode.DEADLINE_EXCEEDED: "deadline_exceeded",
    grpc.StatusCode.RESOURCE_EXHAUSTED: "payload_too_large",  # a message over a transport limit
}
GRPC_OPTIONS: tuple[tuple[str, int], ...] = (
    ("grpc.keepalive_time_ms", 30_000),  # ping a connection that carries a call every 30 s
    ("grpc.keepalive_timeout_ms", 10_000),  # and drop it when the ping is unanswered for 10 s
    ("grpc.keepalive_permit_without_calls", 0),  # the server's defaults refuse idle pings
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.min_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 2_000),
    ("grpc.max_receive_message_length", -1),  # snapshots are a whole state; the server limits sizes
    ("grpc.max_send_message_length", -1),
)


def grpc_error(err: grpc.RpcError) -> T2MemError:
    """The typed error of a failed gRPC call (the server's trailing metadata names its code)."""
    trailing = dict(err.trailing_metadata() or ()) if isinstance(err, grpc.Call) else {}
    status = err.code() if isinstance(err, grpc.Call) else grpc.StatusCode.UNKNOWN
    message = (err.details() if isinstance(err, grpc.Call) else None) or str(err)
    code = trailing.get("t2mem-error-code") or _GRPC_FALLBACK.get(status, "internal")
    details: dict[str, Any] = {"grpc_status": status.name}
    if "t2mem-error-field" in trailing:
        details["field"] = trailing["t2mem-error-field"]
    if "t2mem-expected-step" in trailing:
        details["expected"] = int(trailing["t2mem-expected-step"])
    retry_after = trailing.get("retry-after")
    return error_for(str(code), message, details, float(retry_after) if retry_after else None)


class GrpcTransport:
    def __init__(self, address: str, token: str | None = None) -> None:
        self.address = address
        self._channel = grpc.insecure_channel(address, options=list(GRPC_OPTIONS))
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()

    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any:
        fields = dict(request)
        observation = fields.pop("observation", None)
        message = getattr(pb, f"{method}Request")(**{k: v for k, v in fields.items() if v is not None})
        if observation is not None:
            wire.observation_to_proto(observation, message.observation)
        try:
            reply = getattr(self._stub, method)(message, timeout=timeout_s, metadata=self._metadata)
        except grpc.RpcError as err:
            raise grpc_error(err) from None
        return reply_from_proto(method, reply)

    def close(self) -> None:
        self._channel.close()


# ---------------------------------------------------------------------------------------------
# HTTP


def http_error(response: httpx.Response) -> T2MemError:
    """The typed error of a non-2xx reply (``{"error": {"code", "message", "details"}}``)."""
    try:
        body = wire.unpackb(response.content) if MSGPACK in response.headers.get("content-type", "") else None
        if body is None:
            body = wire.loads_json(response.content)
        error = body["error"]
        code, message, details = str(error["code"]), str(error["message"]), dict(error.get("details") or {})
    except (wire.WireError, KeyError, TypeError):
        code = "unavailable" if response.status_code in (502, 503, 504) else "internal"
        message = f"HTTP {response.status_code}: {response.text[:200]}"
        details = {}
    details["http_status"] = response.status_code
    retry_after = response.headers.get("retry-after")
    return error_for(code, message, details, float(retry_after) if retry_after else None)


class HttpTransport:
    def __init__(self, address: str, token: str | None = None) -> None:
        base = address if "://" in address else f"http://{address}"
        headers = {"content-type": MSGPACK, "accept": MSGPACK}
        if token:
            headers["authorization"] = f"Bearer {token}"
        self.address = base
        self._client = httpx.Client(
            base_url=base,
            headers=headers,
            limits=httpx.Limits(max_connections=4, max_keepalive_connections=4),
        )

    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any:
        path = f"/v1/{HTTP_PATHS[method]}"
        try:
            if method == "Metadata":
                response = self._client.get(path, timeout=timeout_s)
            else:
                response = self._client.post(path, content=wire.packb(dict(request)), timeout=timeout_s)
        except httpx.TimeoutException as err:
            raise DeadlineExceeded(f"{method}: no reply within {timeout_s:g} s ({err})") from None
        except httpx.TransportError as err:
            raise Unavailable(f"{method}: {type(err).__name__}: {err}") from None
        if response.status_code // 100 != 2:
            raise http_error(response)
        return reply_from_mapping(method, wire.unpackb(response.content))

    def close(self) -> None:
        self._client.close()


def make_transport(kind: str, address: str, token: str | None = None) -> Transport:
    """``GrpcTransport`` for ``"grpc"``, ``HttpTransport`` for ``"http"``."""
    if kind == "grpc":
        return GrpcTransport(address, token)
    if kind == "http":
        return HttpTransport(address, token)
    raise ValueError(f"transport: expected 'grpc' or 'http', got {kind!r}")
