"""The step protocol of one session: new / repeat / wrong step, and failed commits change nothing."""

from __future__ import annotations

import pytest
import torch

from t2mem_protos.errors import ErrorCode
from t2mem_sessions import InvalidArgument, StepKind, WrongStep


def test_new_then_repeat_then_wrong(make_store):
    store = make_store(device=2)
    store.reset("e")
    with store.use("e") as session:
        assert session.next_step == 0 and not session.has_reply
        assert session.classify(0) is StepKind.NEW
        session.commit(0, b"a0")
        assert session.classify(1) is StepKind.NEW
        assert session.classify(0) is StepKind.REPEAT and session.cached_reply == b"a0"
        with pytest.raises(WrongStep) as err:
            session.classify(5)
        assert err.value.expected == 1 and err.value.got == 5 and err.value.code is ErrorCode.WRONG_STEP
        assert "expected step 1" in str(err.value)
        with pytest.raises(WrongStep):
            session.classify(2)


def test_step_zero_cannot_repeat_before_any_reply(make_store):
    store = make_store(device=1)
    store.reset("e")
    with store.use("e") as session, pytest.raises(WrongStep, match="expected step 0"):
        session.classify(1)


@pytest.mark.parametrize("step", [-1, 1.0, "0", True, None])
def test_malformed_steps_are_invalid_arguments(make_store, step):
    store = make_store(device=1)
    store.reset("e")
    with store.use("e") as session, pytest.raises(InvalidArgument, match="step"):
        session.classify(step)


def test_commit_of_the_wrong_step_changes_nothing(make_store, read_state, states_equal):
    store = make_store(device=1)
    store.reset("e")
    before = read_state(store, "e")
    with store.use("e") as session:
        new_state = [layer.map(lambda t: t + 1) for layer in session.state]
        with pytest.raises(WrongStep):
            session.commit(3, b"x", new_state)
        assert session.next_step == 0 and not session.has_reply
    assert states_equal(read_state(store, "e"), before)


def test_commit_of_a_misshapen_state_changes_nothing(make_store, read_state, states_equal):
    store = make_store(device=1)
    store.reset("e")
    before = read_state(store, "e")
    with store.use("e") as session:
        new_state = [layer.map(lambda t: t + 1) for layer in session.state]
        new_state[1] = new_state[1]._replace(w2=torch.zeros(1, 2, 4, 8))  # transposed shape
        with pytest.raises(InvalidArgument, match=r"states\[1\]\.w2"):
            session.commit(0, b"x", new_state)
        assert session.next_step == 0
    assert states_equal(read_state(store, "e"), before)


def test_a_request_that_raises_leaves_the_session_unchanged(make_store, fill, read_state, states_equal):
    store = make_store(device=1)
    fill(store, "e", 2.0)
    before = read_state(store, "e")
    with pytest.raises(RuntimeError, match="model failed"), store.use("e") as session:
        assert session.classify(1) is StepKind.NEW
        _ = [layer.map(lambda t: t * 3) for layer in session.state]  # computed, never committed
        raise RuntimeError("model failed")
    with store.use("e") as session:
        assert session.next_step == 1 and session.cached_reply == b"reply-e"
    assert states_equal(read_state(store, "e"), before)


def test_commit_copies_the_new_state_into_the_slot(make_store, read_state):
    store = make_store(device=1)
    store.reset("e")
    with store.use("e") as session:
        new_state = [layer.map(lambda t: torch.full_like(t, 7.0)) for layer in session.state]
        session.commit(0, b"ok", new_state)
    assert all(bool((t == 7.0).all()) for layer in read_state(store, "e") for t in layer)


def test_state_is_only_reachable_inside_use(make_store):
    store = make_store(device=1)
    store.reset("e")
    with store.use("e") as session:
        pass
    with pytest.raises(InvalidArgument, match="inside store.use"):
        _ = session.state
    with pytest.raises(InvalidArgument, match="inside store.use"):
        _ = session.slot


def test_set_writes_changes_only_the_flag(make_store, read_state, states_equal):
    store = make_store(device=2)
    store.reset("e")
    with store.use("e") as session:
        session.commit(0, b"a0")
    before = read_state(store, "e")
    with store.use("e") as session:
        session.set_writes(False)
    with store.use("e") as session:
        assert not session.writes_enabled
        assert session.next_step == 1 and session.cached_reply == b"a0"
        session.set_writes(True)
        assert session.writes_enabled
    assert states_equal(read_state(store, "e"), before)
