"""``T2MemClient``: one episode at a time against a T2Mem server, ``act(obs)`` from any robot loop.

    with T2MemClient("127.0.0.1:50051") as policy:           # or transport="http"
        policy.reset(prompt="lift the cup hiding the red cube")
        policy.observe_demo(demo_frames)                    # optional demonstration prefix
        while not done:
            obs, done = robot.step(policy.act(obs))          # one action per control step
    # leaving the block ends the episode (frees its state on the server)

``act`` runs the episode protocol (``t2mem_client.schedule``): an ``Act`` with the scheduled write at
each chunk boundary, an ``Observe`` of the midpoint observation, the chunk's actions in between.
Every call carries the episode's next step number; a lost connection or a deadline re-sends the
same step (the server answers a repeat from its cache and writes nothing), protocol errors surface
as ``t2mem_client.errors`` exceptions. Not thread-safe: one client per robot loop.

What blocks. Writes leave the control loop: the midpoint ``Observe`` and the demonstration
prefix (``observe_demo``) go to the episode's background lane, one thread that sends them in
order, one call at a time, with the same step numbers and retries as a foreground call, and
``act`` / ``observe_demo`` return at once. The episode's next foreground call (the ``Act`` at a
boundary, ``observe``, ``infer``, ``snapshot``, ``restore``, ``set_writes``, ``end``) first waits
for the lane to empty, so the server sees the episode's steps in order. An error of a background
call is raised by the episode's next ``act`` or call (the same exception class a foreground call
raises); the calls queued behind it are dropped unsent, ``next_step`` returns to the failed step,
and the episode goes on from there. With ``replan_lead`` the next chunk is also requested in the
lane, ``K`` ticks before its boundary, and ``act`` does not block at boundaries either (see
``t2mem_client.schedule``); it waits only if the current chunk runs out before the next one arrives.
Observations sent in the background are copied first: the caller may reuse its buffers.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import statistics
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from t2mem_client.errors import EpisodeExpired, EpisodeNotFound, T2MemError, WrongStep
from t2mem_client.retry import RetryPolicy, call_with_retries
from t2mem_client.schedule import (
    Horizons,
    WriteSchedule,
    auto_lead,
    check_replan_lead,
    chunk_index,
    max_replan_lead,
    plan_step,
)
from t2mem_client.transports import Transport, make_transport
from t2mem_protos.calls import PROTOCOL_VERSION  # the t2mem.v1 protocol this client speaks
from t2mem_protos.messages import ActReply, Metadata, ObserveReply, RestoreReply, SnapshotReply
from t2mem_protos.wire import ObservationSpec, check_observation

LATENCY_WINDOW = 8  # Act latencies kept for replan_lead="auto" (it hides the largest)
TICK_WINDOW = 32  # intervals between act calls kept to measure the control period


@dataclass(frozen=True)
class CallRecord:
    """One server call as the client saw it."""

    method: str  # "Act", "Observe", ...
    step: int | None  # the episode step it carried (None for calls without one)
    latency_ms: float  # wall time of the call, retries and backoff included
    attempts: int  # 1 + the retries it took
    timings: dict[str, float]  # the server's per-stage timings of the reply that came back
    wrote: bool  # the call wrote (Observe) or scheduled a write (Act); False with writes disabled
    replayed: bool  # the server answered a repeat of the step from its cache
    background: bool = False  # sent from the episode's background lane (the control loop did not wait)


@dataclass
class _Background:
    """A call queued in the background lane."""

    method: str
    step: int
    submitted: float  # time.perf_counter() when queued
    future: concurrent.futures.Future[tuple[Any, float]]  # (reply, completion time)
    anchor: int | None = None  # an early Act: the control step of its observation
    boundary: int | None = None  # an early Act: the boundary whose chunk it is


@dataclass(frozen=True)
class _Chunk:
    actions: np.ndarray  # float32 [prediction_horizon, action_dim]
    anchor: int  # the control step of the observation it was computed from: chunk[t - anchor]
    boundary: int  # the first control step it executes


class _Skipped(Exception):
    """A background call not sent because an earlier one of the lane failed."""


class T2MemClient:
    """A T2Mem policy behind ``address`` (``host:port``; for HTTP also ``http(s)://host:port``).

    Args:
        transport: ``"grpc"``, ``"http"``, or a ``t2mem_client.transports.Transport`` to use as is.
        token: the server's bearer token, if it has one.
        timeout_s: deadline of one call attempt.
        retries: attempts after the first on unavailability, overload or a deadline.
        execution_horizon, write_stride: override the server's (Metadata) values.
        on_call: told of every server call (``CallRecord``), e.g. to collect latencies; calls of
            the background lane tell it from the lane's thread.
        replan_lead: None (replan at the boundary, blocking), ``K`` ticks (request each chunk
            ``K`` control steps before its boundary, ``1 .. t2mem_client.schedule.max_replan_lead``), or
            ``"auto"`` (the largest of the last Act latencies in ticks of the control period,
            plus one).
        control_hz: the robot's control rate, for ``replan_lead="auto"``; measured from the
            intervals between ``act`` calls when None.
        max_in_flight: background calls queued or on the wire before the next one waits.
        tls, root_certs: TLS to the server (both transports): ``tls=True`` verifies it against
            the system's roots, ``root_certs=PATH`` against a PEM bundle (a private CA); either
            turns TLS on (``t2mem_client.transports``).
    """

    def __init__(
        self,
        address: str,
        transport: str | Transport = "grpc",
        token: str | None = None,
        timeout_s: float = 30.0,
        retries: int = 3,
        *,
        retry_policy: RetryPolicy | None = None,
        execution_horizon: int | None = None,
        write_stride: int | None = None,
        on_call: Callable[[CallRecord], None] | None = None,
        replan_lead: int | str | None = None,
        control_hz: float | None = None,
        max_in_flight: int = 4,
        tls: bool = False,
        root_certs: str | Path | None = None,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s: expected > 0, got {timeout_s}")
        if replan_lead is not None and replan_lead != "auto":
            if isinstance(replan_lead, bool) or not isinstance(replan_lead, int) or replan_lead < 1:
                raise ValueError(f"replan_lead: expected None, 'auto' or ticks >= 1, got {replan_lead!r}")
        if control_hz is not None and not control_hz > 0:
            raise ValueError(f"control_hz: expected > 0 (Hz), got {control_hz}")
        if isinstance(max_in_flight, bool) or not isinstance(max_in_flight, int) or max_in_flight < 1:
            raise ValueError(f"max_in_flight: expected an integer >= 1, got {max_in_flight!r}")
        self._transport = (
            make_transport(transport, address, token, tls=tls, root_certs=root_certs)
            if isinstance(transport, str)
            else transport
        )
        self.address = address
        self.timeout_s = timeout_s
        self.retry_policy = retry_policy or RetryPolicy(retries=retries)
        self.on_call = on_call
        self.replan_lead = replan_lead
        self.control_hz = control_hz
        self.max_in_flight = max_in_flight
        self._overrides = (execution_horizon, write_stride)
        self._metadata: Metadata | None = None
        self._horizons: Horizons | None = None
        self._spec: ObservationSpec | None = None
        self.episode_id: str | None = None
        self.prompt: str | None = None
        self.schedule = WriteSchedule()
        self.next_step = 0  # the step number of the episode's next Act / Observe
        self.t = 0  # control steps taken by ``act`` in this episode
        self._chunk: _Chunk | None = None  # the chunk ``act`` executes now
        self._noise_seed: int | None = None
        self._lane: concurrent.futures.ThreadPoolExecutor | None = None  # one thread: calls in order
        self._lane_failed = threading.Event()  # set by the lane when a call fails; later ones skip
        self._inflight: deque[_Background] = deque()  # queued or on the wire, oldest first
        self._ready: deque[_Chunk] = deque()  # early chunks received, not yet at their boundary
        self._next_boundary = 0  # the boundary whose chunk is requested next (replan_lead)
        self._act_latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)  # seconds
        self._tick_intervals: deque[float] = deque(maxlen=TICK_WINDOW)  # seconds between act calls
        self._last_tick: float | None = None
        self._last_step_call: tuple[str, dict[str, Any]] | None = None  # repeated if a fleet lost it

    # -- server description -------------------------------------------------------------------

    @property
    def metadata(self) -> Metadata:
        """The server's Metadata (fetched once)."""
        if self._metadata is None:
            meta: Metadata = self._call("Metadata", {})
            if meta.protocol_version != PROTOCOL_VERSION:
                raise T2MemError(
                    f"protocol_version: expected {PROTOCOL_VERSION}, got {meta.protocol_version} "
                    f"(server {meta.server_version} at {self.address})"
                )
            self._metadata = meta
        return self._metadata

    @property
    def horizons(self) -> Horizons:
        """Prediction / execution horizons and write stride: the server's, with the overrides."""
        if self._horizons is None:
            meta = self.metadata
            execution, stride = self._overrides
            self._horizons = Horizons(
                prediction=meta.prediction_horizon,
                execution=meta.execution_horizon if execution is None else execution,
                write_stride=meta.write_stride if stride is None else stride,
            )
        return self._horizons

    @property
    def pending(self) -> int:
        """Background calls of the episode not yet settled (queued, on the wire, or answered)."""
        return len(self._inflight)

    # -- episode ------------------------------------------------------------------------------

    def reset(
        self,
        episode_id: str | None = None,
        prompt: str | None = None,
        *,
        disable_writes: bool = False,
        schedule: WriteSchedule | None = None,
        noise_seed: int | None = None,
    ) -> str:
        """Start an episode (the current one, if any, is ended first); returns its ID.

        ``episode_id``: a fresh unique ID when None. ``prompt``: used for observations without
        one. ``disable_writes``: every memory write of the episode is skipped server-side (the
        "disable writing" intervention: calls and their cadence stay the same). ``schedule``:
        which prefix frames and whether execution steps write (``WriteSchedule``).
        ``noise_seed``: the chunk at control step ``t`` uses initial noise seed
        ``noise_seed + t`` (reproducible rollouts); drawn by the server when None.
        """
        if self.episode_id is not None:
            with contextlib.suppress(EpisodeNotFound, EpisodeExpired):  # already gone on the server
                self.end()
        if self.replan_lead is not None:
            check_replan_lead(self.replan_lead, self.horizons)
        episode_id = episode_id or f"ep-{uuid.uuid4().hex}"
        reply = self._call("Reset", {"episode_id": episode_id, "disable_writes": disable_writes})
        self.episode_id = episode_id
        self.prompt = prompt
        self.schedule = schedule or WriteSchedule()
        self.next_step = reply.next_step
        self.t = 0
        self._chunk = None
        self._ready.clear()
        self._next_boundary = 0
        self._tick_intervals.clear()
        self._last_tick = None
        self._noise_seed = noise_seed
        return episode_id

    def observe(self, obs: Mapping[str, Any]) -> ObserveReply:
        """Read-then-write of one observation (its write is skipped if the episode's are off).

        Blocking: waits for the background lane first, then for this call's reply.
        """
        self.wait()
        request = {"episode_id": self._episode(), "step": self.next_step, "observation": self._obs(obs)}
        reply: ObserveReply = self._call("Observe", request)
        self.next_step += 1
        return reply

    def observe_demo(self, frames: Sequence[Mapping[str, Any]], offset: int | None = None) -> list[int]:
        """Observe a demonstration prefix at the write stride; returns the frame indices queued.

        Frames ``offset, offset + stride, ...`` (``offset`` defaults to ``stride // 2``), or the
        frames the episode's ``WriteSchedule`` permits, in order. They are sent in the
        background (validated and copied here); this returns once all are queued, waiting only
        while ``max_in_flight`` calls are pending. ``wait()`` waits for their replies.
        """
        indices = self.schedule.demo_indices(len(frames), self.horizons.write_stride, offset)
        for i in indices:
            self._background("Observe", frames[i])
        return indices

    def wait(self) -> None:
        """Wait for every background call of the episode; raises the first one's error, if any."""
        self._settle(wait=True)

    def infer(
        self, obs: Mapping[str, Any], write: bool | None = None, noise_seed: int | None = None
    ) -> np.ndarray:
        """The raw action chunk for ``obs``: float32 ``[prediction_horizon, action_dim]``.

        ``write``: commit this observation's write after the actions (default: the schedule's
        ``execution`` flag). Does not move ``act``'s place in its chunk. Blocking.
        """
        write = self.schedule.execution if write is None else write
        self.wait()
        return self._act(obs, write, noise_seed).actions

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The action for this control step: float32 ``[action_dim]`` (runs the episode protocol).

        Blocks at a chunk boundary for the Act (and for a midpoint write still in flight) unless
        ``replan_lead`` is set; a scheduled midpoint write is queued, not waited for. ``obs`` is
        checked on every tick (``InvalidArgument`` naming the field), also on one served from the
        chunk without a call: a robot loop learns of a bad camera or a NaN state at once.
        """
        self._settle(wait=False)
        obs = self._obs(obs)  # every tick, sent or not: bad input is refused at once, whatever the tick
        now = time.perf_counter()
        if self._last_tick is not None:
            self._tick_intervals.append(now - self._last_tick)
        self._last_tick = now
        t, horizons = self.t, self.horizons
        if self.replan_lead is None:
            plan = plan_step(t, horizons, self.schedule.execution)
            if plan.replan:
                self.wait()
                self._chunk = self._replan(obs, t, plan.write)
            elif plan.write:
                self._background("Observe", obs)
        else:
            self._act_ahead(obs, t, horizons)
        action = self._action(obs, t)
        self.t += 1
        return action

    def set_writes(self, enabled: bool) -> bool:
        """Enable or disable the episode's memory writes from now on; returns the new setting."""
        self.wait()
        return self._call("SetWrites", {"episode_id": self._episode(), "enabled": enabled}).enabled

    def snapshot(self) -> SnapshotReply:
        """The episode's fast state, next step, cached reply and write flag (safetensors bytes)."""
        self.wait()
        return self._call("Snapshot", {"episode_id": self._episode()})

    def restore(self, data: bytes, keep_step: bool = False) -> RestoreReply:
        """Load a snapshot into the episode: with ``keep_step`` only the memory (a donor memory, the
        "replace content" intervention), else also its step, cached reply and write flag."""
        self.wait()
        reply: RestoreReply = self._call(
            "Restore", {"episode_id": self._episode(), "data": data, "keep_step": keep_step}
        )
        self.next_step = reply.next_step
        return reply

    def end(self) -> None:
        """Free the episode's state on the server (nothing to do without an episode).

        Waits for the background lane first; its error, if any, is raised after the End.
        """
        if self.episode_id is None:
            return
        retried: list[int] = []
        try:
            self.wait()
        finally:
            try:
                self._call("End", {"episode_id": self.episode_id}, retried.append)
            except EpisodeNotFound:
                if not retried:  # a retried End may find its first attempt already took effect
                    raise
            finally:
                self.episode_id = None
                self._chunk = None
                self._ready.clear()

    def close(self) -> None:
        """End the episode, if any, and close the connection."""
        try:
            self.end()
        finally:
            self._shutdown()

    def __enter__(self) -> T2MemClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            self.end()
        except T2MemError:
            if exc is None:  # do not hide the error that ended the block
                raise
        finally:
            self._shutdown()

    # -- internals: the act loop ----------------------------------------------------------------

    def _seed(self, t: int) -> int | None:
        return None if self._noise_seed is None else self._noise_seed + t

    def _replan(self, obs: Mapping[str, Any], t: int, write: bool) -> _Chunk:
        """A blocking Act anchored at step ``t`` (the lane is empty)."""
        started = time.perf_counter()
        actions = self._act(obs, write, self._seed(t)).actions
        self._act_latencies.append(time.perf_counter() - started)
        return _Chunk(actions, anchor=t, boundary=t)

    def _act_ahead(self, obs: Mapping[str, Any], t: int, horizons: Horizons) -> None:
        """``replan_lead``: queue this step's scheduled write and, ``K`` steps before the next
        boundary, the Act of that boundary's chunk; switch to a received chunk at its boundary."""
        writes = self.schedule.execution
        if self._chunk is None:  # the episode's first step: nothing to execute yet
            self.wait()
            self._chunk = self._replan(obs, t, writes and t % horizons.write_stride == 0)
            self._next_boundary = (t // horizons.execution + 1) * horizons.execution
            return
        if writes and t % horizons.write_stride == 0:  # before a request of the same step: it reads it
            self._background("Observe", obs)
        if t >= self._next_boundary - self._lead_ticks(horizons):
            boundary = self._next_boundary
            if boundary <= t:  # its request was dropped after a failure: the next boundary
                boundary = (t // horizons.execution + 1) * horizons.execution
            self._background("Act", obs, anchor=t, boundary=boundary, write=False, noise_seed=self._seed(t))
            self._next_boundary = boundary + horizons.execution
        self._take_ready(t)

    def _lead_ticks(self, horizons: Horizons) -> int:
        """The replan lead now: the fixed one, or ``auto_lead`` of what was measured (the largest
        lead until the control period has been measured)."""
        if self.replan_lead != "auto":
            assert isinstance(self.replan_lead, int)
            return self.replan_lead
        if self.control_hz is not None:
            period = 1.0 / self.control_hz
        elif len(self._tick_intervals) >= 4:
            period = statistics.median(self._tick_intervals)
        else:
            return max_replan_lead(horizons)
        if not self._act_latencies or period <= 0:
            return max_replan_lead(horizons)
        return auto_lead(max(self._act_latencies), period, horizons)

    def _take_ready(self, t: int) -> None:
        """Switch to the latest received chunk whose boundary has come."""
        while self._ready and self._ready[0].boundary <= t:
            self._chunk = self._ready.popleft()

    def _action(self, obs: Mapping[str, Any], t: int) -> np.ndarray:
        """``chunk[t - anchor]``; if the chunk ran out, wait for the next (or replan at once)."""
        assert self._chunk is not None
        prediction = self.horizons.prediction
        while chunk_index(t, self._chunk.anchor) >= prediction:
            if not any(e.method == "Act" for e in self._inflight):
                self.wait()
                self._chunk = self._replan(obs, t, write=False)
                break
            self._settle(wait=True, count=1)
            self._take_ready(t)
        return self._chunk.actions[chunk_index(t, self._chunk.anchor)].copy()

    # -- internals: the background lane --------------------------------------------------------

    def _background(self, method: str, obs: Mapping[str, Any], **fields: Any) -> None:
        """Queue ``method`` with the episode's next step (validated and copied now, sent in order)."""
        anchor, boundary = fields.pop("anchor", None), fields.pop("boundary", None)
        observation = _owned(self._obs(obs))
        while len(self._inflight) >= self.max_in_flight:
            self._settle(wait=True, count=1)
        request = {
            "episode_id": self._episode(),
            "step": self.next_step,
            "observation": observation,
            **fields,
        }
        if self._lane is None:
            self._lane = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="t2mem-lane")
        future = self._lane.submit(self._send_background, method, request)
        self._inflight.append(
            _Background(method, self.next_step, time.perf_counter(), future, anchor, boundary)
        )
        self.next_step += 1

    def _send_background(self, method: str, request: dict[str, Any]) -> tuple[Any, float]:
        """Runs on the lane's thread: the call, unless an earlier one failed."""
        if self._lane_failed.is_set():
            raise _Skipped(method)
        try:
            reply = self._call(method, request, background=True)
        except BaseException:
            self._lane_failed.set()
            raise
        return reply, time.perf_counter()

    def _settle(self, wait: bool, count: int | None = None) -> None:
        """Settle finished background calls, oldest first (with ``wait``: every one, or ``count``).

        An early Act's chunk goes to the received chunks. The first failure is raised here: the
        calls behind it are dropped and ``next_step`` goes back to its step.
        """
        settled = 0
        while self._inflight and (count is None or settled < count):
            entry = self._inflight[0]
            if not entry.future.done():
                if not wait:
                    return
                concurrent.futures.wait([entry.future])
            self._inflight.popleft()
            settled += 1
            error = entry.future.exception()
            if error is not None:
                self._drop_lane(entry)
                raise error
            reply, done = entry.future.result()
            if entry.method == "Act":
                assert entry.anchor is not None and entry.boundary is not None
                self._act_latencies.append(done - entry.submitted)
                self._ready.append(_Chunk(reply.actions, entry.anchor, entry.boundary))

    def _drop_lane(self, failed: _Background) -> None:
        """After ``failed``: drop the calls behind it (unsent), rewind the step, re-arm the lane."""
        dropped = list(self._inflight)
        self._inflight.clear()
        for entry in dropped:
            entry.future.cancel()
        concurrent.futures.wait([e.future for e in dropped])  # each one skips at once
        boundaries = [e.boundary for e in (failed, *dropped) if e.boundary is not None]
        if boundaries:
            self._next_boundary = min(boundaries)  # request those chunks again
        self.next_step = failed.step
        self._lane_failed.clear()

    def _shutdown(self) -> None:
        try:
            if self._lane is not None:
                self._lane.shutdown(wait=True, cancel_futures=True)
                self._lane = None
        finally:
            self._transport.close()

    # -- internals -------------------------------------------------------------------------------

    def _episode(self) -> str:
        if self.episode_id is None:
            raise RuntimeError("no episode: call reset() first")
        return self.episode_id

    def _obs(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """``obs`` checked against the server's cameras and proprio dim (state cast to float32)."""
        if self._spec is None:
            meta = self.metadata
            self._spec = ObservationSpec(tuple(c.name for c in meta.cameras), meta.proprio_dim)
        out = dict(obs)
        if "state" in out:
            out["state"] = np.asarray(out["state"], dtype=np.float32)
        if "prompt" not in out and self.prompt is not None:
            out["prompt"] = self.prompt
        return check_observation(out, self._spec)

    def _act(self, obs: Mapping[str, Any], write: bool, noise_seed: int | None) -> ActReply:
        request = {
            "episode_id": self._episode(),
            "step": self.next_step,
            "observation": self._obs(obs),
            "write": write,
            "noise_seed": noise_seed,
        }
        reply: ActReply = self._call("Act", request)
        self.next_step += 1
        return reply

    def _call(
        self,
        method: str,
        request: dict[str, Any],
        on_retry: Callable[[int], None] | None = None,
        background: bool = False,
    ) -> Any:
        attempts = [1]

        def retried(attempt: int, _: T2MemError) -> None:
            attempts[0] = attempt + 1
            if on_retry is not None:
                on_retry(attempt)

        def send() -> Any:
            call = lambda: self._transport.call(method, request, self.timeout_s)  # noqa: E731
            return call_with_retries(call, self.retry_policy, on_retry=retried)

        started = time.perf_counter()

        episode, repeats = request.get("episode_id"), 0
        while True:  # the lost-step rule, at most retries + 1 times (while a balancer's routing settles)
            try:
                reply = send()
            except WrongStep as error:
                if repeats > self.retry_policy.retries or not self._repeat_lost_step(
                    episode, error.expected, request.get("step")
                ):
                    raise
                repeats += 1
                continue
            if method != "Snapshot" or repeats > self.retry_policy.retries:
                break
            if not self._repeat_lost_step(episode, reply.next_step, self.next_step):
                break  # else it was of the state before the lost step: taken again after it
            repeats += 1
        if method in ("Act", "Observe"):
            self._last_step_call = (method, {**request, "observation": _owned(request["observation"])})
        if self.on_call is not None:
            self.on_call(
                CallRecord(
                    method=method,
                    step=request.get("step"),
                    latency_ms=(time.perf_counter() - started) * 1e3,
                    attempts=attempts[0],
                    timings=reply.timings,
                    wrote=getattr(reply, "wrote", False),
                    replayed=getattr(reply, "replayed", False),
                    background=background,
                )
            )
        return reply

    def _repeat_lost_step(self, episode_id: object, expected: int | None, step: object) -> bool:
        """The fleet rule (protos/README.md): told the expected step is the one before ``step``,
        the replica that answered it did not store it; repeat that call (True), then go on."""
        last = self._last_step_call
        if last is None or expected is None:
            return False
        method, previous = last
        if previous["episode_id"] != episode_id or previous["step"] != expected or step != expected + 1:
            return False
        call_with_retries(lambda: self._transport.call(method, previous, self.timeout_s), self.retry_policy)
        return True


def _owned(obs: dict[str, Any]) -> dict[str, Any]:
    """A checked observation with its own copies of the arrays (the caller may reuse its buffers).

    Copies every image and the state: 2 x 64x64x3 uint8 is 24 KiB, microseconds."""
    owned = {
        "images": {name: np.array(img, copy=True) for name, img in obs["images"].items()},
        "state": np.array(obs["state"], copy=True),
        "prompt": obs["prompt"],
    }
    if "image_mask" in obs:
        owned["image_mask"] = dict(obs["image_mask"])
    return owned
