"""The reply cache (``t2mem_server.replies``): its entries are the bytes snapshots have carried since
format version 2 (so old snapshots restore), its check accepts exactly those, and a repeat is
rebuilt from them as the reply it repeats."""

from __future__ import annotations

import numpy as np
import pytest

from t2mem_protos import wire
from t2mem_protos.calls import CALLS, ActRequest, ObserveRequest
from t2mem_protos.errors import ErrorCode, T2MemError
from t2mem_protos.messages import ActReply, ObserveReply
from t2mem_server.replies import ReplyCache
from t2mem_sessions import Session, StateSpec

HORIZON, ACTION_DIM = 4, 3
ACTIONS = np.linspace(-1, 1, HORIZON * ACTION_DIM, dtype=np.float32).reshape(HORIZON, ACTION_DIM)
CACHE = ReplyCache(HORIZON, ACTION_DIM)


def _session(next_step: int, reply: bytes) -> Session:
    s = Session("e", StateSpec(1, 1, 2, 2, fingerprint="f"), 0.0)
    s.restore(next_step, reply, writes_enabled=True)
    return s


def test_entries_are_the_bytes_snapshots_carry():
    act = ActReply("e", 3, ACTIONS, True, False, {"total_ms": 2.0})
    observe = ObserveReply("e", 4, False, False, {})
    # what the engine has cached (and snapshots have carried) for each call, written out
    assert CACHE.pack(CALLS["Act"], act) == wire.packb({"call": "act", "actions": ACTIONS, "wrote": True})
    assert CACHE.pack(CALLS["Observe"], observe) == wire.packb({"call": "observe", "wrote": False})
    CACHE.check(CACHE.pack(CALLS["Act"], act))
    CACHE.check(CACHE.pack(CALLS["Observe"], observe))


def test_a_repeat_is_the_reply_it_repeats_marked_replayed():
    entry = wire.packb({"call": "act", "actions": ACTIONS, "wrote": True})
    timings = {"queue_ms": 0.5}
    reply = CACHE.replay(CALLS["Act"], ActRequest("e", 6, None), _session(7, entry), timings)
    assert isinstance(reply, ActReply) and (reply.episode_id, reply.step, reply.wrote) == ("e", 6, True)
    assert reply.replayed and reply.timings is timings
    np.testing.assert_array_equal(reply.actions, ACTIONS)
    observed = CACHE.replay(
        CALLS["Observe"],
        ObserveRequest("e", 2, None),
        _session(3, wire.packb({"call": "observe", "wrote": True})),
        {},
    )
    assert observed == ObserveReply("e", 2, True, True, {})


def test_a_repeat_with_the_other_call_is_a_wrong_step():
    entry = wire.packb({"call": "observe", "wrote": True})
    with pytest.raises(T2MemError) as err:
        CACHE.replay(CALLS["Act"], ActRequest("e", 2, None), _session(3, entry), {})
    assert err.value.code is ErrorCode.WRONG_STEP and err.value.expected == 3
    assert err.value.message == (
        "step: step 2 of episode 'e' was a call to observe; repeat it with observe, or send step 3"
    )


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"call": "act", "actions": ACTIONS.astype(np.float64), "wrote": True}, "expected actions float32"),
        ({"call": "act", "actions": ACTIONS[:2], "wrote": True}, r"expected actions float32 \[4, 3\]"),
        ({"call": "act", "actions": np.full_like(ACTIONS, np.nan), "wrote": True}, "expected finite actions"),
        ({"call": "act", "wrote": True}, "expected the keys of an act or observe reply"),
        ({"call": "observe", "wrote": 1}, "expected a bool 'wrote'"),
        ({"call": "end", "wrote": True}, "expected the keys of an act or observe reply"),
    ],
)
def test_the_check_refuses_what_the_model_could_not_have_sent(entry, message):
    with pytest.raises(ValueError, match=message):
        CACHE.check(wire.packb(entry))
    with pytest.raises(ValueError, match="expected a msgpack reply"):
        CACHE.check(b"\xc1")
