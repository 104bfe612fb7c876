"""One episode's session: the step protocol, the cached reply and (while in use) its state.

Step protocol (every request carries a step number):

* ``step == next_step``            -> ``StepKind.NEW``: execute it, then ``commit(step, reply)``.
* ``step == next_step - 1``        -> ``StepKind.REPEAT``: answer ``cached_reply``; nothing runs.
* anything else                    -> ``WrongStep`` carrying the expected step.

``next_step`` never exceeds ``MAX_NEXT_STEP`` (2**63 - 1): every step number fits the protocol's
uint64 step fields and a signed 64-bit integer. The step that would pass it is refused with
``InvalidArgument`` (the episode's step counter is exhausted; reset it).

``classify`` changes nothing. ``commit`` validates everything before it changes anything, so a
request that fails before or inside ``commit`` leaves the session as it was. The state views are
attached by the store only inside ``store.use(...)``.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence

from t2mem.memory import FastState
from t2mem_sessions.errors import InvalidArgument, WrongStep
from t2mem_sessions.spec import StateSpec

MAX_NEXT_STEP = 2**63 - 1


class StepKind(enum.Enum):
    NEW = "new"
    REPEAT = "repeat"


class Session:
    """Protocol data of one episode. Not thread-safe by itself: the store hands it to one holder."""

    __slots__ = (
        "episode_id",
        "created_at",
        "last_used_at",
        "_spec",
        "_next_step",
        "_reply",
        "_has_reply",
        "_writes_enabled",
        "_state",
        "_slot",
        "pending_error",
        "owner",
    )

    def __init__(self, episode_id: str, spec: StateSpec, now: float) -> None:
        self.episode_id = episode_id
        self.created_at = now
        self.last_used_at = now
        self._spec = spec
        self._next_step = 0
        self._reply: object = None
        self._has_reply = False
        self._writes_enabled = True
        self._state: list[FastState] | None = None
        self._slot: int | None = None
        # An error to answer the episode's next step call with, once: set by a server when the
        # write of an answered Act was refused after its reply (its step left uncommitted).
        # Cleared when the state is replaced (reset, import).
        self.pending_error: Exception | None = None
        # The principal the episode belongs to (``t2mem_sessions.owners``); None: anyone's.
        self.owner: str | None = None

    # -- protocol ------------------------------------------------------------------------------

    @property
    def next_step(self) -> int:
        """The step number the next new request must carry."""
        return self._next_step

    @property
    def has_reply(self) -> bool:
        """Whether the last completed step's reply is cached (a repeat can be answered)."""
        return self._has_reply

    @property
    def cached_reply(self) -> object:
        """The reply of step ``next_step - 1`` (opaque to the store); None when there is none."""
        return self._reply

    @property
    def writes_enabled(self) -> bool:
        """Whether scheduled memory writes apply to this episode (set by reset or a snapshot)."""
        return self._writes_enabled

    def set_writes(self, enabled: bool) -> None:
        """Enable or disable this episode's memory writes (the "disable writing" intervention).

        Nothing else changes: state, next step and cached reply stay as they are.
        """
        self._writes_enabled = bool(enabled)

    def classify(self, step: int) -> StepKind:
        """NEW for the expected step, REPEAT for the last completed one (with a cached reply)."""
        _check_step(step)
        if step == self._next_step:
            _check_room(step)
            return StepKind.NEW
        if step == self._next_step - 1 and self._has_reply:
            return StepKind.REPEAT
        raise WrongStep(self.episode_id, self._next_step, step)

    def commit(self, step: int, reply: object, state: Sequence[FastState] | None = None) -> None:
        """Complete ``step``: optionally copy ``state`` (L layers, fields ``[1,...]``) in; cache ``reply``.

        Validates the step and the state's shapes first; on any error nothing changes.
        """
        _check_step(step)
        if step != self._next_step:
            raise WrongStep(self.episode_id, self._next_step, step)
        _check_room(step)
        if state is not None:
            self._spec.check_states(state, batch=1)
            for dst, src in zip(self.state, state):
                for d, s in zip(dst, src):
                    d.copy_(s)
        self._reply = reply
        self._has_reply = True
        self._next_step += 1

    # -- state (inside store.use only) ---------------------------------------------------------

    @property
    def state(self) -> list[FastState]:
        """Zero-copy views of this episode's device slot, one ``FastState`` per layer, batch 1."""
        if self._state is None:
            raise InvalidArgument("state", "access inside store.use(episode_id)", "a released session")
        return self._state

    @property
    def slot(self) -> int:
        """Index of the episode's device slot, for batched gather/scatter (inside store.use only)."""
        if self._slot is None:
            raise InvalidArgument("slot", "access inside store.use(episode_id)", "a released session")
        return self._slot

    # -- store-side transitions ------------------------------------------------------------------

    def attach(self, slot: int, views: list[FastState]) -> None:
        self._slot, self._state = slot, views

    def detach(self) -> None:
        self._slot, self._state = None, None

    def restart(self, writes_enabled: bool) -> None:
        """Back to step 0 with no cached reply (the state itself is reset by the store)."""
        self._next_step, self._reply, self._has_reply = 0, None, False
        self._writes_enabled = writes_enabled

    def restore(self, next_step: int, reply: bytes | None, writes_enabled: bool) -> None:
        """Protocol data from a snapshot (``next_step`` in [0, MAX_NEXT_STEP]; a reply needs a step)."""
        _check_step(next_step)
        if next_step > MAX_NEXT_STEP:
            raise InvalidArgument("next_step", f"an integer in [0, {MAX_NEXT_STEP}]", next_step)
        if reply is not None and (not isinstance(reply, bytes) or next_step == 0):
            raise InvalidArgument("reply", "None, or bytes after a completed step", type(reply).__name__)
        self._next_step = next_step
        self._reply, self._has_reply = reply, reply is not None
        self._writes_enabled = writes_enabled


def _check_step(step: object) -> None:
    if not isinstance(step, int) or isinstance(step, bool) or step < 0:
        raise InvalidArgument("step", "an integer >= 0", step)


def _check_room(step: int) -> None:
    """Completing ``step`` must leave ``next_step <= MAX_NEXT_STEP``."""
    if step >= MAX_NEXT_STEP:
        raise InvalidArgument(
            "step", f"at most {MAX_NEXT_STEP - 1} (the episode's step counter is exhausted; reset it)", step
        )
