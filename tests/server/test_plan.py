"""The schedule of a batch (``t2mem_server.plan.plan_batch``) without a model: which works replay,
fail, act and observe, from the works and their sessions' step protocol alone, changing nothing."""

from __future__ import annotations

import pytest

from t2mem_protos.calls import CALLS, ActRequest, ObserveRequest
from t2mem_protos.errors import ErrorCode
from t2mem_server.plan import BatchPlan, Work, plan_batch
from t2mem_sessions import NotFound, Session, StateSpec

SPEC = StateSpec(2, 2, 4, 8, fingerprint="plan-test")


def session(episode_id: str, next_step: int = 0, reply: bytes | None = None) -> Session:
    s = Session(episode_id, SPEC, 0.0)
    s.restore(next_step, reply, writes_enabled=True)
    return s


def act(episode_id: str, step: int) -> Work:
    return Work(CALLS["Act"], ActRequest(episode_id, step, observation=None, write=True), {})


def observe(episode_id: str, step: int) -> Work:
    return Work(CALLS["Observe"], ObserveRequest(episode_id, step, observation=None), {})


def test_new_steps_become_acts_and_observes_in_arrival_order():
    works = [act("a", 0), observe("b", 3), act("c", 7), observe("d", 0)]
    sessions = {"a": session("a"), "b": session("b", 3, b"r"), "c": session("c", 7, b"r"), "d": session("d")}
    plan = plan_batch(works, sessions)
    assert [r.work for r in plan.acts] == [works[0], works[2]]
    assert [r.work for r in plan.observes] == [works[1], works[3]]
    assert [r.session for r in plan.rows] == [sessions[e] for e in "acbd"]  # acts first
    assert plan.replays == () and plan.failures == ()


def test_a_repeat_of_the_last_step_replays_and_a_wrong_step_fails():
    works = [act("a", 4), observe("b", 9), act("c", 0)]
    sessions = {"a": session("a", 5, b"cached"), "b": session("b", 5, b"cached"), "c": session("c", 1)}
    plan = plan_batch(works, sessions)
    assert [(r.work, r.session) for r in plan.replays] == [(works[0], sessions["a"])]
    (failed_b, err_b), (failed_c, err_c) = plan.failures
    assert failed_b is works[1] and err_b.code is ErrorCode.WRONG_STEP and err_b.expected == 5
    # step 0 of an episode at step 1 without a cached reply (a restored snapshot) is no repeat
    assert failed_c is works[2] and err_c.code is ErrorCode.WRONG_STEP and err_c.expected == 1
    assert plan.acts == plan.observes == ()


def test_an_episode_that_could_not_be_held_fails_with_its_error():
    missing = NotFound("gone")
    works = [act("gone", 0), observe("here", 0)]
    plan = plan_batch(works, {"gone": missing, "here": session("here")})
    assert plan.failures == ((works[0], missing),)
    assert [r.work for r in plan.observes] == [works[1]]


def test_a_step_past_the_counter_fails_as_invalid_and_planning_changes_nothing():
    last = 2**63 - 1
    full, fresh = session("full", last, b"r"), session("fresh")
    works = [act("full", last), act("fresh", 0)]
    plan = plan_batch(works, {"full": full, "fresh": fresh})
    ((failed, err),) = plan.failures
    assert failed is works[0] and err.code is ErrorCode.INVALID_ARGUMENT and err.field == "step"
    assert (full.next_step, full.cached_reply, fresh.next_step, fresh.has_reply) == (last, b"r", 0, False)
    assert not any(w.settled for w in works)  # planning answers nothing


def test_a_pending_error_answers_the_next_step_call_whatever_its_step():
    """An earlier Act's write was refused after its reply: the episode's next step call (new, a
    repeat or a wrong step) is answered with it; other episodes are planned as usual."""
    faulted, fine = session("faulted", 1, b"r"), session("fine", 1, b"r")
    faulted.pending_error = ValueError("the write of step 1 left the range")
    for step in (0, 1, 7):
        works = [act("faulted", step), observe("fine", 1)]
        plan = plan_batch(works, {"faulted": faulted, "fine": fine})
        assert [r.work for r in plan.pending] == [works[0]] and plan.pending[0].session is faulted
        assert [r.work for r in plan.observes] == [works[1]] and not plan.failures
    assert faulted.pending_error is not None and faulted.next_step == 1  # planning changes nothing


def test_an_empty_batch_has_an_empty_plan():
    assert plan_batch([], {}) == BatchPlan()


@pytest.mark.parametrize("step", [0, 1])
def test_every_work_lands_in_exactly_one_part(step):
    works = [act(f"e{i}", step) for i in range(4)] + [observe(f"o{i}", step) for i in range(3)]
    sessions = {w.episode_id: session(w.episode_id, 1, b"r") for w in works}
    plan = plan_batch(works, sessions)
    rows = plan.replays + plan.pending + plan.acts + plan.observes
    placed = [r.work for r in rows] + [w for w, _ in plan.failures]
    assert sorted(map(id, placed)) == sorted(map(id, works))
    assert len(plan.replays) == (7 if step == 0 else 0) and len(plan.rows) == (0 if step == 0 else 7)
