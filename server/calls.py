"""The server's side of the call table: one path for every call of every front-end.

A front-end (gRPC, HTTP, openpi WebSocket) is an adapter: it turns what it received into the
call's fields (a mapping of the proto's field names) and a ``CallContext``, hands both to
``CallTable.run``, and encodes the reply dataclass (``t2mem_protos.messages``) or the protocol error it
gets back. ``run`` does the rest, the same for every front-end:

1. the size limit of the call and the server-wide in-flight byte budget (``overloaded`` with
   Retry-After past it, before anything is decoded);
2. decoding and the one validation of the request (``Engine.parse``);
3. the engine entry of the call (``HANDLERS``), then the reply with its timings;
4. metrics (bounded labels: front-end, call, code) and the audit hook of calls that change an
   episode from outside the robot loop.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any

from t2mem_protos import messages
from t2mem_protos.calls import CALLS, MAX_EPISODE_ID_LENGTH, PROTOCOL_VERSION, CallSpec
from t2mem_protos.errors import ErrorCode, T2MemError, protocol_error
from t2mem_server.engine import Engine, Outcome, server_version
from t2mem_server.errors import as_protocol_error
from t2mem_server.frontend import Limits
from t2mem_server.metrics import ServerMetrics

TIMING_KEYS: tuple[str, ...] = messages.TIMING_FIELDS
AUDITED_CALLS = frozenset({"reset", "restore", "set_writes", "end"})
_MIB = 1 << 20


@dataclass(frozen=True)
class CallContext:
    """Who made a call: the front-end, the connection's peer address, the raw Authorization value."""

    frontend: str  # "grpc" | "http" | "openpi"
    peer: str  # e.g. "ipv4:127.0.0.1:5555" (gRPC) or "127.0.0.1:5555"
    authorization: str | None = None


Audit = Callable[[str, str, CallContext], None]  # (call label, episode_id, context)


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
# Engine entries and replies


def metadata_reply(engine: Engine, limits: Limits) -> messages.Metadata:
    """The Metadata reply without timings (it does not change while the server runs)."""
    info = engine.info
    return messages.Metadata(
        protocol_version=PROTOCOL_VERSION,
        server_version=server_version(),
        model_name=info.model_name,
        model_fingerprint=info.fingerprint,
        cameras=tuple(messages.CameraSpec(c, info.image_size, info.image_size) for c in info.cameras),
        proprio_dim=info.proprio_dim,
        action_dim=info.action_dim,
        action_pad_dim=info.action_pad_dim,
        prediction_horizon=info.prediction_horizon,
        execution_horizon=info.execution_horizon,
        write_stride=info.write_stride,
        max_prompt_tokens=info.max_prompt_tokens,
        state_bytes=info.state_bytes,
        session_budget=messages.SessionBudget(
            info.device_sessions, info.host_sessions, info.disk_sessions, info.idle_ttl_s or 0.0
        ),
        max_batch=info.max_batch,
        max_request_bytes=limits.max_request_bytes,
        max_restore_bytes=limits.max_restore_bytes,
        max_episode_id_length=MAX_EPISODE_ID_LENGTH,
        write_plan=write_plan_message(engine.policy.write_plan.as_dict()),
    )


def write_plan_message(plan: Mapping[str, Any]) -> messages.WritePlan:
    """The policy's write plan (``WritePlan.as_dict()``) as the protocol's message."""
    return messages.WritePlan(
        mode=plan["mode"],
        ranges=tuple(
            messages.WriteRange(r["min_batch"], r["max_batch"] or 0, r["path"]) for r in plan["ranges"]
        ),
        measured=tuple(
            messages.WriteTiming(m["batch"], m["fused_ms"], m["torch_ms"]) for m in plan["measured"]
        ),
        reason=plan["reason"],
        cpu=plan["cpu"],
        isa=plan["isa"],
        kernel=plan["kernel"],
        threads=plan["threads"],
    )


Handler = Callable[["CallTable", Any], Awaitable[tuple[dict[str, Any], Outcome]]]


async def _metadata(table: CallTable, _: Any) -> tuple[dict[str, Any], Outcome]:
    return table.metadata_fields, Outcome()


async def _reset(table: CallTable, req: Any) -> tuple[dict[str, Any], Outcome]:
    out = await table.engine.reset(req)
    return {
        "episode_id": req.episode_id,
        "next_step": out.next_step,
        "writes_enabled": out.writes_enabled,
    }, out


async def _observe(table: CallTable, req: Any) -> tuple[dict[str, Any], Outcome]:
    out = await table.engine.observe(req)
    return {"episode_id": req.episode_id, "step": req.step, "wrote": out.wrote, "replayed": out.replayed}, out


async def _act(table: CallTable, req: Any) -> tuple[dict[str, Any], Outcome]:
    out = await table.engine.act(req)
    fields = {"episode_id": req.episode_id, "step": req.step, "actions": out.actions}
    return {**fields, "wrote": out.wrote, "replayed": out.replayed}, out


async def _end(table: CallTable, req: Any) -> tuple[dict[str, Any], Outcome]:
    return {"episode_id": req.episode_id}, await table.engine.end(req)


async def _snapshot(table: CallTable, req: Any) -> tuple[dict[str, Any], Outcome]:
    out = await table.engine.snapshot(req)
    return {"episode_id": req.episode_id, "data": out.data, "next_step": out.next_step}, out


async def _restore(table: CallTable, req: Any) -> tuple[dict[str, Any], Outcome]:
    out = await table.engine.restore(req)
    return {
        "episode_id": req.episode_id,
        "next_step": out.next_step,
        "writes_enabled": out.writes_enabled,
    }, out


async def _set_writes(table: CallTable, req: Any) -> tuple[dict[str, Any], Outcome]:
    out = await table.engine.set_writes(req)
    return {"episode_id": req.episode_id, "enabled": out.writes_enabled}, out


HANDLERS: dict[str, Handler] = {
    "Metadata": _metadata,
    "Reset": _reset,
    "Observe": _observe,
    "Act": _act,
    "End": _end,
    "Snapshot": _snapshot,
    "Restore": _restore,
    "SetWrites": _set_writes,
}
assert set(HANDLERS) == set(CALLS), "every call of the protocol has an engine entry"


# ---------------------------------------------------------------------------------------------
# The table

Decode = Callable[[], Awaitable[Mapping[str, Any]]]


class CallTable:
    """Runs calls for the front-ends (see the module docstring). One per server process."""

    def __init__(
        self,
        engine: Engine,
        limits: Limits,
        metrics: ServerMetrics,
        *,
        max_inflight_bytes: int | None = None,
        audit: Audit | None = None,
    ) -> None:
        self.engine = engine
        self.limits = limits
        self.metrics = metrics
        self.audit = audit
        self.budget = InflightBudget(max_inflight_bytes or default_inflight_bytes(limits.max_restore_bytes))
        self.draining = False  # set on SIGTERM: new calls are refused as unavailable
        meta = metadata_reply(engine, limits)
        self.metadata_fields = {k: getattr(meta, k) for k in meta.__dataclass_fields__ if k != "timings"}

    @property
    def accepting(self) -> bool:
        """Whether new calls are taken (readiness)."""
        return not self.draining and self.engine.accepting

    def stop_accepting(self) -> None:
        """The drain's first step: refuse every new call (``unavailable``, which clients retry
        elsewhere); calls already admitted finish."""
        self.draining = True

    async def run(self, call: CallSpec, decode: Decode, size: int, ctx: CallContext) -> Any:
        """The reply dataclass of ``call``, or raises its protocol error (counted either way).

        ``size`` is the request's size in bytes as received or declared (checked against the call's
        limit and the byte budget before ``decode`` runs); ``decode()`` returns its fields.
        """
        started = time.perf_counter()
        label = call.label
        held = 0
        try:
            if self.draining:
                raise unavailable("server: shutting down, accepting no new calls")
            self.limits.check(label, size)
            held = self.budget.admit(size)
            request = self.engine.parse(call, await decode())
            decode_ms = (time.perf_counter() - started) * 1e3
            fields, out = await HANDLERS[call.name](self, request)
        except Exception as exc:
            err = as_protocol_error(exc)
            self.metrics.count(ctx.frontend, label, err.code.label)
            raise err from None
        finally:
            self.budget.release(held)
        got = out.timings
        timings = {key: got.get(key, 0.0) for key in TIMING_KEYS}
        timings["decode_ms"] = decode_ms
        timings["total_ms"] = (time.perf_counter() - started) * 1e3
        if self.audit is not None and label in AUDITED_CALLS:
            self.audit(label, request.episode_id, ctx)
        # The success's metrics are recorded on the loop's next turn: after the front-end has
        # encoded the reply and handed it to its transport, before the loop reads anything new.
        asyncio.get_running_loop().call_soon(self._record_ok, ctx.frontend, label, timings)
        return call.reply(**fields, timings=timings)

    def _record_ok(self, frontend: str, label: str, timings: dict[str, float]) -> None:
        self.metrics.count(frontend, label, "ok")
        self.metrics.observe_timings(label, timings)


def unavailable(message: str) -> T2MemError:
    return protocol_error(ErrorCode.UNAVAILABLE, message)
