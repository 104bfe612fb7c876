"""Two ways to the server, one interface: ``call(method, request, timeout_s) -> reply``.

``method`` is a call of the protocol's table (``t2mem_protos.calls.CALLS``: ``"Act"``, ``"Observe"``,
...); ``request`` holds the proto's field names with the observation as a dict of numpy arrays;
the reply is the call's ``t2mem_protos.messages`` dataclass. A failed call raises the ``t2mem_client.errors``
class of its code. Every call of an episode also carries the episode ID outside the body
(``EPISODE_HEADER``, as gRPC metadata or an HTTP header), so a load balancer can route by it.

- ``GrpcTransport``: one channel (HTTP/2, keepalive pings while a call is in flight, quick
  reconnects after a dropped connection), TLS when asked; errors from the ``t2mem-error-*``
  trailing metadata.
- ``HttpTransport``: one ``httpx.Client`` (a keep-alive connection pool), msgpack bodies
  (``t2mem_protos.wire``), ``POST /v1/<call>``; errors from the ``{"error": {...}}`` body.

TLS: ``tls=True`` verifies the server against the system's roots, ``root_certs=PATH`` against a
PEM bundle of one's own (a private CA); either one turns TLS on. ``https://`` addresses use TLS.
"""

from __future__ import annotations

import ssl
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import grpc
import httpx

from t2mem_client.errors import DeadlineExceeded, T2MemError, Unavailable
from t2mem_protos import errors, wire
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_protos.calls import CALLS, request_fields
from t2mem_protos.messages import reply_from_mapping, reply_from_proto

MSGPACK = "application/msgpack"
EPISODE_HEADER = "x-t2mem-episode-id"  # the episode of a call, for routing (balancers hash it)
HTTP_PATHS: dict[str, str] = {name: call.path for name, call in CALLS.items()}


class Transport(Protocol):
    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any: ...

    def close(self) -> None: ...


def _read_pem(root_certs: str | Path | None) -> bytes | None:
    """The PEM bundle to trust (None: the system's), or a ValueError naming the unreadable file."""
    if root_certs is None:
        return None
    path = Path(root_certs)
    try:
        return path.read_bytes()
    except OSError as err:
        raise ValueError(f"root_certs: expected a readable PEM file, got {path} ({err.strerror})") from None


# ---------------------------------------------------------------------------------------------
# gRPC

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
grpc_error = errors.grpc_error


class GrpcTransport:
    def __init__(
        self,
        address: str,
        token: str | None = None,
        *,
        tls: bool = False,
        root_certs: str | Path | None = None,
    ) -> None:
        self.address = address
        if tls or root_certs is not None:
            creds = grpc.ssl_channel_credentials(root_certificates=_read_pem(root_certs))
            self._channel = grpc.secure_channel(address, creds, options=list(GRPC_OPTIONS))
        else:
            self._channel = grpc.insecure_channel(address, options=list(GRPC_OPTIONS))
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._auth = (("authorization", f"Bearer {token}"),) if token else ()

    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any:
        spec = CALLS[method]
        fields = request_fields(spec, request)
        observation = fields.pop("observation", None)
        message = spec.grpc_request(**fields)
        if observation is not None:
            wire.observation_to_proto(observation, message.observation)
        metadata = self._auth
        if "episode_id" in fields:
            metadata = (*metadata, (EPISODE_HEADER, str(fields["episode_id"])))
        try:
            reply = getattr(self._stub, method)(message, timeout=timeout_s, metadata=metadata)
        except grpc.RpcError as err:
            raise grpc_error(err) from None
        return reply_from_proto(method, reply)

    def close(self) -> None:
        self._channel.close()


# ---------------------------------------------------------------------------------------------
# HTTP


def http_error(response: httpx.Response) -> T2MemError:
    """The typed error of a non-2xx reply (``{"error": {"code", "message", "details"}}``)."""
    return errors.http_error(response.status_code, response.headers, response.content)


class HttpTransport:
    def __init__(
        self,
        address: str,
        token: str | None = None,
        *,
        tls: bool = False,
        root_certs: str | Path | None = None,
    ) -> None:
        secure = tls or root_certs is not None
        base = address if "://" in address else f"{'https' if secure else 'http'}://{address}"
        headers = {"content-type": MSGPACK, "accept": MSGPACK}
        if token:
            headers["authorization"] = f"Bearer {token}"
        self.address = base
        verify: Any = True
        if root_certs is not None:
            verify = ssl.create_default_context(cadata=_read_pem(root_certs).decode("ascii"))
        self._client = httpx.Client(
            base_url=base,
            headers=headers,
            verify=verify,
            limits=httpx.Limits(max_connections=4, max_keepalive_connections=4),
        )

    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any:
        spec = CALLS[method]
        path = f"/v1/{spec.path}"
        fields = request_fields(spec, request)
        headers = {EPISODE_HEADER: str(fields["episode_id"])} if "episode_id" in fields else None
        try:
            if spec.http_method == "GET":
                response = self._client.get(path, timeout=timeout_s)
            else:
                body = wire.packb(fields)
                response = self._client.post(path, content=body, headers=headers, timeout=timeout_s)
        except httpx.TimeoutException as err:
            raise DeadlineExceeded(f"{method}: no reply within {timeout_s:g} s ({err})") from None
        except httpx.TransportError as err:
            raise Unavailable(f"{method}: {type(err).__name__}: {err}") from None
        if response.status_code // 100 != 2:
            raise http_error(response)
        return reply_from_mapping(method, wire.unpackb(response.content, bounded=False))

    def close(self) -> None:
        self._client.close()


def make_transport(
    kind: str,
    address: str,
    token: str | None = None,
    *,
    tls: bool = False,
    root_certs: str | Path | None = None,
) -> Transport:
    """``GrpcTransport`` for ``"grpc"``, ``HttpTransport`` for ``"http"``."""
    if kind == "grpc":
        return GrpcTransport(address, token, tls=tls, root_certs=root_certs)
    if kind == "http":
        return HttpTransport(address, token, tls=tls, root_certs=root_certs)
    raise ValueError(f"transport: expected 'grpc' or 'http', got {kind!r}")
