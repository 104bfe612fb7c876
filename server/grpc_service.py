"""The gRPC front-end (``grpc.aio``): ``t2mem.v1.PolicyService``, the standard health service and
reflection, bearer-token auth, TLS and message size limits.

The service's methods are generated from the call table (``t2mem_protos.calls``) and run by the
call runner (``t2mem_server.calls``): each takes the raw request bytes, so the size limit and the
byte budget apply before protobuf parses them. Errors abort the call with the status of
``t2mem_protos.errors.ErrorCode`` and trailing metadata ``t2mem-error-code`` (plus
``t2mem-error-field``, ``t2mem-expected-step``, ``retry-after`` where they apply). The health
service answers without a token (for probes); every other method, reflection included, needs
``authorization: Bearer <token>`` when the server has tokens (``t2mem_server.auth``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos.bounds import scan_proto
from t2mem_protos.calls import CALLS, CallSpec, fields_from_proto
from t2mem_protos.errors import T2MemError, invalid
from t2mem_protos.messages import reply_to_proto
from t2mem_server.auth import Authenticator
from t2mem_server.calls import CallContext, CallRunner, decode_body
from t2mem_server.frontend import TlsFiles
from t2mem_server.metrics import ServerMetrics

FRONTEND = "grpc"
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
_HEALTH_PREFIX = f"/{health.SERVICE_NAME}/"
_SLACK_BYTES = 64 << 10  # transport limit above the per-call limits (the handler names the field)


def policy_handlers(runner: CallRunner) -> grpc.GenericRpcHandler:
    """The ``PolicyService`` methods, one per call of the runner: raw request bytes in (sized and
    budgeted before protobuf parses them), serialized reply out."""

    def method(call: CallSpec) -> grpc.RpcMethodHandler:
        parse = call.grpc_request.FromString

        descriptor = call.grpc_request.DESCRIPTOR

        def fields(raw: bytes) -> dict[str, Any]:
            scan_proto(raw, descriptor)  # the bounds and every string's UTF-8, before protobuf parses
            try:
                msg = parse(raw)
            except DecodeError:
                raise invalid("request", f"a serialized {descriptor.name}", "undecodable bytes") from None
            return fields_from_proto(call, msg)

        async def handle(raw: bytes, context: grpc.aio.ServicerContext) -> bytes:
            async def decode() -> Any:
                return await decode_body(len(raw), fields, raw)

            ctx = CallContext(FRONTEND, context.peer() or "unknown", _authorization(context))
            try:
                reply = await runner.run(call, decode, len(raw), ctx)
            except T2MemError as err:
                await context.abort(err.code.grpc_status, err.message, trailing_metadata=err.grpc_metadata())
            return reply_to_proto(call.name, reply).SerializeToString()

        return grpc.unary_unary_rpc_method_handler(handle)

    return grpc.method_handlers_generic_handler(SERVICE_NAME, {name: method(c) for name, c in CALLS.items()})


def _authorization(context: grpc.aio.ServicerContext) -> str | None:
    for key, value in context.invocation_metadata() or ():
        if key == "authorization":
            return value if isinstance(value, str) else None
    return None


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
        service, _, name = details.method.lstrip("/").partition("/")
        label = CALLS[name].label if service == SERVICE_NAME and name in CALLS else "other"  # bounded
        self._metrics.count(FRONTEND, label, "unauthenticated")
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

    async def stop(self, grace_s: float, health_grace_s: float) -> None:
        """Health turns NOT_SERVING and stays answerable for ``health_grace_s`` (so a probe sees the
        drain and a balancer moves traffic away), then new calls are refused and in-flight ones get
        ``grace_s`` to finish."""
        await self.health.enter_graceful_shutdown()
        if health_grace_s > 0:
            await asyncio.sleep(health_grace_s)
        await self.server.stop(grace_s)


async def start_grpc(
    runner: CallRunner,
    metrics: ServerMetrics,
    *,
    host: str,
    port: int,
    auth: Authenticator | None,
    tls: TlsFiles | None,
) -> GrpcFrontend:
    """Bind and start the gRPC server (``port`` 0: a free port; the bound one is returned)."""
    cap = max(runner.limits.max_request_bytes, runner.limits.max_restore_bytes) + _SLACK_BYTES
    server = grpc.aio.server(
        interceptors=[TokenAuth(auth, metrics)] if auth is not None else [],
        options=[
            ("grpc.max_receive_message_length", cap),
            ("grpc.max_send_message_length", cap),
        ],
    )
    server.add_generic_rpc_handlers((policy_handlers(runner),))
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
