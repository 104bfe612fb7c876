"""The ButtonUnmask press diagnostic on real MuJoCo episodes: the scripted expert presses every
button with its fingers over the cap; a gripper that stays where it starts never does."""

from __future__ import annotations

import json

import numpy as np
import pytest

from t2mem_client.sdk import T2MemClient
from t2mem_client.tasks import make, make_expert
from t2mem_client.tasks.button_unmask import ButtonUnmaskExpert
from t2mem_evaluation.button_press import lift_summary, parse_args, press_attempt, served_policy, summary

SEEDS = (100000, 100001)
LIFT_SECTION = "## After the press: where the lift fails"  # the card's section of the lift table
WAIT_OVER_CUP_SECTION = "## Waiting over the cup"  # the card's section of the --wait-over-cup run


@pytest.fixture(scope="module")
def env():
    e = make("ButtonUnmask", image_size=64)
    yield e
    e.close()


def test_the_expert_presses_with_its_fingers_over_the_cap(env):
    rows = [press_attempt(env, lambda obs, info: make_expert(env).act, s, "easy-continuous") for s in SEEDS]
    for r in rows:
        assert r["pressed_step"] is not None and 5 < r["pressed_step"] < 40, r
        assert r["nearest_cm"] < 1.0 and r["lowest_z_cm"] is not None, r
        assert r["success"], r  # the expert also lifts the right cup
    s = summary(rows)
    assert (s["pressed"], s["successes"], s["missed_nearest_cm_median"]) == (2, 2, None)
    for r in rows:  # it waits above the button, then goes down onto the knob and lifts the cup
        assert r["ready_step"] - r["pressed_step"] >= 56 and r["waiting_nearest_cup_cm"] > 5.0, r
        assert r["target_nearest_cm"] < 0.5 and r["other_nearest_cm"] > 5.0, r
        assert r["target_lowest_z_cm"] < 10.0 and r["target_raised_cm"] >= 10.0, r
    lift = lift_summary(rows)
    assert (lift["settled"], lift["near_target"], lift["near_other_only"]) == (2, 2, 0)
    assert (lift["down_at_target"], lift["raised_target"]) == (2, 2)


def test_an_expert_scripted_to_another_cup_is_seen_there(env):
    """The after-press figures tell the prompted cup from the one the gripper went to."""

    def wrong(obs, info):
        return ButtonUnmaskExpert(env, cup=(env.target_cup + 1) % len(env.colors)).act

    rows = [press_attempt(env, wrong, s, "easy-continuous") for s in SEEDS]
    for r in rows:
        assert r["reason"].startswith("lifted wrong cup") and r["target_raised_cm"] < 1.0, r
        assert r["other_nearest_cm"] < 0.5 and r["target_nearest_cm"] > 5.0, r
    lift = lift_summary(rows)
    assert (lift["settled"], lift["near_target"], lift["near_other_only"]) == (2, 0, 2)
    assert lift["raised_target"] == 0


def test_a_gripper_that_stays_home_never_presses(env):
    def stay(obs, info):
        home = env.gripper_state().astype(np.float32)
        home[4] = 1.0  # open
        return lambda _obs, _info: home.copy()

    rows = [press_attempt(env, stay, s, "easy-continuous") for s in SEEDS]
    for r in rows:
        assert r["pressed_step"] is None and r["reason"] == "step limit reached", r
        assert r["nearest_cm"] > 10.0 and r["lowest_z_cm"] is None, r  # home is far above and away
    s = summary(rows)
    assert s["pressed"] == 0 and s["without_press"] == {"step limit reached": 2}
    assert s["missed_within_cap"] == 0
    assert all(r["ready_step"] is None and r["target_raised_cm"] is None for r in rows)
    assert lift_summary(rows)["settled"] == 0


def test_the_served_policy_drives_whole_episodes(env, server):
    calls = []
    with T2MemClient(server.address("grpc"), "grpc") as client:
        client.on_call = calls.append
        r = press_attempt(env, served_policy(client, noise_seed=0), SEEDS[0], "easy-continuous")
        client.end()
    methods = [c.method for c in calls]
    assert methods[0] == "Reset" and "Act" in methods and methods[-1] == "End", methods
    assert 1 <= r["steps"] <= env.step_limit and r["nearest_cm"] >= 0
    assert r["pressed_step"] is None or 1 <= r["pressed_step"] <= r["steps"]


def test_arguments_are_checked():
    args = parse_args(["--ckpt", "x", "--seeds", "100000:3"])
    assert list(args.seeds) == [100000, 100001, 100002] and args.difficulty == "easy-continuous"
    with pytest.raises(SystemExit):
        parse_args(["--ckpt", "x", "--seeds", "3"])
    with pytest.raises(SystemExit):
        parse_args(["--ckpt", "x", "--seeds", "0:3", "--difficulty", "impossible"])
    assert parse_args(["--ckpt", "x", "--seeds", "0:3", "--execution-horizon", "16"]).execution_horizon == 16
    assert parse_args(["--ckpt", "x", "--seeds", "0:3"]).execution_horizon is None
    with pytest.raises(SystemExit):
        parse_args(["--ckpt", "x", "--seeds", "0:3", "--execution-horizon", "0"])


def _check_press_rows(model_card, text: str, rows: dict[str, str]) -> None:
    """Each ``label``'s row of the press table in ``text`` is ``summary`` of ``eval/press/<name>.json``:
    pressed (steps), the nearest approach of those that never pressed, and how many were within the cap."""
    for name, label in rows.items():
        record = model_card.record("press", f"{name}.json")
        s = summary(record["episodes"])
        assert s == record["summary"]
        (row,) = [line for line in text.splitlines() if line.startswith(f"| {label}")]
        cells = [c.strip() for c in row.strip("|").split("|")]
        if s["pressed"]:
            steps = f"steps {s['press_steps'][0]}–{s['press_steps'][-1]}"
            assert cells[1] == f"{s['pressed']}/{s['episodes']} ({steps})", cells
            assert f"{s['after_press'].get('step limit reached', 0)} out of steps" in cells[2], cells
        else:  # nothing follows a press
            assert cells[1] == f"0/{s['episodes']}" and cells[2] == "", cells
        assert cells[3] == f"{s['missed_nearest_cm_median']:.2f} cm", cells
        assert cells[4] == f"{s['missed_within_cap']} of {s['episodes'] - s['pressed']}", cells


def test_the_model_cards_press_table_is_its_records(model_card):
    """Each row of the bundled card's press table is ``summary`` of its JSON in ``eval/press/``."""
    text = model_card.text.split(LIFT_SECTION)[0]  # the press rows come before it
    rows = {
        "tiny-unmask": "`tiny-unmask` (this card)",
        "p3-both-tasks": "P3 schedule on both tasks",
        "p3-bu-only": "P3 pilot (ButtonUnmask alone",
        "p3-bu-only-dwell8": "the same pilot on expert data whose press is held 8 steps",
        "p3-both-tasks-dwell8-1400": "dwell-8 step 3, 1,400 updates",
        "p3-both-tasks-dwell8-2000": "dwell-8 step 3, 2,000 updates",
        "p3-both-tasks-dwell8-3200": "dwell-8 step 3, 3,200 updates",
        "p3-both-tasks-dwell8": "dwell-8 step 3, 5,600 updates",
        "d8-2000-stage1-gates": "1 cycle (2,000 updates), its fusion gates put back to Stage 1's",
        "d8-2000-stage1-memory": "1 cycle, its memory side (memory + gates groups) put back",
        "d8-policy-lr-2e-4-2000": "policy lr 2e-4 (4x), 1 cycle",
        "d8-first-chunk-w4-2000": "first-chunk weight 4, 1 cycle",
        "d8-first-chunk-w4-2000-stage1-memory": "weight 4 after 1 cycle, its memory side put back",
        "d8-first-chunk-w4-2600": "first-chunk weight 4, 2 cycles",
        "d8-first-chunk-w4-3200": "first-chunk weight 4, 3 cycles",
        "d8-first-chunk-w4-4400": "first-chunk weight 4, 5 cycles",
        "d8-first-chunk-w4": "first-chunk weight 4, 7 cycles",
    }
    _check_press_rows(model_card, text, rows)


def test_the_model_cards_waiting_over_the_cup_table_is_its_records(model_card):
    """Each row of the card's table of the runs on ``--wait-over-cup`` data is ``summary`` of its
    JSON in ``eval/press/``."""
    text = model_card.section(WAIT_OVER_CUP_SECTION)
    rows = {
        "woc-1400": "woc 1,400 updates (its Stage 1) |",
        "woc-2000": "woc 2,000 updates (1 cycle) |",
        "woc-2000-gate-lr-1e-3": "woc 1,400 updates + 1 cycle at gate lr 1e-3 |",
        "woc-2000-memory-lr-3e-5": "woc 1,400 updates + 1 cycle at memory lr 3e-5 |",
        "woc-3200": "woc 3,200 updates (3 cycles) |",
        "woc-4400": "woc 4,400 updates (5 cycles) |",
        "woc-5600": "woc 5,600 updates (7 cycles, the whole step) |",
        "woc-joint": "woc 1,400 updates + 600 joint updates (no alternation) |",
        "woc-short-cycles": "woc 1,400 updates + 6 short cycles (50 memory + 50 policy updates each) |",
        "woc-policy-first": "woc 1,400 updates + 300 policy updates (a policy phase first) |",
        "woc-policy-first-memory": "woc 1,400 updates + 300 policy updates, then 300 memory updates |",
    }
    assert len([line for line in text.splitlines() if line.startswith("| woc ")]) == len(rows)
    _check_press_rows(model_card, text, rows)


def test_the_command_records_the_lift_and_the_execution_horizon(server, random_ckpt, tmp_path, capsys):
    """One episode through ``main`` on a running server, the SDK executing 16 actions a chunk: the
    record holds the summary, the after-press figures and the horizon it ran with."""
    from t2mem_evaluation.button_press import main

    out = tmp_path / "press.json"
    argv = ["--ckpt", str(random_ckpt), "--server", server.address("grpc"), "--seeds", "100000:1"]
    assert main([*argv, "--execution-horizon", "16", "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["execution_horizon"] == 16 and record["summary"]["episodes"] == 1
    assert record["after_press"] == lift_summary(record["episodes"])
    assert "after the press: the cups settled in" in capsys.readouterr().out


def test_the_model_cards_lift_table_is_its_records(model_card):
    """Each row of the card's after-press table is ``summary`` and ``lift_summary`` of its JSON in
    ``eval/lift/``."""
    text = model_card.section(LIFT_SECTION)
    rows = {
        "tiny-unmask": "`tiny-unmask` (this card)",
        "d8-1400": "dwell-8 step 3, 1,400 updates (its Stage 1)",
        "d8-first-chunk-w4": "first-chunk weight 4, 7 cycles",
        "d8-first-chunk-w4-h16": "the same, the SDK executing 16 actions a chunk",
        "d8-first-chunk-w4-stage1-memory": "weight 4, 7 cycles, its memory side put back to Stage 1's",
        "d8-w4-bu3-loss2-6200": "pilot (below), 1 cycle",
        "d8-w4-bu3-loss2-6800": "pilot (below), 2 cycles",
        "d8-w4-bu3-loss2-7400": "pilot (below), 3 cycles",
        "d8-w4-bu3-loss2-8000": "pilot (below), 4 cycles",
    }
    for name, label in rows.items():
        record = model_card.record("lift", f"{name}.json")
        s, lift = summary(record["episodes"]), lift_summary(record["episodes"])
        assert (s, lift) == (record["summary"], record["after_press"]), name
        cells = model_card.cells(text, label)
        over = (
            "—"
            if lift["near_lowest_z_cm_median"] is None
            else f"{lift['near_lowest_z_cm_median']:.1f} cm, {lift['near_opening_cm_median']:.2f} cm"
        )
        expected = [f"{s['pressed']}/{s['episodes']}"] + [
            str(lift[k])
            for k in ("settled", "near_target", "near_other_only", "down_at_target", "raised_target")
        ]
        assert cells == [*expected, over], (name, cells)
