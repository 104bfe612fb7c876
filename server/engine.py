"""The serving engine: one model, one worker thread, one queue; every front-end submits here.

It reads as a pipeline, as vLLM's engine core does. Each batch the worker takes is one ``step``:

    plan = plan_batch(works, sessions)    schedule: replays, failures, acts, observes (pure)
    batch = runner.prepare(plan)          the model's inputs and states
    acted = runner.act(batch)             execute: actions with W fixed, replies sent at once
    runner.observe(batch)                 read-then-write, steps committed, replies sent
    runner.update(acted)                  update: the acts' writes land, their steps committed

(``t2mem_server.plan``, ``t2mem_server.steps``). Calls without a step (Reset, End, Snapshot,
Restore, SetWrites) run first, one by one: each is the engine method its ``CallSpec.entry``
names, returning its reply. Metadata is answered at once, on the event loop.

Threads. Front-ends run on the asyncio event loop; the call runner (``t2mem_server.calls``) parses
a request and ``submit``s it (non-blocking: a full queue raises "overloaded" at once), then
awaits its reply. One worker thread, in ``torch.inference_mode``, owns the model and the
sessions: it takes batches from the ``BatchQueue`` and answers each work through
``loop.call_soon_threadsafe``; the loop never waits for the model. The worker makes every store
call but ``request_started`` / ``request_finished``, the loop's bookkeeping of requests in flight.

Batches. Requests of different episodes are batched (never two of one episode: the queue hands
out the oldest request per episode), up to ``max_batch``, waiting at most ``max_queue_delay_ms``
after the first (default 0: a lone robot pays nothing) and up to ``return_wait_ms`` for episodes
just answered that send again at once (``BatchQueue``); an episode's calls run in arrival order.
An Act's write is off its reply's path; the episode's next request (queued while the worker is
busy) always sees it. Requests are validated before any state is touched. Hooks given at
construction (``t2mem_server.hooks``; no-op defaults): a fleet replica's write-through
(``replica``), metrics, a profiler window (``trace``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass

import torch

from t2mem.policy import T2MemPolicy
from t2mem_protos.calls import (
    CallSpec,
    EndRequest,
    MetadataRequest,
    Request,
    ResetRequest,
    RestoreRequest,
    SetWritesRequest,
    SnapshotRequest,
)
from t2mem_protos.messages import (
    EndReply,
    Metadata,
    Reply,
    ResetReply,
    RestoreReply,
    SetWritesReply,
    SnapshotReply,
)
from t2mem_server.batching import BatchQueue, QueueClosed, QueueFull
from t2mem_server.errors import internal_error, log_internal, queue_refusal
from t2mem_server.frontend import Limits
from t2mem_server.hooks import LOCAL, NO_METRICS, NO_TRACE, BatchTrace, EngineMetrics, Replica
from t2mem_server.metadata import config_fingerprint, metadata_reply
from t2mem_server.plan import Timings, Work, plan_batch
from t2mem_server.profiling import region
from t2mem_server.replies import ReplyCache
from t2mem_server.steps import StepRunner
from t2mem_sessions import Session, SessionStore, StateSpec
from t2mem_sessions.owners import Who  # a call's principal: every store call of its episode has it

IDLE_SWEEP_S = 1.0  # how often an idle worker expires episodes past the TTL
DEFAULT_EXECUTION = 32  # actions executed per chunk, where the prediction horizon has room (64)


@dataclass(frozen=True)
class EngineConfig:
    max_batch: int = 16
    max_queue_delay_ms: float = 0.0
    return_wait_ms: float = 20.0  # a batch waits this long for episodes that send again at once
    act_threads: int | None = None  # Act batches may use up to this many torch threads (on a CPU)
    max_queue: int = 256  # requests waiting for a batch; more are refused as overloaded
    execution_horizon: int | None = None  # None: half the prediction horizon, at most 32
    write_stride: int = 16
    sync_timings: bool = False  # synchronize the device at stage boundaries (on while profiling)

    def __post_init__(self) -> None:
        bounds = dict(max_batch=1, max_queue_delay_ms=0, return_wait_ms=0, max_queue=1, act_threads=1)
        for name, low in bounds.items():
            if getattr(self, name) is not None and not getattr(self, name) >= low:
                raise ValueError(f"{name}: expected >= {low}, got {getattr(self, name)}")


class Engine:
    """See the module docstring. ``limits`` go into the Metadata reply (default: 16 MiB requests)."""

    def __init__(
        self,
        policy: T2MemPolicy,
        store: SessionStore,
        config: EngineConfig = EngineConfig(),
        metrics: EngineMetrics = NO_METRICS,
        *,
        replies: ReplyCache | None = None,
        limits: Limits | None = None,
        replica: Replica = LOCAL,
        trace: BatchTrace = NO_TRACE,
    ) -> None:
        horizon = policy.cfg.horizon
        if config.execution_horizon is None:  # a pi0.5 import predicts 10 to 50 actions
            config = dataclasses.replace(
                config, execution_horizon=min(DEFAULT_EXECUTION, max(1, horizon // 2))
            )
        if not 1 <= config.execution_horizon <= horizon:
            raise ValueError(f"execution_horizon: expected 1..{horizon}, got {config.execution_horizon}")
        self.store, self.config, self.metrics, self.replica = store, config, metrics, replica
        self._trace = trace
        sync = config.sync_timings or trace is not NO_TRACE
        replies = replies or ReplyCache.for_model(policy.cfg)
        batcher = store.batcher(config.max_batch)
        self.runner = StepRunner(
            policy,
            replies,
            batcher,
            replica=replica,
            metrics=metrics,
            sync=sync,
            act_threads=config.act_threads,
        )
        limits = limits or Limits.for_state(16 << 20, store.spec.nbytes)
        horizons = {"execution_horizon": config.execution_horizon, "write_stride": config.write_stride}
        self.served = metadata_reply(policy, store, limits, **horizons, max_batch=config.max_batch)
        self._queue = BatchQueue[Work](config.max_queue, lambda w: w.episode_id, config.return_wait_ms / 1e3)
        self._thread = threading.Thread(target=self._worker, name="t2mem-engine", daemon=True)

    @staticmethod
    def state_spec(policy: T2MemPolicy) -> StateSpec:
        """The session store's spec for this model's fast state (W0's shapes, device, fingerprint)."""
        return StateSpec.from_init(policy.init_states(), fingerprint=config_fingerprint(policy))

    # -- lifecycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread.start()

    @property
    def accepting(self) -> bool:
        return self._thread.is_alive() and not self._queue.closed

    async def drain(self) -> None:
        """Stop accepting, finish every queued request and pending write, stop the worker."""
        self._queue.close()
        if self._thread.is_alive():
            await asyncio.to_thread(self._thread.join)

    # -- the event loop's side -----------------------------------------------------------------------

    async def submit(self, call: CallSpec, request: Request, timings: Timings, who: Who = None) -> Reply:
        """The reply of ``request`` (parsed, of ``call``, made by ``who``), or raises its protocol
        error. ``timings`` become the reply's (the engine fills its stages in)."""
        if not call.episode_call:
            return getattr(self, call.entry)(request, timings)
        waiting = self.replica.admitted(request.episode_id)
        if waiting is not None:  # the episode's last committed step is stored first
            await waiting
        loop = asyncio.get_running_loop()
        work = Work(call, request, timings, loop, loop.create_future(), time.perf_counter(), who)
        self.store.request_started(work.episode_id)  # in flight (not idle) from admission until answered
        try:
            self.metrics.set_queue_depth(self._enqueue(work))
            return await work.future
        finally:
            self.store.request_finished(work.episode_id)

    def _enqueue(self, work: Work) -> int:
        try:
            return self._queue.put(work)
        except (QueueFull, QueueClosed) as refused:
            raise queue_refusal(refused) from None

    # -- the worker thread -------------------------------------------------------------------------

    @torch.inference_mode()  # nothing served is differentiated: no autograd bookkeeping
    def _worker(self) -> None:
        delay = self.config.max_queue_delay_ms / 1e3
        self._trace.start()
        try:
            while (batch := self._queue.take(self.config.max_batch, delay, IDLE_SWEEP_S)) is not None:
                self.metrics.set_queue_depth(len(self._queue))
                if batch:
                    self.step(batch)
                    self._trace.step()
                else:  # idle: expire episodes past the TTL, free the slots of those served elsewhere
                    self.store.expire_idle()
                    self.replica.drop_moved()
        finally:
            self._trace.stop()

    def step(self, works: list[Work]) -> None:
        """One batch: its control calls one by one, then its steps (the module docstring's pipeline);
        the sessions released, then the replica's write-through of the committed steps."""
        started = time.perf_counter()
        self.metrics.observe_batch(len(works))
        steps = []
        for work in works:
            work.timings["queue_ms"] = (started - work.admitted) * 1e3
            if work.call.step_call:
                steps.append(work)
            else:
                self._control(work)
        if not steps:
            return
        try:
            with ExitStack() as held:
                plan = plan_batch(steps, self._hold(steps, held))
                batch = self.runner.prepare(plan)
                acted = self.runner.act(batch)
                self.runner.observe(batch)
                self.runner.update(acted)
        except BaseException as exc:  # a bug: log it once, fail what is unsettled, keep the worker alive
            self._fail_unsettled(steps, exc)
            if not isinstance(exc, Exception):
                raise
        finally:
            self._queue.answered([w.episode_id for w in steps])  # who may send again at once
            self.replica.after_steps(w.episode_id for w in steps)

    def _hold(self, works: list[Work], held: ExitStack) -> dict[str, Session | BaseException]:
        """Each work's session, held until ``held`` exits (the replica's lease first), or the error
        that holding it raised."""
        sessions: dict[str, Session | BaseException] = {}
        for work in works:
            try:
                self.replica.before_call(work.call.label, work.episode_id)
                sessions[work.episode_id] = held.enter_context(self.store.use(work.episode_id, work.who))
            except Exception as exc:
                sessions[work.episode_id] = exc
        return sessions

    def _fail_unsettled(self, works: list[Work], exc: BaseException) -> None:
        log_internal(exc, f"batch of {len(works)} requests failed")
        error = internal_error(exc)
        for work in works:
            if not work.settled:
                work.fail(error)

    def _control(self, work: Work) -> None:
        """A call without a step: its entry's reply, answered once stored where it ``changes``."""
        try:
            with region("t2mem.control"):
                self.replica.before_call(work.call.label, work.episode_id)
                reply = getattr(self, work.call.entry)(work.request, work.timings, work.who)
        except Exception as exc:
            work.fail(exc)
            return
        if work.call.changes:
            self.replica.changed(work.call.label, work.episode_id, lambda _err: work.answer(reply))
        else:
            work.answer(reply)

    # -- the calls' engine methods (``CallSpec.entry``; Observe and Act: ``StepRunner``) -------------

    def metadata(self, request: MetadataRequest, timings: Timings) -> Metadata:
        """Event loop: what this server serves (it does not change while it runs)."""
        return dataclasses.replace(self.served, timings=timings)

    def reset(self, request: ResetRequest, timings: Timings, who: Who = None) -> ResetReply:
        ep, writes = request.episode_id, not request.disable_writes
        self.store.reset(ep, writes_enabled=writes, keep_step=request.keep_step, principal=who)
        return ResetReply(ep, *self._status(ep), timings)

    def end(self, request: EndRequest, timings: Timings, who: Who = None) -> EndReply:
        self.store.end(request.episode_id, who)
        return EndReply(request.episode_id, timings)

    def snapshot(self, request: SnapshotRequest, timings: Timings, who: Who = None) -> SnapshotReply:
        data = self.store.export_snapshot(request.episode_id, who)
        next_step, _ = self._status(request.episode_id)
        return SnapshotReply(request.episode_id, data, next_step, timings)

    def restore(self, request: RestoreRequest, timings: Timings, who: Who = None) -> RestoreReply:
        ep = request.episode_id
        self.store.import_snapshot(ep, request.data, keep_step=request.keep_step, principal=who)
        return RestoreReply(ep, *self._status(ep), timings)

    def set_writes(self, request: SetWritesRequest, timings: Timings, who: Who = None) -> SetWritesReply:
        with self.store.use(request.episode_id, who) as session:
            session.set_writes(request.enabled)
            return SetWritesReply(request.episode_id, session.writes_enabled, timings)

    def _status(self, episode_id: str) -> tuple[int, bool]:
        """The episode's next step and write flag (after the call's own store call checked ``who``)."""
        with self.store.use(episode_id) as session:
            return session.next_step, session.writes_enabled
