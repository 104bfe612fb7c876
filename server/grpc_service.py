"""The gRPC front-end (``grpc.aio``): ``t2mem.v1.PolicyService``, the standard health service and
reflection, bearer-token auth, TLS and message size limits.

Errors abort the call with the status of ``server.errors.ErrorCode`` and trailing metadata
``t2mem-error-code`` (plus ``t2mem-error-field``, ``t2mem-expected-step``, ``retry-after``
where they apply). The health service answers without a token (for probes); every other method,
reflection included, needs ``authorization: Bearer <token>`` when the server has tokens
(``server.auth``).
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf import json_format
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from client import wire
from protos import t2mem_pb2 as pb
from protos import t2mem_pb2_grpc as pb_grpc
from server.auth import Authenticator
from server.engine import Engine, Outcome
from server.errors import as_serve_error
from server.frontend import Limits, TlsFiles, finish_timings, metadata
from server.metrics import ServerMetrics

FRONTEND = "grpc"
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
_HEALTH_PREFIX = f"/{health.SERVICE_NAME}/"
_SLACK_BYTES = 64 << 10  # transport limit above the per-call limits (the handler names the field)


class PolicyServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, engine: Engine, metrics: ServerMetrics, limits: Limits) -> None:
        self.engine = engine
        self.metrics = metrics
        self.limits = limits

    async def _handle(
        self,
        call: str,
        request: Any,
        context: grpc.aio.ServicerContext,
        run: Callable[[Any, float], Awaitable[Any]],
    ) -> Any:
        started = time.perf_counter()
        try:
            self.limits.check(call, request.ByteSize())
            reply = await run(request, started)
        except Exception as exc:
            err = as_serve_error(exc)
            self.metrics.count(FRONTEND, call, err.code.label)
            await context.abort(err.code.grpc_status, err.message, trailing_metadata=err.grpc_metadata())
        self.metrics.count(FRONTEND, call, "ok")
        return reply

    def _timings(self, call: str, out: Outcome, started: float, decode_ms: float = 0.0) -> pb.Timings:
        timings = finish_timings(out.timings, started, decode_ms)
        self.metrics.observe_timings(call, timings)
        return pb.Timings(**timings)

    # -- calls ---------------------------------------------------------------------------------

    async def Metadata(self, request: pb.MetadataRequest, context: grpc.aio.ServicerContext) -> Any:
        async def run(_: pb.MetadataRequest, started: float) -> pb.MetadataResponse:
            reply = json_format.ParseDict(metadata(self.engine, self.limits), pb.MetadataResponse())
            reply.timings.CopyFrom(self._timings("metadata", Outcome(), started))
            return reply

        return await self._handle("metadata", request, context, run)

    async def Reset(self, request: pb.ResetRequest, context: grpc.aio.ServicerContext) -> Any:
        async def run(req: pb.ResetRequest, started: float) -> pb.ResetResponse:
            out = await self.engine.reset(
                req.episode_id, writes_enabled=not req.disable_writes, keep_step=req.keep_step
            )
            return pb.ResetResponse(
                episode_id=req.episode_id,
                next_step=out.next_step,
                writes_enabled=out.writes_enabled,
                timings=self._timings("reset", out, started),
            )

        return await self._handle("reset", request, context, run)

    async def Observe(self, request: pb.ObserveRequest, context: grpc.aio.ServicerContext) -> Any:
        async def run(req: pb.ObserveRequest, started: float) -> pb.ObserveResponse:
            obs = self.engine.check_observation(wire.observation_from_proto(req.observation))
            decode_ms = (time.perf_counter() - started) * 1e3
            out = await self.engine.observe(req.episode_id, req.step, obs)
            return pb.ObserveResponse(
                episode_id=req.episode_id,
                step=req.step,
                wrote=out.wrote,
                replayed=out.replayed,
                timings=self._timings("observe", out, started, decode_ms),
            )

        return await self._handle("observe", request, context, run)

    async def Act(self, request: pb.ActRequest, context: grpc.aio.ServicerContext) -> Any:
        async def run(req: pb.ActRequest, started: float) -> pb.ActResponse:
            obs = self.engine.check_observation(wire.observation_from_proto(req.observation))
            seed = req.noise_seed if req.HasField("noise_seed") else None
            decode_ms = (time.perf_counter() - started) * 1e3
            out = await self.engine.act(req.episode_id, req.step, obs, write=req.write, noise_seed=seed)
            reply = pb.ActResponse(
                episode_id=req.episode_id,
                step=req.step,
                wrote=out.wrote,
                replayed=out.replayed,
                timings=self._timings("act", out, started, decode_ms),
            )
            wire.tensor_to_proto(out.actions, "actions", reply.actions)
            return reply

        return await self._handle("act", request, context, run)

    async def End(self, request: pb.EndRequest, context: grpc.aio.ServicerContext) -> Any:
        async def run(req: pb.EndRequest, started: float) -> pb.EndResponse:
            out = await self.engine.end(req.episode_id)
            return pb.EndResponse(episode_id=req.episode_id, timings=self._timings("end", out, started))

        return await self._handle("end", request, context, run)

    async def Snapshot(self, request: pb.SnapshotRequest, context: grpc.aio.ServicerContext) -> Any:
        async def run(req: pb.SnapshotRequest, started: float) -> pb.SnapshotResponse:
            out = await self.engine.snapshot(req.episode_id)
            return pb.SnapshotResponse(
                episode_id=req.episode_id,
                data=out.data,
                next_step=out.next_step,
                timings=self._timings("snapshot", out, started),
            )

        return await self._handle("snapshot", request, context, run)

    async def Restore(self, request: pb.RestoreRequest, context: grpc.aio.ServicerContext) -> Any:
        async def run(req: pb.RestoreRequest, started: float) -> pb.RestoreResponse:
            out = await self.engine.restore(req.episode_id, req.data, keep_step=req.keep_step)
            return pb.RestoreResponse(
                episode_id=req.episode_id,
                next_step=out.next_step,
                writes_enabled=out.writes_enabled,
                timings=self._timings("restore", out, started),
            )

        return await self._handle("restore", request, context, run)

    async def SetWrites(self, request: pb.SetWritesRequest, context: grpc.aio.ServicerContext) -> Any:
        async def run(req: pb.SetWritesRequest, started: float) -> pb.SetWritesResponse:
            out = await self.engine.set_writes(req.episode_id, req.enabled)
            return pb.SetWritesResponse(
                episode_id=req.episode_id,
                enabled=out.writes_enabled,
                timings=self._timings("set_writes", out, started),
            )

        return await self._handle("set_writes", request, context, run)


class TokenAuth(grpc.aio.ServerInterceptor):
    """Refuses every method but the health service without ``authorization: Bearer <token>`` of
    one of ``auth``'s tokens. An accepted call gets its own handler untouched; a refused one a
    handler that waits out ``auth``'s backoff (an ``asyncio`` sleep of that call only), then
    aborts with UNAUTHENTICATED."""

    def __init__(self, auth: Authenticator, metrics: ServerMetrics) -> None:
        self._auth = auth
        self._metrics = metrics

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        if handler is None or details.method.startswith(_HEALTH_PREFIX):
            return handler  # None: an unknown method (UNIMPLEMENTED), no label to count
        header = next((v for k, v in details.invocation_metadata or () if k == "authorization"), None)
        reason = self._auth.verify(header if isinstance(header, str) else None)
        if reason is None:
            return handler
        self._metrics.count(FRONTEND, details.method.rsplit("/", 1)[-1], "unauthenticated")
        return _refusal(handler, self._auth, reason)


def _refusal(handler: grpc.RpcMethodHandler, auth: Authenticator, reason: str) -> grpc.RpcMethodHandler:
    """A handler of the same shape as ``handler`` that aborts with UNAUTHENTICATED (after ``auth``
    has counted, logged and delayed the refusal)."""

    async def abort(_: Any, context: grpc.aio.ServicerContext) -> None:
        err = await auth.refuse(FRONTEND, context.peer() or "unknown", reason)
        await context.abort(err.code.grpc_status, err.message, trailing_metadata=err.grpc_metadata())

    kw = {
        "request_deserializer": handler.request_deserializer,
        "response_serializer": handler.response_serializer,
    }
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(abort, **kw)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(abort, **kw)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(abort, **kw)
    return grpc.unary_unary_rpc_method_handler(abort, **kw)


@dataclass
class GrpcFrontend:
    server: grpc.aio.Server
    health: health.aio.HealthServicer
    port: int

    async def stop(self, grace_s: float) -> None:
        """Refuse new calls (health: NOT_SERVING), let in-flight calls finish within ``grace_s``."""
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)


async def start_grpc(
    engine: Engine,
    metrics: ServerMetrics,
    limits: Limits,
    *,
    host: str,
    port: int,
    auth: Authenticator | None,
    tls: TlsFiles | None,
) -> GrpcFrontend:
    """Bind and start the gRPC server (``port`` 0: a free port; the bound one is returned)."""
    cap = max(limits.max_request_bytes, limits.max_restore_bytes) + _SLACK_BYTES
    server = grpc.aio.server(
        interceptors=[TokenAuth(auth, metrics)] if auth is not None else [],
        options=[
            ("grpc.max_receive_message_length", cap),
            ("grpc.max_send_message_length", cap),
        ],
    )
    pb_grpc.add_PolicyServiceServicer_to_server(PolicyServicer(engine, metrics, limits), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    if tls is None:
        bound = server.add_insecure_port(address)
    else:
        creds = grpc.ssl_server_credentials([(tls.key.read_bytes(), tls.cert.read_bytes())])
        bound = server.add_secure_port(address, creds)
    await server.start()
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return GrpcFrontend(server, health_servicer, bound)
