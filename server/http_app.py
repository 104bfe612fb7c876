"""The HTTP front-end (FastAPI on uvicorn): the gRPC calls under ``/v1/``, health, readiness,
Prometheus metrics and OpenAPI docs.

    GET  /v1/metadata        POST /v1/reset      POST /v1/observe     POST /v1/act
    POST /v1/end             POST /v1/snapshot   POST /v1/restore     POST /v1/set_writes
    GET  /healthz            GET  /readyz        GET  /metrics        GET  /docs, /openapi.json

Bodies are msgpack (``application/msgpack``, arrays as the wire codec's array objects) or JSON
(``application/json``, array data and snapshot bytes as base64) with the field names of
``protos/t2mem.proto``. A reply uses the type the ``Accept`` header names, else the request's.
Errors are JSON ``{"error": {"code", "message", "details"}}`` with the HTTP status of
``t2mem_protos.errors.ErrorCode``. With tokens (``t2mem_server.auth``), every path but ``/healthz``,
``/readyz`` and the docs needs ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from typing import Any

import uvicorn
from fastapi import FastAPI, Request, Response
from fastapi.openapi.utils import get_openapi

from t2mem_protos import wire
from t2mem_protos.calls import CALLS, CallSpec
from t2mem_protos.errors import ErrorCode, T2MemError, protocol_error
from t2mem_protos.messages import reply_to_mapping
from t2mem_server.auth import Authenticator
from t2mem_server.calls import CallContext, CallRunner, decode_body, unavailable
from t2mem_server.frontend import TlsFiles
from t2mem_server.http_schema import component_schemas, path_items
from t2mem_server.metadata import server_version
from t2mem_server.metrics import ServerMetrics

FRONTEND = "http"
MSGPACK = "application/msgpack"
JSON = "application/json"
_MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/docs", "/docs/oauth2-redirect", "/openapi.json"})


_COUNTED_PATHS = frozenset(f"/v1/{c.path}" for c in CALLS.values()) | {"/metrics"}


class TokenMiddleware:
    """ASGI middleware: 401 for any path outside ``OPEN_PATHS`` without ``Authorization: Bearer``
    and one of ``auth``'s tokens (a WebSocket is closed with 1008 before it opens). A refused
    request waits out ``auth``'s backoff (an ``asyncio`` sleep of that request only) first. Refusals
    count in ``t2mem_requests_total`` under their call for the API's paths, under "other" for any
    other path (so a scan of random paths adds no series)."""

    def __init__(self, app: Any, auth: Authenticator, metrics: ServerMetrics) -> None:
        self.app = app
        self.auth = auth
        self.metrics = metrics

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] in ("http", "websocket") and scope["path"] not in OPEN_PATHS:
            header = next((v for k, v in scope["headers"] if k == b"authorization"), None)
            reason = self.auth.verify(header.decode("latin-1") if header is not None else None)
            if reason is not None:
                path = scope["path"]
                call = path.rsplit("/", 1)[-1] if path in _COUNTED_PATHS else "other"
                self.metrics.count(FRONTEND, call, "unauthenticated")
                err = await self.auth.refuse(FRONTEND, _peer(scope), reason)
                if scope["type"] == "websocket":
                    await send({"type": "websocket.close", "code": 1008, "reason": "unauthenticated"})
                else:
                    await _error_response(err)(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _peer(scope: dict) -> str:
    """``host:port`` (``[v6]:port``) of the ASGI connection's client, or "unknown"."""
    client = scope.get("client")
    if not client:
        return "unknown"
    host, port = client[0], client[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


def build_app(runner: CallRunner, metrics: ServerMetrics, auth: Authenticator | None) -> FastAPI:
    app = FastAPI(
        title="t2mem",
        version=server_version(),
        description="T2Mem policy server. The protocol reference is protos/README.md.",
    )
    for call in CALLS.values():  # plain routes: FastAPI's per-request dependency solving is not
        # needed for a handler of the raw request (its OpenAPI items come from http_schema)
        app.router.add_route(
            f"/v1/{call.path}", _call_route(runner, call), methods=[call.http_method], include_in_schema=False
        )

    @app.get("/healthz", summary="Liveness: 200 while the process serves HTTP")
    async def healthz() -> Response:
        return Response(wire.dumps_json({"status": "ok"}), media_type=JSON)

    @app.get("/readyz", summary="Readiness: 200 while requests are accepted, 503 while shutting down")
    async def readyz() -> Response:
        if runner.accepting:
            return Response(wire.dumps_json({"status": "ready"}), media_type=JSON)
        return _error_response(unavailable("server: not accepting requests"))

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics_route() -> Response:
        text, content_type = metrics.render()
        return Response(text, media_type=content_type)

    app.openapi = _openapi_document(app)  # type: ignore[method-assign]  (FastAPI's override)
    if auth is not None:
        app.add_middleware(TokenMiddleware, auth=auth, metrics=metrics)
    return app


def _openapi_document(app: FastAPI) -> Callable[[], dict[str, Any]]:
    """The document of ``app``'s own routes plus the calls' (``t2mem_server.http_schema``), built
    on the first request for it."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
            schema.setdefault("paths", {}).update(path_items())
            schema.setdefault("components", {}).setdefault("schemas", {}).update(component_schemas())
            app.openapi_schema = schema
        return app.openapi_schema

    return openapi


def _call_route(runner: CallRunner, call: CallSpec) -> Callable[[Request], Awaitable[Response]]:
    """The route of one call: body (or nothing, for GET) -> fields -> the call runner -> reply."""

    async def route(request: Request) -> Response:
        as_msgpack = _reply_is_msgpack(request)
        limit = runner.limits.limit(call.label)

        async def decode() -> Any:
            if call.http_method == "GET":
                return {}
            body = await _read_body(request, limit)
            return await decode_body(
                len(body), _decode, _media_type(request.headers.get("content-type")), body
            )

        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit():
            size = int(declared)
        else:  # no length given (a chunked body): the budget holds the call's whole limit
            size = 0 if call.http_method == "GET" else limit
        ctx = CallContext(FRONTEND, _peer(request.scope), request.headers.get("authorization"))
        try:
            reply = await runner.run(call, decode, size, ctx)
        except T2MemError as err:
            return _error_response(err)
        payload = reply_to_mapping(reply)
        if as_msgpack:
            return Response(wire.packb(payload), media_type=MSGPACK)
        return Response(wire.dumps_json(payload), media_type=JSON)

    route.__name__ = f"{call.path}_route"
    return route


# ---------------------------------------------------------------------------------------------
# Bodies


def _media_type(value: str | None) -> str:
    return (value or "").split(";", 1)[0].strip().lower()


def _reply_is_msgpack(request: Request) -> bool:
    accept = request.headers.get("accept", "")
    if any(t in accept for t in _MSGPACK_TYPES):
        return True
    if JSON in accept:
        return False
    return _media_type(request.headers.get("content-type")) in _MSGPACK_TYPES


async def _read_body(request: Request, limit: int) -> bytes:
    """The body, refused with 413 past ``limit`` bytes (by Content-Length, or while streaming)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise _too_large(limit, int(declared))
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise _too_large(limit, size)
        chunks.append(chunk)
    return b"".join(chunks)


def _too_large(limit: int, size: int) -> T2MemError:
    return protocol_error(
        ErrorCode.PAYLOAD_TOO_LARGE,
        f"request: expected at most {limit} bytes, got {size}",
        field="request",
        limit=limit,
        size=size,
    )


def _decode(media: str, raw: bytes) -> Any:
    """The fields of a body of media type ``media`` (``t2mem_protos.wire``: bounded, UTF-8 checked)."""
    if not raw:
        return {}
    if media in _MSGPACK_TYPES:
        return wire.unpackb(raw)
    if media == JSON:
        return wire.loads_json(raw)
    raise protocol_error(
        ErrorCode.UNSUPPORTED_MEDIA_TYPE,
        f"content-type: expected {MSGPACK} or {JSON}, got {media or 'none'!r}",
        field="content-type",
    )


def _error_response(err: T2MemError) -> Response:
    return Response(
        wire.dumps_json(err.http_body()),
        status_code=err.code.http_status,
        media_type=JSON,
        headers=err.http_headers(),
    )


# ---------------------------------------------------------------------------------------------
# Serving (uvicorn inside the CLI's event loop)


def listening_socket(host: str, port: int) -> socket.socket:
    """A bound TCP socket. Its protocol must be IPPROTO_TCP: asyncio sets TCP_NODELAY on accepted
    connections only then, and without it each reply's body waits ~40 ms for a delayed ACK."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    return sock


class _Uvicorn(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        """The CLI owns SIGTERM / SIGINT (it drains both front-ends in order)."""
        yield


@dataclass
class HttpFrontend:
    server: uvicorn.Server
    task: asyncio.Task
    port: int

    async def stop(self, health_grace_s: float) -> None:
        """Keep answering for ``health_grace_s`` (``/readyz`` says 503: the server is draining), then
        stop accepting connections and let in-flight requests finish (up to the graceful timeout)."""
        if health_grace_s > 0:
            await asyncio.sleep(health_grace_s)
        self.server.should_exit = True
        await self.task


async def start_http(
    app: FastAPI, *, host: str, port: int, tls: TlsFiles | None, grace_s: float
) -> HttpFrontend:
    """Bind (``port`` 0: a free port) and serve ``app``; returns once uvicorn accepts connections."""
    sock = listening_socket(host, port)
    config = uvicorn.Config(
        app,
        log_config=None,
        log_level="warning",
        access_log=False,
        lifespan="off",
        timeout_graceful_shutdown=int(grace_s),
        ssl_certfile=str(tls.cert) if tls else None,
        ssl_keyfile=str(tls.key) if tls else None,
    )
    server = _Uvicorn(config)
    task = asyncio.create_task(server.serve(sockets=[sock]))
    while not server.started:
        if task.done():
            task.result()  # raises the start-up error
        await asyncio.sleep(0.01)
    return HttpFrontend(server, task, sock.getsockname()[1])
