"""The call runner: one path for every call of every front-end.

A front-end (gRPC, HTTP, openpi WebSocket) is an adapter: it turns what it received into the
call's fields (a mapping of the proto's field names) and a ``CallContext``, hands both to
``CallRunner.run``, and encodes the reply dataclass (``t2mem_protos.messages``) or the protocol
error it gets back. ``run`` does the rest, the same for every front-end:

1. the size limit of the call and the server-wide in-flight byte budget (``overloaded`` with
   Retry-After past it, before anything is decoded);
2. decoding and the one validation of the request (``parse_request`` with the model's
   ``ObservationRules``); a request of ``OFF_LOOP_BYTES`` or more is validated on a decode
   thread, its cameras resized there to the model's input (``ObservationRules.check_resized``),
   so the event loop stays free for every other connection and the engine's thread for the model;
3. the engine (``Engine.submit``: the engine method the call's ``CallSpec.entry`` names), whose
   reply carries the call's timings, with the call's principal (``principal``: from its token,
   ``t2mem_server.auth``; an episode is its creator's, ``t2mem_sessions.owners``);
4. metrics (bounded labels: front-end, call, code) and the audit hook of calls that change an
   episode from outside the robot loop (``CallSpec.changes``);
5. the recorder (``t2mem_server.hooks.CallRecorder``): it admits the parsed request before the
   engine, hears when the engine is done with it, and records the successful call with the
   metrics, after the reply was handed on.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from t2mem_protos.calls import CallSpec, parse_request
from t2mem_protos.errors import ErrorCode, T2MemError, protocol_error
from t2mem_protos.messages import TIMING_FIELDS, Reply
from t2mem_server.engine import Engine
from t2mem_server.errors import as_protocol_error
from t2mem_server.frontend import Limits
from t2mem_server.hooks import NO_RECORDER, CallRecorder
from t2mem_server.observations import ObservationRules
from t2mem_sessions.owners import Principal


@dataclass(frozen=True)
class CallContext:
    """Who made a call: the front-end, the connection's peer address, the raw Authorization value."""

    frontend: str  # "grpc" | "http" | "openpi"
    peer: str  # e.g. "ipv4:127.0.0.1:5555" (gRPC) or "127.0.0.1:5555"
    authorization: str | None = None


Audit = Callable[[str, str, CallContext], None]  # (call label, episode_id, context)
Principals = Callable[[str | None], Principal]  # the principal of an accepted Authorization value
# From this size a request body is decoded on a worker thread (``decode_body``): a hostile body's
# bounded decode can take milliseconds, and health checks and other episodes' calls go on meanwhile.
DECODE_OFF_LOOP_BYTES = 256 << 10
# From this size a request is also validated and its images resized on a worker thread (a thread
# hop costs tens of microseconds; a 1 MiB request's validation and resize cost milliseconds, two
# 1280x720 cameras' resize 38 ms; below it the images are small: two 320x180 cameras are 0.33 MiB).
OFF_LOOP_BYTES = 1 << 20
Decode = Callable[[], Awaitable[Mapping[str, Any]]]


class CallMetrics(Protocol):
    """What the runner records (``t2mem_server.metrics.ServerMetrics``)."""

    def count(self, frontend: str, call: str, code: str) -> None: ...

    def observe_timings(self, call: str, timings_ms: Mapping[str, float]) -> None: ...


# ---------------------------------------------------------------------------------------------
# The in-flight byte budget


def default_inflight_bytes(max_restore_bytes: int) -> int:
    """A sixteenth of the machine's memory (a decoded request costs a few times its size), at least
    four of the largest requests."""
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        memory = 8 << 30
    return max(memory // 16, 4 * max_restore_bytes)


class InflightBudget:
    """Bytes of requests being handled at once, across every front-end, bounded by ``limit``.

    Used only from the event loop (no lock). A request is admitted while the total stays within the
    limit, and always when nothing else is in flight, so any request within the size limits can run.
    """

    def __init__(self, limit: int) -> None:
        if limit < 1:
            raise ValueError(f"max_inflight_bytes: expected >= 1, got {limit}")
        self.limit = limit
        self.used = 0

    def admit(self, size: int) -> int:
        if self.used and self.used + size > self.limit:
            raise protocol_error(
                ErrorCode.OVERLOADED,
                f"request: the server has {self.used} request bytes in flight (budget {self.limit}); "
                f"expected room for {size} more, retry later",
                retry_after_s=1,
                field="request",
                limit=self.limit,
                size=size,
            )
        self.used += size
        return size

    def release(self, size: int) -> None:
        self.used -= size


# ---------------------------------------------------------------------------------------------
# The runner


class CallRunner:
    """Runs calls for the front-ends (see the module docstring). One per server process."""

    def __init__(
        self,
        engine: Engine,
        rules: ObservationRules,
        limits: Limits,
        metrics: CallMetrics,
        *,
        max_inflight_bytes: int | None = None,
        audit: Audit | None = None,
        recorder: CallRecorder = NO_RECORDER,
        principals: Principals | None = None,
    ) -> None:
        """``principals``: the principal of a call's Authorization value (``Authenticator.principal``);
        None on a server without tokens, whose calls are all the server's own (no owners)."""
        self.engine = engine
        self.recorder = recorder
        self.principals = principals
        self.rules = rules
        self.limits = limits
        self.metrics = metrics
        self.audit = audit
        self.budget = InflightBudget(max_inflight_bytes or default_inflight_bytes(limits.max_restore_bytes))
        self.draining = False  # set on SIGTERM: new calls are refused as unavailable

    def principal(self, ctx: CallContext) -> Principal | None:
        """Who makes a call of ``ctx`` (None on a server without tokens)."""
        return None if self.principals is None else self.principals(ctx.authorization)

    @property
    def accepting(self) -> bool:
        """Whether new calls are taken (readiness)."""
        return not self.draining and self.engine.accepting

    def stop_accepting(self) -> None:
        """The drain's first step: refuse every new call (``unavailable``, which clients retry
        elsewhere); calls already admitted finish."""
        self.draining = True

    async def run(
        self, call: CallSpec, decode: Decode, size: int, ctx: CallContext, *, admitted: bool = False
    ) -> Reply:
        """The reply dataclass of ``call``, or raises its protocol error (counted either way).

        ``size`` is the request's size in bytes as received or declared (checked against the call's
        limit and the byte budget before ``decode`` runs); ``decode()`` returns its fields.
        ``admitted``: the caller already holds ``size`` bytes of the budget for this request (the
        openpi port admits a frame when it is read, before its episode controls run).
        """
        started = time.perf_counter()
        label = call.label
        held = 0
        in_recorder = False  # the recorder admitted the call: it hears when the engine is done
        try:
            if self.draining:
                raise unavailable("server: shutting down, accepting no new calls")
            self.limits.check(label, size)
            if not admitted:
                held = self.budget.admit(size)
            request = self.recorder.admit(call, await self._parse(call, await decode(), size))
            in_recorder = True
            timings = dict.fromkeys(TIMING_FIELDS, 0.0)
            timings["decode_ms"] = (time.perf_counter() - started) * 1e3
            reply = await self.engine.submit(call, request, timings, self.principal(ctx))
        except Exception as exc:
            err = as_protocol_error(exc)
            self.metrics.count(ctx.frontend, label, err.code.label)
            raise err from None
        finally:
            self.budget.release(held)
            if in_recorder:
                self.recorder.finished(call)
        timings["total_ms"] = (time.perf_counter() - started) * 1e3
        if self.audit is not None and call.changes:
            self.audit(label, request.episode_id, ctx)
        # The success's metrics are recorded on the loop's next turn: after the front-end has
        # encoded the reply and handed it to its transport, before the loop reads anything new.
        asyncio.get_running_loop().call_soon(self._record_ok, call, request, reply, timings, ctx)
        return reply

    async def _parse(self, call: CallSpec, fields: Mapping[str, Any], size: int) -> Any:
        """``call``'s request from its decoded fields: validated on the event loop for a body under
        ``OFF_LOOP_BYTES``, else validated and its images resized on a worker thread."""
        if size < OFF_LOOP_BYTES:
            return parse_request(call, fields, self.rules.check)
        return await asyncio.to_thread(parse_request, call, fields, self.rules.check_resized)

    def _record_ok(
        self, call: CallSpec, request: Any, reply: Reply, timings: dict[str, float], ctx: CallContext
    ) -> None:
        self.metrics.count(ctx.frontend, call.label, "ok")
        self.metrics.observe_timings(call.label, timings)
        self.recorder.record(call, request, reply, timings, ctx)


async def decode_body(size: int, decode: Callable[..., Any], *args: Any) -> Any:
    """``decode(*args)``: on the event loop for a body under ``DECODE_OFF_LOOP_BYTES``, else on a worker
    thread, so that health checks and other episodes' calls are answered meanwhile. The decoders
    are pure functions of the bytes (``t2mem_protos.wire``, ``t2mem_protos.bounds``) whose work is
    bounded before they build anything; a thread only keeps their milliseconds off the loop."""
    if size < DECODE_OFF_LOOP_BYTES:
        return decode(*args)
    return await asyncio.to_thread(decode, *args)


def unavailable(message: str) -> T2MemError:
    return protocol_error(ErrorCode.UNAVAILABLE, message)
