"""Deliberate mistakes end the episode as a failure, with the reason saying what went wrong."""

from __future__ import annotations

import pytest

from t2mem_client.tasks.move_cube import PICK, PUSH

SEEDS = range(3)


def assert_failed(info, reason):
    assert info["failure"] and not info["success"], info
    assert info["reason"] == reason


def next_cup(env):
    return {"cup": (env.target_cup + 1) % len(env.colors)}


@pytest.mark.parametrize("difficulty", ["easy", "hard"])
@pytest.mark.parametrize("task", ["VideoUnmask", "ButtonUnmask"])
def test_lifting_a_wrong_cup_fails_naming_its_colour(task, difficulty, make_env, run_episode):
    env = make_env(task)
    for seed in SEEDS:
        info, _, _ = run_episode(env, seed, difficulty, next_cup)
        assert_failed(info, f"lifted wrong cup ({env.colors[next_cup(env)['cup']]})")


@pytest.mark.parametrize("difficulty", ["easy", "medium"])
def test_swing_pressing_too_early_fails(difficulty, make_env, run_episode):
    env = make_env("SwingXtimes")
    for seed in SEEDS:
        info, _, _ = run_episode(env, seed, difficulty, lambda env: {"swings": env.required_swings - 1})
        n = env.required_swings
        assert_failed(info, f"pressed the button too early, after {n - 1} of {n} moves")


def test_swing_too_many_moves_fails(make_env, run_episode):
    env = make_env("SwingXtimes")
    info, _, _ = run_episode(env, 0, "easy", lambda env: {"swings": env.required_swings + 1})
    n = env.required_swings
    assert_failed(info, f"moved the cube {n + 1} times, asked for {n}")


@pytest.mark.parametrize("difficulty", ["medium", "hard"])
def test_stop_cube_on_an_earlier_pass_fails(difficulty, make_env, run_episode):
    env = make_env("StopCube")
    for seed in SEEDS:
        info, _, _ = run_episode(env, seed, difficulty, lambda env: {"stop_pass": env.required_pass - 1})
        k = env.required_pass
        assert_failed(info, f"stopped the cube on pass {k - 1}, asked for pass {k}")


def test_stop_cube_missing_the_pass_fails(make_env, run_episode):
    env = make_env("StopCube")
    for seed in SEEDS:
        info, _, _ = run_episode(env, seed, "easy", lambda env: {"stop_pass": env.required_pass + 1})
        assert_failed(info, f"the cube left the target on pass {env.required_pass} without being stopped")


def first_dark_cube(env):
    return {"cubes": [next(c for c in range(len(env.colors)) if c not in env.highlighted)]}


@pytest.mark.parametrize("difficulty", ["easy", "hard"])
def test_picking_a_cube_that_was_not_highlighted_fails(difficulty, make_env, run_episode):
    env = make_env("PickHighlight")
    for seed in SEEDS:
        info, _, _ = run_episode(env, seed, difficulty, first_dark_cube)
        dark = first_dark_cube(env)["cubes"][0]
        assert_failed(info, f"lifted a cube that was not highlighted ({env.colors[dark]})")


def other_method(env):
    return {"method": PICK if env.method == PUSH else PUSH}


@pytest.mark.parametrize("difficulty", ["easy", "hard"])
def test_moving_the_cube_the_other_way_fails(difficulty, make_env, run_episode):
    env = make_env("MoveCube")
    reasons = {
        PUSH: "lifted the cube off the table; the video pushed it",
        PICK: "moved the cube onto the target without lifting it; the video picked it up",
    }
    seen = set()
    for seed in range(6):
        info, _, _ = run_episode(env, seed, difficulty, other_method)
        assert_failed(info, reasons[env.method])
        seen.add(env.method)
    assert seen == {PUSH, PICK}


def test_doing_nothing_truncates_at_the_step_limit(make_env):
    env = make_env("VideoUnmask")
    env.reset(0, "easy")
    hold = env.hold_action()
    results = [env.step(hold)[1:] for _ in range(env.step_limit)]
    assert all(result[:3] == (0.0, False, False) for result in results[:-1])
    reward, terminated, truncated, info = results[-1]
    assert (reward, terminated, truncated) == (0.0, False, True)
    assert info["reason"] == "step limit reached"
