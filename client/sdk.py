"""``T2MemClient``: one episode at a time against a T2Mem server, ``act(obs)`` from any robot loop.

    with T2MemClient("127.0.0.1:50051") as policy:           # or transport="http"
        policy.reset(prompt="lift the cup hiding the red cube")
        policy.observe_demo(demo_frames)                    # optional demonstration prefix
        while not done:
            obs, done = robot.step(policy.act(obs))          # one action per control step
    # leaving the block ends the episode (frees its state on the server)

``act`` runs the episode protocol (``client.schedule``): an ``Act`` with the scheduled write at
each chunk boundary, an ``Observe`` of the midpoint observation, the chunk's actions in between.
Every call carries the episode's next step number; a lost connection or a deadline re-sends the
same step (the server answers a repeat from its cache and writes nothing), protocol errors surface
as ``client.errors`` exceptions. Not thread-safe: one client per robot loop.
"""

from __future__ import annotations

import contextlib
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np

from client.errors import EpisodeExpired, EpisodeNotFound, T2MemError
from client.messages import ActReply, Metadata, ObserveReply, RestoreReply, SnapshotReply
from client.retry import RetryPolicy, call_with_retries
from client.schedule import Horizons, WriteSchedule, plan_step
from client.transports import Transport, make_transport
from client.wire import ObservationSpec, check_observation

PROTOCOL_VERSION = 1  # the t2mem.v1 protocol this client speaks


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


class T2MemClient:
    """A T2Mem policy behind ``address`` (``host:port``; for HTTP also ``http(s)://host:port``).

    Args:
        transport: ``"grpc"``, ``"http"``, or a ``client.transports.Transport`` to use as is.
        token: the server's bearer token, if it has one.
        timeout_s: deadline of one call attempt.
        retries: attempts after the first on unavailability, overload or a deadline.
        execution_horizon, write_stride: override the server's (Metadata) values.
        on_call: told of every server call (``CallRecord``), e.g. to collect latencies.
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
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s: expected > 0, got {timeout_s}")
        self._transport = (
            make_transport(transport, address, token) if isinstance(transport, str) else transport
        )
        self.address = address
        self.timeout_s = timeout_s
        self.retry_policy = retry_policy or RetryPolicy(retries=retries)
        self.on_call = on_call
        self._overrides = (execution_horizon, write_stride)
        self._metadata: Metadata | None = None
        self._horizons: Horizons | None = None
        self._spec: ObservationSpec | None = None
        self.episode_id: str | None = None
        self.prompt: str | None = None
        self.schedule = WriteSchedule()
        self.next_step = 0  # the step number of the episode's next Act / Observe
        self.t = 0  # control steps taken by ``act`` in this episode
        self._chunk: np.ndarray | None = None  # float32 [prediction_horizon, action_dim]
        self._noise_seed: int | None = None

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
        episode_id = episode_id or f"ep-{uuid.uuid4().hex}"
        reply = self._call("Reset", {"episode_id": episode_id, "disable_writes": disable_writes})
        self.episode_id = episode_id
        self.prompt = prompt
        self.schedule = schedule or WriteSchedule()
        self.next_step = reply.next_step
        self.t = 0
        self._chunk = None
        self._noise_seed = noise_seed
        return episode_id

    def observe(self, obs: Mapping[str, Any]) -> ObserveReply:
        """Read-then-write of one observation (its write is skipped if the episode's are off)."""
        request = {"episode_id": self._episode(), "step": self.next_step, "observation": self._obs(obs)}
        reply: ObserveReply = self._call("Observe", request)
        self.next_step += 1
        return reply

    def observe_demo(self, frames: Sequence[Mapping[str, Any]], offset: int | None = None) -> list[int]:
        """Observe a demonstration prefix at the write stride; returns the frame indices sent.

        Frames ``offset, offset + stride, ...`` (``offset`` defaults to ``stride // 2``), or the
        frames the episode's ``WriteSchedule`` permits, in order.
        """
        indices = self.schedule.demo_indices(len(frames), self.horizons.write_stride, offset)
        for i in indices:
            self.observe(frames[i])
        return indices

    def infer(
        self, obs: Mapping[str, Any], write: bool | None = None, noise_seed: int | None = None
    ) -> np.ndarray:
        """The raw action chunk for ``obs``: float32 ``[prediction_horizon, action_dim]``.

        ``write``: commit this observation's write after the actions (default: the schedule's
        ``execution`` flag). Does not move ``act``'s place in its chunk.
        """
        write = self.schedule.execution if write is None else write
        return self._act(obs, write, noise_seed).actions

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The action for this control step: float32 ``[action_dim]`` (runs the episode protocol)."""
        plan = plan_step(self.t, self.horizons, self.schedule.execution)
        if plan.replan:
            seed = None if self._noise_seed is None else self._noise_seed + self.t
            self._chunk = self._act(obs, plan.write, seed).actions
        elif plan.write:
            self.observe(obs)
        assert self._chunk is not None  # step 0 always replans
        self.t += 1
        return self._chunk[plan.index].copy()

    def set_writes(self, enabled: bool) -> bool:
        """Enable or disable the episode's memory writes from now on; returns the new setting."""
        return self._call("SetWrites", {"episode_id": self._episode(), "enabled": enabled}).enabled

    def snapshot(self) -> SnapshotReply:
        """The episode's fast state, next step, cached reply and write flag (safetensors bytes)."""
        return self._call("Snapshot", {"episode_id": self._episode()})

    def restore(self, data: bytes, keep_step: bool = False) -> RestoreReply:
        """Load a snapshot into the episode: with ``keep_step`` only the memory (a donor memory, the
        "replace content" intervention), else also its step, cached reply and write flag."""
        reply: RestoreReply = self._call(
            "Restore", {"episode_id": self._episode(), "data": data, "keep_step": keep_step}
        )
        self.next_step = reply.next_step
        return reply

    def end(self) -> None:
        """Free the episode's state on the server (nothing to do without an episode)."""
        if self.episode_id is None:
            return
        retried: list[int] = []
        try:
            self._call("End", {"episode_id": self.episode_id}, retried.append)
        except EpisodeNotFound:
            if not retried:  # a retried End may find its first attempt already took effect
                raise
        finally:
            self.episode_id = None
            self._chunk = None

    def close(self) -> None:
        """End the episode, if any, and close the connection."""
        try:
            self.end()
        finally:
            self._transport.close()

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
            self._transport.close()

    # -- internals ----------------------------------------------------------------------------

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
        self, method: str, request: dict[str, Any], on_retry: Callable[[int], None] | None = None
    ) -> Any:
        attempts = [1]

        def retried(attempt: int, _: T2MemError) -> None:
            attempts[0] = attempt + 1
            if on_retry is not None:
                on_retry(attempt)

        started = time.perf_counter()
        reply = call_with_retries(
            lambda: self._transport.call(method, request, self.timeout_s), self.retry_policy, on_retry=retried
        )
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
                )
            )
        return reply
