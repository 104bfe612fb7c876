"""The HTTP front-end (FastAPI on uvicorn): the gRPC calls under ``/v1/``, health, readiness,
Prometheus metrics and OpenAPI docs.

    GET  /v1/metadata        POST /v1/reset      POST /v1/observe     POST /v1/act
    POST /v1/end             POST /v1/snapshot   POST /v1/restore     POST /v1/set_writes
    GET  /healthz            GET  /readyz        GET  /metrics        GET  /docs, /openapi.json

Bodies are msgpack (``application/msgpack``, arrays as the wire codec's array objects) or JSON
(``application/json``, array data and snapshot bytes as base64) with the field names of
``protos/t2mem.proto``. A reply uses the type the ``Accept`` header names, else the request's.
Errors are JSON ``{"error": {"code", "message", "details"}}`` with the HTTP status of
``server.errors.ErrorCode``. With tokens (``server.auth``), every path but ``/healthz``, ``/readyz``
and the docs needs ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import socket
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from typing import Any

import uvicorn
from fastapi import FastAPI, Request, Response
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel, ValidationError

from client import wire
from server.auth import Authenticator
from server.engine import Engine, Outcome, server_version
from server.errors import ErrorCode, ServeError, as_serve_error
from server.frontend import Limits, TlsFiles, finish_timings, metadata
from server.http_schema import (
    BODIES,
    ActBody,
    EpisodeBody,
    ObserveBody,
    ResetBody,
    RestoreBody,
    SetWritesBody,
)
from server.metrics import ServerMetrics

FRONTEND = "http"
MSGPACK = "application/msgpack"
JSON = "application/json"
_MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/docs", "/docs/oauth2-redirect", "/openapi.json"})


_COUNTED_PATHS = frozenset(
    f"/v1/{call}"
    for call in ("metadata", "reset", "observe", "act", "end", "snapshot", "restore", "set_writes")
) | {"/metrics"}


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


def build_app(
    engine: Engine, metrics: ServerMetrics, limits: Limits, auth: Authenticator | None
) -> FastAPI:
    app = FastAPI(
        title="t2mem",
        version=server_version(),
        description="T2Mem policy server. The protocol reference is protos/README.md.",
    )

    async def handle(
        request: Request,
        call: str,
        model: type[BaseModel] | None,
        run: Callable[[Any, float, bool], Awaitable[dict[str, Any]]],
    ) -> Response:
        started = time.perf_counter()
        as_msgpack = _reply_is_msgpack(request)
        try:
            body = None
            if model is not None:
                raw = await _read_body(request, limits.limit(call))
                body = _validate(model, _decode(request, raw))
            payload = await run(body, started, as_msgpack)
        except Exception as exc:
            err = as_serve_error(exc)
            metrics.count(FRONTEND, call, err.code.label)
            return _error_response(err)
        metrics.count(FRONTEND, call, "ok")
        if as_msgpack:
            return Response(wire.packb(payload), media_type=MSGPACK)
        return Response(wire.dumps_json(payload), media_type=JSON)

    def timings(call: str, out: Outcome, started: float, decode_ms: float = 0.0) -> dict[str, float]:
        result = finish_timings(out.timings, started, decode_ms)
        metrics.observe_timings(call, result)
        return result

    def since(started: float) -> float:
        return (time.perf_counter() - started) * 1e3

    @app.get("/v1/metadata", summary="Model, cameras, dims, horizons, budgets (MetadataResponse)")
    async def metadata_route(request: Request) -> Response:
        async def run(_: None, started: float, __: bool) -> dict[str, Any]:
            return {**metadata(engine, limits), "timings": timings("metadata", Outcome(), started)}

        return await handle(request, "metadata", None, run)

    @app.post(
        "/v1/reset", summary="Start or restart an episode (ResetResponse)", openapi_extra=_doc(ResetBody)
    )
    async def reset_route(request: Request) -> Response:
        async def run(b: ResetBody, started: float, _: bool) -> dict[str, Any]:
            out = await engine.reset(b.episode_id, writes_enabled=not b.disable_writes, keep_step=b.keep_step)
            return {
                "episode_id": b.episode_id,
                "next_step": out.next_step,
                "writes_enabled": out.writes_enabled,
                "timings": timings("reset", out, started),
            }

        return await handle(request, "reset", ResetBody, run)

    @app.post("/v1/observe", summary="Read-then-write of one observation", openapi_extra=_doc(ObserveBody))
    async def observe_route(request: Request) -> Response:
        async def run(b: ObserveBody, started: float, _: bool) -> dict[str, Any]:
            obs = engine.check_observation(b.observation.model_dump())
            decode_ms = since(started)
            out = await engine.observe(b.episode_id, b.step, obs)
            return {
                "episode_id": b.episode_id,
                "step": b.step,
                "wrote": out.wrote,
                "replayed": out.replayed,
                "timings": timings("observe", out, started, decode_ms),
            }

        return await handle(request, "observe", ObserveBody, run)

    @app.post("/v1/act", summary="Actions for one observation (ActResponse)", openapi_extra=_doc(ActBody))
    async def act_route(request: Request) -> Response:
        async def run(b: ActBody, started: float, _: bool) -> dict[str, Any]:
            obs = engine.check_observation(b.observation.model_dump())
            decode_ms = since(started)
            out = await engine.act(b.episode_id, b.step, obs, write=b.write, noise_seed=b.noise_seed)
            return {
                "episode_id": b.episode_id,
                "step": b.step,
                "actions": out.actions,
                "wrote": out.wrote,
                "replayed": out.replayed,
                "timings": timings("act", out, started, decode_ms),
            }

        return await handle(request, "act", ActBody, run)

    @app.post("/v1/end", summary="Free an episode's state", openapi_extra=_doc(EpisodeBody))
    async def end_route(request: Request) -> Response:
        async def run(b: EpisodeBody, started: float, _: bool) -> dict[str, Any]:
            out = await engine.end(b.episode_id)
            return {"episode_id": b.episode_id, "timings": timings("end", out, started)}

        return await handle(request, "end", EpisodeBody, run)

    @app.post("/v1/snapshot", summary="An episode's state as bytes", openapi_extra=_doc(EpisodeBody))
    async def snapshot_route(request: Request) -> Response:
        async def run(b: EpisodeBody, started: float, as_msgpack: bool) -> dict[str, Any]:
            out = await engine.snapshot(b.episode_id)
            return {
                "episode_id": b.episode_id,
                "data": out.data if as_msgpack else base64.b64encode(out.data).decode("ascii"),
                "next_step": out.next_step,
                "timings": timings("snapshot", out, started),
            }

        return await handle(request, "snapshot", EpisodeBody, run)

    @app.post("/v1/restore", summary="Load a snapshot into an episode", openapi_extra=_doc(RestoreBody))
    async def restore_route(request: Request) -> Response:
        async def run(b: RestoreBody, started: float, _: bool) -> dict[str, Any]:
            out = await engine.restore(b.episode_id, _snapshot_bytes(b.data), keep_step=b.keep_step)
            return {
                "episode_id": b.episode_id,
                "next_step": out.next_step,
                "writes_enabled": out.writes_enabled,
                "timings": timings("restore", out, started),
            }

        return await handle(request, "restore", RestoreBody, run)

    @app.post("/v1/set_writes", summary="Enable or disable writes", openapi_extra=_doc(SetWritesBody))
    async def set_writes_route(request: Request) -> Response:
        async def run(b: SetWritesBody, started: float, _: bool) -> dict[str, Any]:
            out = await engine.set_writes(b.episode_id, b.enabled)
            return {
                "episode_id": b.episode_id,
                "enabled": out.writes_enabled,
                "timings": timings("set_writes", out, started),
            }

        return await handle(request, "set_writes", SetWritesBody, run)

    @app.get("/healthz", summary="Liveness: 200 while the process serves HTTP")
    async def healthz() -> Response:
        return Response(wire.dumps_json({"status": "ok"}), media_type=JSON)

    @app.get("/readyz", summary="Readiness: 200 while requests are accepted, 503 while shutting down")
    async def readyz() -> Response:
        if engine.accepting:
            return Response(wire.dumps_json({"status": "ready"}), media_type=JSON)
        return _error_response(ServeError(ErrorCode.UNAVAILABLE, "server: not accepting requests"))

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics_route() -> Response:
        text, content_type = metrics.render()
        return Response(text, media_type=content_type)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for body in BODIES:
                doc = body.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(doc.pop("$defs", {}))
                components[body.__name__] = doc
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    if auth is not None:
        app.add_middleware(TokenMiddleware, auth=auth, metrics=metrics)
    return app


# ---------------------------------------------------------------------------------------------
# Bodies


def _doc(model: type[BaseModel]) -> dict[str, Any]:
    ref = {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}
    return {"requestBody": {"required": True, "content": {MSGPACK: ref, JSON: ref}}}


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


def _too_large(limit: int, size: int) -> ServeError:
    return ServeError(
        ErrorCode.PAYLOAD_TOO_LARGE,
        f"request: expected at most {limit} bytes, got {size}",
        field="request",
        limit=limit,
        size=size,
    )


def _decode(request: Request, raw: bytes) -> Any:
    media = _media_type(request.headers.get("content-type"))
    if not raw:
        return {}
    if media in _MSGPACK_TYPES:
        return wire.unpackb(raw)
    if media == JSON:
        return wire.loads_json(raw)
    raise ServeError(
        ErrorCode.UNSUPPORTED_MEDIA_TYPE,
        f"content-type: expected {MSGPACK} or {JSON}, got {media or 'none'!r}",
        field="content-type",
    )


def _validate(model: type[BaseModel], data: Any) -> Any:
    try:
        return model.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "body"
        if first["type"] == "missing":
            expected, got = "a value", "nothing"
        elif first["type"] == "extra_forbidden":
            expected, got = f"no such field (fields of {model.__name__}: {sorted(model.model_fields)})", "one"
        else:
            expected = first["msg"].removeprefix("Input should be ")
            got = _describe(first.get("input"))
        raise ServeError(
            ErrorCode.INVALID_ARGUMENT,
            f"{field}: expected {expected}, got {got}",
            field=field,
            expected=expected,
        ) from None


def _describe(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text[:60]}{'...' if len(text) > 60 else ''}"


def _snapshot_bytes(data: bytes | str) -> bytes:
    if isinstance(data, bytes):
        return data
    try:
        return base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        raise ServeError(
            ErrorCode.INVALID_ARGUMENT,
            "data: expected base64 text (JSON) or bytes (msgpack), got invalid base64",
            field="data",
        ) from None


def _error_response(err: ServeError) -> Response:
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

    async def stop(self) -> None:
        """Stop accepting connections, let in-flight requests finish (up to the graceful timeout)."""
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
