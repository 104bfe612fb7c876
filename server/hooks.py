"""The engine's hooks, given at construction: a fleet replica's write-through, metrics, profiling.

Each is a protocol with a no-op default, so a single server, a test or a benchmark builds an
engine with none of them, and the engine never asks whether one is there.

``Replica``: where a fleet replica's write-through (``t2mem_server.replication.Replication``)
meets the engine. Its hook points, in the order a call meets them:

=================  ===========  =================================================================
hook               thread       when
=================  ===========  =================================================================
``admitted``       event loop   before a call is queued: it may return an awaitable the call
                                waits for (the episode's last committed step being stored)
``before_call``    worker       before the call touches its episode (lease, restore-on-miss);
                                may raise (the call fails, the episode unchanged)
``step_answered``  worker       an Observe/Act of a new step is about to be answered
``writing``        worker       an Act's deferred write is about to run (``AnnouncedWrite``: the
                                step's record may travel to the store while it runs)
``wrote``          worker       a step's memory write landed: its bindings K, V (per layer
                                ``[1,H,N,d]``, not to be modified) and the kernel path it took
``after_steps``    worker       the batch's sessions are released (export, queue the stores)
``changed``        worker       a call that changes an episode from outside the robot loop
                                (``CallSpec.changes``) ran: ``then(error)`` answers it once stored
``drop_moved``     worker       the worker is idle (free the slots of episodes served elsewhere)
``drain``          any          after the worker stopped: store what is unstored; how many
=================  ===========  =================================================================

``EngineMetrics``: queue depth, batch sizes and the stages measured off a reply's path (an Act's
write), implemented by ``t2mem_server.metrics.ServerMetrics``. ``BatchTrace``: a profiler window
over batches (``t2mem_server.profiling.TraceWindow``).

``CallRecorder``: the call runner's (``t2mem_server.calls``), on the event loop: ``admit`` a parsed
request before the engine sees it (it may return another: a noise seed filled in), ``finished``
once the engine is done with an admitted call (replied or failed), ``record`` a successful call
after its reply was handed to its transport. None of them may block. Implemented by
``t2mem_server.recording.Recorder`` (``t2mem-serve --record``).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import torch

Then = Callable[[BaseException | None], None]


@dataclass(frozen=True)
class AnnouncedWrite:
    """An Act's write about to run, and the step it completes: committed as ``next_step - 1`` with
    ``reply`` cached and the episode's ``writes_enabled``, by kernel ``path``, from the bindings
    ``keys``, ``values`` (per layer ``[1,H,N,d]``, which the write does not modify)."""

    next_step: int
    reply: object
    writes_enabled: bool
    keys: Sequence[torch.Tensor]
    values: Sequence[torch.Tensor]
    path: str


class Replica(Protocol):
    def admitted(self, episode_id: str) -> Awaitable[None] | None: ...

    def before_call(self, call: str, episode_id: str) -> None: ...

    def step_answered(self, episode_id: str, step: int) -> None: ...

    def writing(self, episode_id: str, write: AnnouncedWrite) -> None: ...

    def wrote(
        self, episode_id: str, keys: Sequence[torch.Tensor], values: Sequence[torch.Tensor], path: str
    ) -> None: ...

    def after_steps(self, episode_ids: Iterable[str]) -> None: ...

    def changed(self, call: str, episode_id: str, then: Then) -> None: ...

    def drop_moved(self) -> int: ...

    def drain(self) -> int: ...


class LocalReplica:
    """A single server: nothing is stored elsewhere; a changed episode is answered at once."""

    def admitted(self, episode_id: str) -> None:
        return None

    def before_call(self, call: str, episode_id: str) -> None:
        pass

    def step_answered(self, episode_id: str, step: int) -> None:
        pass

    def writing(self, episode_id: str, write: AnnouncedWrite) -> None:
        pass

    def wrote(
        self, episode_id: str, keys: Sequence[torch.Tensor], values: Sequence[torch.Tensor], path: str
    ) -> None:
        pass

    def after_steps(self, episode_ids: Iterable[str]) -> None:
        pass

    def changed(self, call: str, episode_id: str, then: Then) -> None:
        then(None)

    def drop_moved(self) -> int:
        return 0

    def drain(self) -> int:
        return 0


class EngineMetrics(Protocol):
    def set_queue_depth(self, depth: int) -> None: ...

    def observe_batch(self, size: int) -> None: ...

    def observe_stage(self, call: str, stage: str, seconds: float) -> None: ...

    def set_act_threads(self, rows: str, threads: int) -> None: ...


class NoMetrics:
    """Records nothing."""

    def set_queue_depth(self, depth: int) -> None:
        pass

    def observe_batch(self, size: int) -> None:
        pass

    def observe_stage(self, call: str, stage: str, seconds: float) -> None:
        pass

    def set_act_threads(self, rows: str, threads: int) -> None:
        pass


class BatchTrace(Protocol):
    def start(self) -> None: ...

    def step(self) -> None: ...

    def stop(self) -> None: ...


class NoTrace:
    """Profiles nothing."""

    def start(self) -> None:
        pass

    def step(self) -> None:
        pass

    def stop(self) -> None:
        pass


class CallRecorder(Protocol):
    def admit(self, call: Any, request: Any) -> Any: ...

    def finished(self, call: Any) -> None: ...

    def record(self, call: Any, request: Any, reply: Any, timings: dict[str, float], ctx: Any) -> None: ...


class NoRecorder:
    """Records nothing; admits every request as it is."""

    def admit(self, call: Any, request: Any) -> Any:
        return request

    def finished(self, call: Any) -> None:
        pass

    def record(self, call: Any, request: Any, reply: Any, timings: dict[str, float], ctx: Any) -> None:
        pass


LOCAL = LocalReplica()
NO_METRICS = NoMetrics()
NO_TRACE = NoTrace()
NO_RECORDER = NoRecorder()
