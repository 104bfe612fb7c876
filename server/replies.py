"""The reply cache: what a session keeps of its last step's reply, so a repeat is answered from it.

A step call's reply (Observe, Act) is cached as msgpack bytes (snapshots carry them):

    {"call": "observe", "wrote": bool}
    {"call": "act", "actions": float32 [prediction_horizon, action_dim], "wrote": bool}

that is, ``call`` (the call's label) and the reply's fields other than the request's echo
(``episode_id``, ``step``), ``replayed`` and ``timings``, in the reply's field order. ``pack``
writes them, ``check`` is the session store's check of a restored snapshot's reply (a reply this
model could have sent, or ``ValueError``), ``replay`` rebuilds the reply of a repeated step.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np

from t2mem_protos import wire
from t2mem_protos.calls import CallSpec
from t2mem_protos.errors import ErrorCode, protocol_error
from t2mem_protos.messages import ActReply, ObserveReply
from t2mem_sessions import Session

StepReply = ActReply | ObserveReply
NOT_CACHED = frozenset({"episode_id", "step", "replayed", "timings"})
_KEYS = {"observe": {"call", "wrote"}, "act": {"call", "wrote", "actions"}}


@functools.cache
def cached_fields(reply_type: type) -> tuple[str, ...]:
    """The fields of a step reply that its cache entry keeps, in the reply's order."""
    return tuple(f.name for f in dataclasses.fields(reply_type) if f.name not in NOT_CACHED)


class ReplyCache:
    """Packs, checks and replays the cached replies of one model's steps."""

    def __init__(self, horizon: int, action_dim: int) -> None:
        self.actions_shape = (horizon, action_dim)

    @classmethod
    def for_model(cls, cfg: Any) -> ReplyCache:
        """The cache of a model config (``T2MemConfig``: ``horizon``, ``action_dim``)."""
        return cls(cfg.horizon, cfg.action_dim)

    @staticmethod
    def pack(call: CallSpec, reply: StepReply) -> bytes:
        """The cache entry of ``reply`` (msgpack, see the module docstring)."""
        return wire.packb({"call": call.label, **{k: getattr(reply, k) for k in cached_fields(type(reply))}})

    @staticmethod
    def replay(call: CallSpec, request: Any, session: Session, timings: dict[str, float]) -> StepReply:
        """The reply of the repeated ``request`` from ``session``'s cached reply (``replayed``);
        ``wrong_step`` when that step was a call to the other step call."""
        cached = wire.unpackb(session.cached_reply, bounded=False)
        if cached["call"] != call.label:
            was = cached["call"]
            raise protocol_error(
                ErrorCode.WRONG_STEP,
                f"step: step {request.step} of episode {request.episode_id!r} was a call to {was}; "
                f"repeat it with {was}, or send step {session.next_step}",
                field="step",
                expected=session.next_step,
                got=request.step,
            )
        fields = {k: cached[k] for k in cached_fields(call.reply)}
        return call.reply(request.episode_id, request.step, replayed=True, timings=timings, **fields)

    def check(self, data: bytes) -> None:
        """Raise ``ValueError("expected ..., got ...")`` unless ``data`` is a reply ``pack`` writes
        for this model: the keys of an observe or act reply, a bool ``wrote``, and for an act
        finite float32 actions ``[prediction_horizon, action_dim]``."""
        try:
            reply = wire.unpackb(data, bounded=False)
        except Exception as exc:  # any undecodable bytes
            what = type(exc).__name__
            raise ValueError(f"expected a msgpack reply, got undecodable bytes ({what})") from None
        call = reply.get("call") if isinstance(reply, dict) else None
        if not isinstance(call, str) or call not in _KEYS or set(reply) != _KEYS[call]:
            got = sorted(map(str, reply)) if isinstance(reply, dict) else type(reply).__name__
            raise ValueError(f"expected the keys of an act or observe reply, got {got}")
        if not isinstance(reply["wrote"], bool):
            raise ValueError(f"expected a bool 'wrote', got {type(reply['wrote']).__name__}")
        if call == "act":
            self._check_actions(reply["actions"])

    def _check_actions(self, actions: object) -> None:
        shape = self.actions_shape
        if not isinstance(actions, np.ndarray) or actions.dtype != np.float32 or actions.shape != shape:
            array = isinstance(actions, np.ndarray)
            got = f"{actions.dtype} {list(actions.shape)}" if array else type(actions).__name__
            raise ValueError(f"expected actions float32 {list(shape)}, got {got}")
        if not np.isfinite(actions).all():
            raise ValueError("expected finite actions, got NaN or infinity")
