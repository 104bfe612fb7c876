"""The serving engine: one model, one scheduler, one worker thread; both front-ends submit here.

Threads. Front-ends run on the asyncio event loop; they hand a request's fields to ``parse`` (the
one validation of a request: the protocol's field rules and the model's observation rules, the
prompt tokenized once), then call the engine entry of its call, which ``submit``s it
(non-blocking: a full queue raises "overloaded" at once) and awaits its future. One worker
thread owns the model and every session-store call: it takes batches from the ``BatchQueue``
and settles each request's future through ``loop.call_soon_threadsafe``. The loop never waits
for the model.

Batches. Requests of different episodes are batched (never two of one episode: the queue hands
out the oldest request per episode), up to ``max_batch``, waiting at most
``max_queue_delay_ms`` after the first (default 0: a lone robot pays nothing). Control calls
(reset, end, snapshot, restore, set_writes) run one by one in the same worker, so every call of
an episode executes in arrival order. A batch runs:

1. hold every episode (``store.use``), classify its step: a repeat is answered from the cached
   reply, a wrong step fails, the rest run;
2. prepare observations; gather the states (``store.batcher``: zero-copy when the slots are
   consecutive);
3. Act rows: actions with W held fixed; the replies are sent now, nothing else done first;
4. Observe rows: read-then-write, steps committed, replies sent;
5. once the loop has taken the Act replies: each cached (the steps of rows without a write
   committed), the scheduled writes committed, their steps committed; only then are the
   episodes released.

Writes are committed in place (no state-sized allocation) into the batch's states, which the
store's ``StateBatch.commit`` stores back (nothing to do when they are the slots themselves).

So an Act's write is off its reply's path, and the episode's next request (it waits in the queue
while the worker is busy) always sees it. A failed request changes nothing in its session: the
step is committed (with the reply, as msgpack bytes that snapshots carry) only after the state
is stored; requests are validated before any state is touched.

Fixed noise: an Act with ``noise_seed`` uses ``seeded_noise(seed, horizon, action_pad_dim)``
(documented in protos/README.md), so batched and unbatched runs are comparable.
"""

from __future__ import annotations

import asyncio
import enum
import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Mapping
from contextlib import AbstractContextManager, ExitStack, nullcontext
from dataclasses import dataclass, field
from functools import cache
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np
import torch
from torch.autograd.profiler import record_function

from t2mem.memory import FastState
from t2mem.observation import Observation
from t2mem.policy import PendingWrite, T2MemPolicy
from t2mem.timing import StageTimer
from t2mem_protos import wire
from t2mem_protos.calls import (
    ActRequest,
    CallSpec,
    EndRequest,
    ObserveRequest,
    ResetRequest,
    RestoreRequest,
    SetWritesRequest,
    SnapshotRequest,
    parse_request,
)
from t2mem_protos.errors import ErrorCode, T2MemError, invalid, protocol_error
from t2mem_server.batching import BatchQueue, QueueClosed, QueueFull
from t2mem_server.errors import as_protocol_error, internal_error, log_internal
from t2mem_server.metrics import ServerMetrics
from t2mem_server.profiling import TraceWindow
from t2mem_server.replication import Replication
from t2mem_sessions import Session, SessionStore, StateBatch, StateSpec, StepKind

log = logging.getLogger("t2mem.server")

IDLE_SWEEP_S = 1.0  # how often an idle worker expires episodes past the TTL
HANDOFF_WAIT_S = 0.002  # an Act's write waits at most this long for the event loop to take its reply


@cache  # a distribution lookup costs ~0.3 ms: not on every Metadata call
def server_version() -> str:
    try:
        return version("t2mem")
    except PackageNotFoundError:
        return "0+unknown"


def config_fingerprint(policy: T2MemPolicy) -> str:
    """Hash of the model config (and of the memory mode when it is off: pi0.5 is another model
    of the same weights): snapshots carry it and refuse to load into another model."""
    text = json.dumps(policy.cfg.to_dict(), sort_keys=True)
    if not policy.memory_on:
        text += "|memory=off"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def seeded_noise(
    seed: int, horizon: int, action_pad_dim: int, out: torch.Tensor | None = None
) -> torch.Tensor:
    """The initial noise of an Act with ``noise_seed``: float32 [horizon, action_pad_dim] on the CPU."""
    generator = torch.Generator(device="cpu").manual_seed(seed)
    return torch.randn((horizon, action_pad_dim), generator=generator, out=out)


class Call(enum.Enum):
    RESET = "reset"
    OBSERVE = "observe"
    ACT = "act"
    END = "end"
    SNAPSHOT = "snapshot"
    RESTORE = "restore"
    SET_WRITES = "set_writes"


@dataclass(frozen=True)
class EngineConfig:
    max_batch: int = 16
    max_queue_delay_ms: float = 0.0
    max_queue: int = 256  # requests waiting for a batch; more are refused as overloaded
    execution_horizon: int = 32
    write_stride: int = 16
    sync_timings: bool = False  # synchronize the device at stage boundaries (on while profiling)

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch: expected >= 1, got {self.max_batch}")
        if self.max_queue_delay_ms < 0:
            raise ValueError(f"max_queue_delay_ms: expected >= 0, got {self.max_queue_delay_ms}")
        if self.max_queue < 1:
            raise ValueError(f"max_queue: expected >= 1, got {self.max_queue}")


@dataclass(frozen=True)
class ModelInfo:
    """What Metadata answers (besides the front-end's own limits)."""

    model_name: str
    fingerprint: str
    cameras: tuple[str, ...]
    image_size: int
    proprio_dim: int
    action_dim: int
    action_pad_dim: int
    prediction_horizon: int
    execution_horizon: int
    write_stride: int
    max_prompt_tokens: int
    state_bytes: int
    device_sessions: int
    host_sessions: int
    disk_sessions: int
    idle_ttl_s: float | None
    max_batch: int


@dataclass
class Outcome:
    """The result of one call; front-ends turn it into their reply."""

    next_step: int | None = None
    writes_enabled: bool | None = None
    wrote: bool = False
    replayed: bool = False
    actions: np.ndarray | None = None  # [horizon, action_dim] float32
    data: bytes | None = None  # a snapshot
    timings: dict[str, float] = field(default_factory=dict)  # ms, keys "<stage>_ms"


@dataclass(frozen=True)
class CheckedObservation:
    """An observation that passed the request validation, with its prompt's token ids."""

    images: dict[str, np.ndarray]  # camera -> uint8 [H,W,3]
    state: np.ndarray  # float32 [proprio_dim], finite
    prompt: str
    token_ids: list[int]
    image_mask: dict[str, bool] | None = None  # camera -> shown (False: a padding camera)

    def __getitem__(self, key: str) -> Any:  # the observation-dict view the policy reads
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key, default)


@dataclass(eq=False)
class _Work:
    call: Call
    episode_id: str
    args: Any
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[Outcome]
    admitted: float
    settled: bool = False
    timings: dict[str, float] = field(default_factory=dict)
    reply: bytes | None = None  # the encoded reply, cached at commit
    session: Session | None = None
    picked: threading.Event = field(default_factory=threading.Event)  # set once the loop took the reply


class Engine:
    def __init__(
        self,
        policy: T2MemPolicy,
        store: SessionStore,
        config: EngineConfig,
        metrics: ServerMetrics,
        *,
        trace: TraceWindow | None = None,
    ) -> None:
        cfg = policy.cfg
        if not 1 <= config.execution_horizon <= cfg.horizon:
            raise ValueError(f"execution_horizon: expected 1..{cfg.horizon}, got {config.execution_horizon}")
        self.policy = policy
        self.store = store
        self.config = config
        self.metrics = metrics
        self._trace = trace
        self._sync = config.sync_timings or trace is not None
        self._spec = wire.ObservationSpec(tuple(cfg.cameras), cfg.proprio_dim)
        self._queue: BatchQueue[_Work] = BatchQueue(config.max_queue, key=lambda w: w.episode_id)
        self._batcher = store.batcher(config.max_batch)
        store.set_reply_check(self.check_cached_reply)  # a restored snapshot's reply must be ours
        self._generator = torch.Generator(device="cpu").manual_seed(int.from_bytes(os.urandom(8), "little"))
        self._thread = threading.Thread(target=self._worker, name="t2mem-engine", daemon=True)
        self.replication: Replication | None = (
            None  # a fleet replica's write-through (t2mem_server.replication)
        )
        caps = store.stats()["capacity"]
        self.info = ModelInfo(
            model_name=cfg.name,
            fingerprint=store.spec.fingerprint,
            cameras=tuple(cfg.cameras),
            image_size=cfg.vision.image_size,
            proprio_dim=cfg.proprio_dim,
            action_dim=cfg.action_dim,
            action_pad_dim=cfg.action_pad_dim,
            prediction_horizon=cfg.horizon,
            execution_horizon=config.execution_horizon,
            write_stride=config.write_stride,
            max_prompt_tokens=cfg.max_prompt_tokens,
            state_bytes=store.spec.nbytes,
            device_sessions=caps["device"]["episodes"],
            host_sessions=caps["host"]["episodes"],
            disk_sessions=caps["disk"]["episodes"],
            idle_ttl_s=store.config.idle_ttl_s,
            max_batch=config.max_batch,
        )

    @staticmethod
    def state_spec(policy: T2MemPolicy) -> StateSpec:
        """The session store's spec for this model's fast state (W0's shapes, device, fingerprint)."""
        return StateSpec.from_init(policy.init_states(), fingerprint=config_fingerprint(policy))

    def check_cached_reply(self, data: bytes) -> None:
        """Raise ``ValueError("expected ..., got ...")`` unless ``data`` is a reply ``_act`` /
        ``_observe`` caches: msgpack ``{"call": "observe", "wrote": bool}`` or ``{"call": "act",
        "wrote": bool, "actions": float32 [prediction_horizon, action_dim], finite}``."""
        cfg = self.policy.cfg
        try:
            reply = wire.unpackb(data)
        except Exception as exc:  # any undecodable bytes
            what = type(exc).__name__
            raise ValueError(f"expected a msgpack reply, got undecodable bytes ({what})") from None
        keys = {"observe": {"call", "wrote"}, "act": {"call", "wrote", "actions"}}
        call = reply.get("call") if isinstance(reply, dict) else None
        if not isinstance(call, str) or call not in keys or set(reply) != keys[call]:
            got = sorted(map(str, reply)) if isinstance(reply, dict) else type(reply).__name__
            raise ValueError(f"expected the keys of an act or observe reply, got {got}")
        if not isinstance(reply["wrote"], bool):
            raise ValueError(f"expected a bool 'wrote', got {type(reply['wrote']).__name__}")
        if call == "act":
            actions, shape = reply["actions"], (cfg.horizon, cfg.action_dim)
            if not isinstance(actions, np.ndarray) or actions.dtype != np.float32 or actions.shape != shape:
                array = isinstance(actions, np.ndarray)
                got = f"{actions.dtype} {list(actions.shape)}" if array else type(actions).__name__
                raise ValueError(f"expected actions float32 {list(shape)}, got {got}")
            if not np.isfinite(actions).all():
                raise ValueError("expected finite actions, got NaN or infinity")

    # -----------------------------------------------------------------------------------------
    # Lifecycle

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

    # -----------------------------------------------------------------------------------------
    # Validation: the one check of a request, before it is submitted

    def parse(self, call: CallSpec, fields: Mapping[str, Any]) -> Any:
        """The typed request of ``call`` (``t2mem_protos.calls``) from its fields, or ``invalid_argument``."""
        return parse_request(call, fields, self.check_observation)

    def check_observation(self, observation: object, field: str = "observation") -> CheckedObservation:
        """Validate one observation (cameras, shapes, dtypes, finite state) and tokenize its prompt
        (at most ``max_prompt_tokens`` tokens); the policy uses these tokens as they are."""
        obs = wire.check_observation(observation, self._spec, field)
        token_ids = self.policy.prompt_tokens(obs)
        limit = self.policy.cfg.max_prompt_tokens
        if len(token_ids) > limit:
            raise invalid(f"{field}.prompt", f"at most {limit} tokens", f"{len(token_ids)} tokens")
        return CheckedObservation(
            obs["images"], obs["state"], obs["prompt"], token_ids, obs.get("image_mask")
        )

    # -----------------------------------------------------------------------------------------
    # Calls (requests from ``parse``)

    async def reset(self, req: ResetRequest) -> Outcome:
        return await self._submit(Call.RESET, req.episode_id, req)

    async def observe(self, req: ObserveRequest) -> Outcome:
        return await self._submit(Call.OBSERVE, req.episode_id, req)

    async def act(self, req: ActRequest) -> Outcome:
        return await self._submit(Call.ACT, req.episode_id, req)

    async def end(self, req: EndRequest) -> Outcome:
        return await self._submit(Call.END, req.episode_id, req)

    async def snapshot(self, req: SnapshotRequest) -> Outcome:
        return await self._submit(Call.SNAPSHOT, req.episode_id, req)

    async def restore(self, req: RestoreRequest) -> Outcome:
        return await self._submit(Call.RESTORE, req.episode_id, req)

    async def set_writes(self, req: SetWritesRequest) -> Outcome:
        return await self._submit(Call.SET_WRITES, req.episode_id, req)

    async def _submit(self, call: Call, episode_id: str, args: Any) -> Outcome:
        if self.replication is not None:  # the episode's last committed step is stored first
            await self.replication.admitted(episode_id)
        loop = asyncio.get_running_loop()
        work = _Work(call, episode_id, args, loop, loop.create_future(), time.perf_counter())
        self.store.request_started(episode_id)  # in flight (not idle) from admission until settled
        try:
            depth = self._queue.put(work)
        except QueueFull as full:
            self.store.request_finished(episode_id)
            raise protocol_error(
                ErrorCode.OVERLOADED,
                f"queue: expected fewer than {full.limit} waiting requests, got {full.depth}; retry later",
                retry_after_s=1,
                field="queue",
                depth=full.depth,
                limit=full.limit,
            ) from None
        except QueueClosed:
            self.store.request_finished(episode_id)
            raise protocol_error(
                ErrorCode.UNAVAILABLE, "server: shutting down, accepting no new requests"
            ) from None
        self.metrics.set_queue_depth(depth)
        try:
            return await work.future
        finally:
            self.store.request_finished(episode_id)

    # -----------------------------------------------------------------------------------------
    # Worker thread

    def _worker(self) -> None:
        delay = self.config.max_queue_delay_ms / 1e3
        if self._trace is not None:
            self._trace.start()
        try:
            while True:
                batch = self._queue.take(self.config.max_batch, delay, idle_timeout_s=IDLE_SWEEP_S)
                if batch is None:
                    return
                self.metrics.set_queue_depth(len(self._queue))
                if not batch:
                    self.store.expire_idle()
                    if self.replication is not None:  # free the slots of episodes now served elsewhere
                        self.replication.drop_moved()
                    continue
                self._run_batch(batch)
                if self._trace is not None:
                    self._trace.step()
        finally:
            if self._trace is not None:
                self._trace.stop()

    def _run_batch(self, batch: list[_Work]) -> None:
        started = time.perf_counter()
        self.metrics.observe_batch(len(batch))
        for w in batch:
            w.timings["queue_ms"] = (started - w.admitted) * 1e3
        steps = []
        for w in batch:
            if w.call in (Call.OBSERVE, Call.ACT):
                steps.append(w)
            else:
                self._control(w)
        if not steps:
            return
        try:
            with ExitStack() as held:
                self._step_batch(steps, held)
        except BaseException as exc:  # a bug: log it once, fail what is unsettled, keep the worker alive
            log_internal(exc, f"batch of {len(steps)} requests failed")
            err = internal_error(exc)
            for w in steps:
                if not w.settled:
                    self._fail(w, err)
            if not isinstance(exc, Exception):
                raise
        finally:
            if self.replication is not None:  # write-through of the committed steps, off the replies
                self.replication.after_steps(w.episode_id for w in steps)

    # -- control calls ---------------------------------------------------------------------------

    def _control(self, w: _Work) -> None:
        store, ep = self.store, w.episode_id
        try:
            with _region("t2mem.control"):
                if self.replication is not None:
                    self.replication.before_call(w.call.value, ep)
                out = Outcome(timings=w.timings)
                if w.call is Call.RESET:
                    store.reset(ep, writes_enabled=not w.args.disable_writes, keep_step=w.args.keep_step)
                    self._read_status(ep, out)
                elif w.call is Call.END:
                    store.end(ep)
                elif w.call is Call.SNAPSHOT:
                    self._read_status(ep, out)
                    out.data = store.export_snapshot(ep)
                elif w.call is Call.RESTORE:
                    store.import_snapshot(ep, w.args.data, keep_step=w.args.keep_step)
                    self._read_status(ep, out)
                elif w.call is Call.SET_WRITES:
                    with store.use(ep) as session:
                        session.set_writes(w.args.enabled)
                        out.writes_enabled = session.writes_enabled
                        out.next_step = session.next_step
        except Exception as exc:
            self._fail(w, exc)
            return
        if self.replication is not None and w.call in (Call.RESET, Call.RESTORE, Call.SET_WRITES, Call.END):
            then = lambda _err, w=w, out=out: self._settle(w, out)  # noqa: E731 (answered once stored)
            if w.call is Call.END:
                self.replication.delete_then(ep, then)
            else:
                self.replication.store_then(ep, then)
            return
        self._settle(w, out)

    def _read_status(self, episode_id: str, out: Outcome) -> None:
        with self.store.use(episode_id) as session:
            out.next_step = session.next_step
            out.writes_enabled = session.writes_enabled

    # -- observe / act ---------------------------------------------------------------------------

    def _step_batch(self, steps: list[_Work], held: ExitStack) -> None:
        rows: list[_Work] = []
        for w in steps:
            try:
                if self.replication is not None:
                    self.replication.before_call(w.call.value, w.episode_id)
                session = held.enter_context(self.store.use(w.episode_id))
                kind = session.classify(w.args.step)
                if kind is StepKind.REPEAT:
                    self._settle(w, self._replay(w, session))
                    continue
            except Exception as exc:
                self._fail(w, exc)
                continue
            w.session = session
            rows.append(w)
        prepared = self._prepare(rows)
        acts = [(w, o) for w, o in prepared if w.call is Call.ACT]
        observes = [(w, o) for w, o in prepared if w.call is Call.OBSERVE]
        ordered = acts + observes  # acts first: their states are the first rows of the batch
        if not ordered:
            return
        obs = Observation.cat([o for _, o in ordered])
        batch = self._batcher.gather([w.session for w, _ in ordered])
        na = len(acts)
        act_rows = [w for w, _ in acts]
        if act_rows:
            pending, writes, actions = self._act(act_rows, obs.rows(slice(0, na)), batch.rows(0, na))
        if observes:
            observe_rows = [w for w, _ in observes]
            try:
                self._observe(observe_rows, obs.rows(slice(na, None)), batch, na)
            except Exception as exc:  # the Act rows' writes still land
                for w in observe_rows:
                    if not w.settled:
                        self._fail(w, exc)
        if act_rows:
            # Hand the GIL to the event loop until it has taken the replies (at most
            # HANDOFF_WAIT_S): caching the replies and the write's Python set-up would otherwise
            # hold it while the loop encodes and sends them.
            deadline = time.perf_counter() + HANDOFF_WAIT_S
            for w in act_rows:
                w.picked.wait(max(0.0, deadline - time.perf_counter()))
            self._cache_act_replies(act_rows, writes, actions)
            if pending is not None:
                self._commit_act_writes(act_rows, pending, writes, batch)

    def _prepare(self, rows: list[_Work]) -> list[tuple[_Work, Observation]]:
        """Model inputs per row; a row that fails is settled with its error and left out."""
        timer = StageTimer(self._sync, self.policy.device)
        kept = []
        with _region("t2mem.prepare"), timer.stage("prepare"):
            for w in rows:
                obs = w.args.observation
                try:
                    kept.append((w, self.policy.prepare_checked([obs], [obs.token_ids])))
                except Exception as exc:
                    self._fail(w, exc)
        for w, _ in kept:
            w.timings["prepare_ms"] = timer.ms["prepare"]
        return kept

    def _act(
        self, rows: list[_Work], obs: Observation, states: list[FastState]
    ) -> tuple[PendingWrite | None, list[bool], np.ndarray]:
        """Actions for the rows; replies sent at once (nothing else is done between the model and
        them). Returns the pending write, who writes, and the actions ``[B,H,action_dim]``."""
        cfg = self.policy.cfg
        noise = torch.empty(len(rows), cfg.horizon, cfg.action_pad_dim)
        for i, w in enumerate(rows):
            if w.args.noise_seed is None:
                torch.randn((cfg.horizon, cfg.action_pad_dim), generator=self._generator, out=noise[i])
            else:
                seeded_noise(w.args.noise_seed, cfg.horizon, cfg.action_pad_dim, out=noise[i])
        writes = [w.args.write and w.session.writes_enabled for w in rows]
        mask = torch.tensor(writes, dtype=torch.bool)
        with _region("t2mem.act"):
            res = self.policy.act(
                obs, states, noise=noise, write=mask if any(writes) else False, sync=self._sync
            )
        actions = res.actions.detach().to("cpu", torch.float32).numpy()
        for i, w in enumerate(rows):
            w.timings.update({f"{k}_ms": v for k, v in res.timings.items()})
            w.timings["write_ms"] = 0.0  # the write lands after the reply
            self._settle(w, Outcome(wrote=writes[i], actions=actions[i].copy(), timings=w.timings))
        return res.pending, writes, actions

    def _cache_act_replies(self, rows: list[_Work], writes: list[bool], actions: np.ndarray) -> None:
        """Each Act row's reply as its session caches it (msgpack); the steps of rows that do not
        write are committed now, those that write once their write is stored."""
        for i, w in enumerate(rows):
            w.reply = wire.packb({"call": "act", "actions": actions[i], "wrote": writes[i]})
            if not writes[i]:
                w.session.commit(w.args.step, w.reply)

    def _observe(self, rows: list[_Work], obs: Observation, batch: StateBatch, start: int) -> None:
        """Read-then-write of rows ``start:`` of ``batch``; steps committed, replies sent."""
        writes = [w.session.writes_enabled for w in rows]
        with _region("t2mem.observe"):
            res = self.policy.observe(
                obs,
                batch.rows(start, start + len(rows)),
                mask=torch.tensor(writes, dtype=torch.bool),
                in_place=True,
                sync=self._sync,
            )
            batch.commit([start + i for i, wrote in enumerate(writes) if wrote])
        for i, w in enumerate(rows):
            w.timings.update({f"{k}_ms": v for k, v in res.timings.items()})
            w.reply = wire.packb({"call": "observe", "wrote": writes[i]})
            w.session.commit(w.args.step, w.reply)
            self._settle(w, Outcome(wrote=writes[i], timings=w.timings))

    def _commit_act_writes(
        self, rows: list[_Work], pending: PendingWrite, writes: list[bool], batch: StateBatch
    ) -> None:
        with _region("t2mem.write"):
            res = self.policy.commit_write(pending, in_place=True, sync=self._sync)
            batch.commit([i for i, wrote in enumerate(writes) if wrote])
        self.metrics.observe_stage("act", "write", res.timings["write"] / 1e3)
        for w, wrote in zip(rows, writes):
            if wrote:
                w.session.commit(w.args.step, w.reply)

    def _replay(self, w: _Work, session: Session) -> Outcome:
        cached = wire.unpackb(session.cached_reply)
        if cached["call"] != w.call.value:
            raise protocol_error(
                ErrorCode.WRONG_STEP,
                f"step: step {w.args.step} of episode {w.episode_id!r} was a call to {cached['call']}; "
                f"repeat it with {cached['call']}, or send step {session.next_step}",
                field="step",
                expected=session.next_step,
                got=w.args.step,
            )
        return Outcome(wrote=cached["wrote"], replayed=True, actions=cached.get("actions"), timings=w.timings)

    # -- settling futures (worker thread -> event loop) -------------------------------------------

    def _settle(self, w: _Work, out: Outcome) -> None:
        if self.replication is not None and w.call in (Call.OBSERVE, Call.ACT) and not out.replayed:
            self.replication.step_answered(w.episode_id, w.args.step)  # its next call waits for the store
        w.settled = True
        w.loop.call_soon_threadsafe(_resolve, w.future, out, None, w.picked)

    def _fail(self, w: _Work, exc: BaseException) -> None:
        w.settled = True
        w.loop.call_soon_threadsafe(_resolve, w.future, None, as_protocol_error(exc), w.picked)


def _resolve(
    future: asyncio.Future[Outcome],
    out: Outcome | None,
    err: T2MemError | None,
    picked: threading.Event | None = None,
) -> None:
    if not future.done():  # done: the client went away
        if err is not None:
            future.set_exception(err)
        else:
            future.set_result(out)
    if picked is not None:  # after the handler's next step (the reply encoded and handed to gRPC)
        future.get_loop().call_soon(picked.set)


def _region(name: str) -> AbstractContextManager[Any]:
    """A ``record_function`` region while a torch profiler records (``--profile-dir`` or one
    around the process), else nothing: entering one costs a dozen Python calls per region."""
    return record_function(name) if torch.autograd.profiler._is_profiler_enabled else _NO_REGION


_NO_REGION = nullcontext()
