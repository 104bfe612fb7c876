"""The scheduler's data: a call on its way through the worker (``Work``) and the plan of a batch.

``plan_batch`` is the schedule of one batch of step calls (Observe, Act), a pure function of the
works and their held sessions: which are answered from the reply cache (a repeat of the last
step), which fail (the episode could not be held, a wrong step), which are answered with their
episode's pending error (an earlier Act's write refused after its reply), which run as acts and
which as observes. It reads each session's step protocol (``Session.classify``) and changes
nothing.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from t2mem_protos.calls import ActRequest, CallSpec, Request
from t2mem_protos.errors import T2MemError
from t2mem_protos.messages import Reply
from t2mem_server.errors import as_protocol_error
from t2mem_sessions import Session, StepKind
from t2mem_sessions.owners import Principal

Timings = dict[str, float]  # ms by the proto's Timings field names (``queue_ms`` ... ``total_ms``)


@dataclass(eq=False)
class Work:
    """One admitted call: its spec, its typed request, its timings, and where its reply goes.

    ``answer`` / ``fail`` settle it from the worker thread (once); ``taken`` is set once the event
    loop has taken the reply and run the handler's next step (its encoding and hand-off)."""

    call: CallSpec
    request: Request
    timings: Timings
    loop: asyncio.AbstractEventLoop | None = None
    future: asyncio.Future[Reply] | None = None
    admitted: float = 0.0
    who: Principal | None = None  # who made it (None: the server itself)
    settled: bool = False
    taken: threading.Event = field(default_factory=threading.Event)
    episode_id: str = field(init=False)  # the request's (read by the queue, the store, the plan)

    def __post_init__(self) -> None:
        self.episode_id = self.request.episode_id

    def answer(self, reply: Reply) -> None:
        self.settled = True
        self.loop.call_soon_threadsafe(_deliver, self.future, reply, None, self.taken)

    def fail(self, error: BaseException) -> None:
        """Settle with ``error`` as the client sees it (``as_protocol_error``: a bug is logged)."""
        self.settled = True
        self.loop.call_soon_threadsafe(_deliver, self.future, None, as_protocol_error(error), self.taken)


def _deliver(
    future: asyncio.Future[Reply], reply: Reply | None, error: T2MemError | None, taken: threading.Event
) -> None:
    """On the event loop: settle ``future`` (unless the client went away), then set ``taken`` on
    the loop's next turn (after the handler has encoded the reply and handed it to its transport)."""
    if not future.done():
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(reply)
    future.get_loop().call_soon(taken.set)


@dataclass(frozen=True)
class Row:
    """A work that runs on the model, with its held session."""

    work: Work
    session: Session


@dataclass(frozen=True)
class BatchPlan:
    replays: tuple[Row, ...] = ()  # repeats of the last step: answered from the cache
    failures: tuple[tuple[Work, BaseException], ...] = ()  # answered with the error
    pending: tuple[Row, ...] = ()  # answered with their session's pending error (then cleared)
    acts: tuple[Row, ...] = ()  # new Act steps, in arrival order
    observes: tuple[Row, ...] = ()  # new Observe steps, in arrival order

    @property
    def rows(self) -> tuple[Row, ...]:
        """The rows of the model's batch: acts first (their states are its first rows)."""
        return self.acts + self.observes


def plan_batch(works: Sequence[Work], sessions: Mapping[str, Session | BaseException]) -> BatchPlan:
    """The plan of a batch of step calls. ``sessions`` maps each work's episode to its held
    session, or to the error that holding it raised. A work fails when its episode could not be
    held or its step is neither the next one nor a repeat (``WrongStep``, ``InvalidArgument``);
    whatever its step, it is answered with its session's ``pending_error`` when there is one."""
    replays, failures, pending, acts, observes = [], [], [], [], []
    for work in works:
        session = sessions[work.episode_id]
        if isinstance(session, BaseException):
            failures.append((work, session))
            continue
        if session.pending_error is not None:
            pending.append(Row(work, session))
            continue
        try:
            kind = session.classify(work.request.step)
        except T2MemError as err:
            failures.append((work, err))
            continue
        if kind is StepKind.REPEAT:
            replays.append(Row(work, session))
        elif isinstance(work.request, ActRequest):
            acts.append(Row(work, session))
        else:
            observes.append(Row(work, session))
    return BatchPlan(tuple(replays), tuple(failures), tuple(pending), tuple(acts), tuple(observes))
