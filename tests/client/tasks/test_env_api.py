"""The Gymnasium-style API: registry, validation, observation spec, clipping, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from t2mem_client.tasks import ACTION_HIGH, ACTION_LOW, DIFFICULTIES, TASKS, make, make_expert
from t2mem_client.tasks.video_unmask import OCCLUSION_FRAME

TASK_NAMES = ["VideoUnmask", "ButtonUnmask", "SwingXtimes", "StopCube", "PickHighlight", "MoveCube"]


def test_registry_holds_the_six_tasks():
    assert sorted(TASKS) == sorted(TASK_NAMES)
    assert all(TASKS[name].name == name for name in TASKS)


def test_unknown_task_name_is_rejected():
    with pytest.raises(ValueError, match=r"name: expected one of .*'VideoUnmask'"):
        make("VideoUnmasked")


@pytest.mark.parametrize(
    ("action", "message"),
    [
        ([0.0, 0.0, 0.1, 0.0], r"action: expected shape \(5,\) holding \['x', 'y', 'z', 'yaw', 'gripper'\]"),
        (np.zeros((1, 5)), r"action: expected shape \(5,\)"),
        ([0.0, 0.0, math.nan, 0.0, 1.0], r"action\[2\] \(z\): expected a finite value, got nan"),
        ([0.0, 0.0, 0.1, 0.0, math.inf], r"action\[4\] \(gripper\): expected a finite value, got inf"),
        (["a", 0.0, 0.1, 0.0, 1.0], r"action: expected 5 numbers"),
    ],
)
def test_bad_actions_raise_naming_the_field(action, message, make_env):
    env = make_env("SwingXtimes")
    env.reset(0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_bad_reset_arguments_raise_naming_the_argument(make_env):
    env = make_env("StopCube")
    expected = r"difficulty: expected one of \('easy', 'medium', 'hard'\), got 'extreme'"
    with pytest.raises(ValueError, match=expected):
        env.reset(0, "extreme")
    with pytest.raises(ValueError, match=r"seed: expected a non-negative int, got -1"):
        env.reset(-1)


def test_step_outside_an_episode_raises(make_env, run_episode):
    env = make_env("VideoUnmask")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(5))
    run_episode(env, 0, "easy")
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(env.hold_action())


@pytest.mark.parametrize("task", TASK_NAMES)
def test_physics_only_observation_spec(task, make_env):
    env = make_env(task)
    obs, info = env.reset(1, "medium")
    assert set(obs) == {"images", "state", "prompt"}
    assert obs["images"] == {}
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (5,)
    assert isinstance(obs["prompt"], str) and obs["prompt"]
    assert {"demo", "success", "failure", "reason"} <= set(info)
    obs, reward, terminated, truncated, info = env.step(env.hold_action())
    assert (reward, terminated, truncated) == (0.0, False, False)
    assert (info["success"], info["failure"], info["reason"]) == (False, False, "")


def test_video_prefixes_exist_only_where_the_task_has_one(make_env):
    lengths = {}
    for task in TASK_NAMES:
        _, info = make_env(task).reset(0, "easy")
        lengths[task] = len(info["demo"])
    assert lengths["VideoUnmask"] == 66 and OCCLUSION_FRAME == 32
    assert lengths["MoveCube"] > 20
    assert all(lengths[task] == 0 for task in ("ButtonUnmask", "SwingXtimes", "StopCube", "PickHighlight"))


def test_prompts_state_what_to_do(make_env):
    env = make_env("VideoUnmask")
    env.reset(0, "easy")
    assert env.prompt == f"lift the cup hiding the {env.colors[env.target_cup]} cube"
    env = make_env("SwingXtimes")
    env.reset(0, "hard")
    assert f" {env.required_swings} times" in env.prompt
    env = make_env("StopCube")
    env.reset(0, "hard")
    assert env.prompt.endswith(f"on its {env.required_pass}{'rd' if env.required_pass == 3 else 'th'} pass")


def test_physics_that_mujoco_resets_mid_step_ends_the_episode_as_a_failure(make_env):
    """MuJoCo resets an unstable simulation (huge or NaN velocity) inside ``mj_step``; the episode
    then ends as a failure saying so, instead of going on from the reset state."""
    env = make_env("ButtonUnmask")
    env.reset(3, "easy-continuous")
    hold = env.hold_action()
    *_, terminated, truncated, info = env.step(hold)
    assert not (terminated or truncated) and not info["failure"]
    env.data.qvel[:] = 1e30  # what a blown-up contact leaves
    *_, terminated, truncated, info = env.step(hold)
    assert terminated and not truncated and info["failure"] and not info["success"]
    assert info["reason"].startswith("simulation unstable")
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(hold)


def test_a_gripper_pushing_a_hovering_cup_keeps_the_physics_stable(make_env):
    """ButtonUnmask's cups hover, driven kinematically, until the press: the gripper knocking one
    from the side again and again (what a policy that has not pressed does) must neither give
    the cup a velocity nor blow the physics up (with only their poses set, driven bodies gathered
    velocity from gravity and contacts, and this push made MuJoCo reset the physics at step 26)."""
    env = make_env("ButtonUnmask")
    env.reset(3, "easy-continuous")
    x, y = env.cup_xy(0)
    touching = 0
    for k in range(150):
        side = 0.08 if (k // 8) % 2 == 0 else 0.0
        *_, terminated, truncated, info = env.step(np.array([x + side, y, 0.23, 0.0, -1.0]))
        assert not (terminated or truncated), f"step {k}: {info['reason']}"
        m, d = env.model, env.data
        bodies = [
            (m.body(m.geom_bodyid[c.geom1]).name, m.body(m.geom_bodyid[c.geom2]).name)
            for c in d.contact[: d.ncon]
        ]
        touching += any(
            "cup0" in pair and any(b.startswith(("gripper", "finger")) for b in pair) for pair in bodies
        )
    assert touching > 10  # the push did reach the cup
    assert np.abs(env.data.qvel).max() < 0.01  # nothing moves fast: the hovering cups none at all


def test_physics_reset_while_recording_the_prefix_starts_no_episode():
    """A cube flung at 1e12 m/s as the episode is laid out makes MuJoCo reset the physics (a bad
    velocity) in the prefix's first control step: ``reset`` raises instead of returning a prefix
    of the reset state, and the env starts the next episode as usual. (Before, such a reset went
    unnoticed: the prefix went on from MuJoCo's default poses.)"""
    from t2mem_client.tasks.env import PhysicsUnstable
    from t2mem_client.tasks.video_unmask import VideoUnmask

    class Flung(VideoUnmask):
        fling = True

        def _begin_episode(self, rng: np.random.Generator) -> None:
            super()._begin_episode(rng)
            if self.fling:
                self.data.qvel[self.index.cubes[0].dof] = 1e12

    env = Flung(image_size=64)
    try:
        with pytest.raises(PhysicsUnstable, match="while recording prefix frame 1"):
            env.reset(0, "easy")
        env.fling = False
        obs, info = env.reset(0, "easy")
        assert len(info["demo"]) > 1 and not info["failure"]
        assert np.abs(env.data.qvel).max() < 1.0
    finally:
        env.close()


def test_actions_are_clipped_to_the_workspace(make_env):
    env = make_env("SwingXtimes")
    env.reset(0, "easy")
    far_corner = np.array([5.0, -5.0, 5.0, 3.0, 7.0])
    for _ in range(30):
        obs, *_ = env.step(far_corner)
    corner = [ACTION_HIGH[0], ACTION_LOW[1], ACTION_HIGH[2], ACTION_HIGH[3]]
    np.testing.assert_allclose(obs["state"][:4], corner, atol=0.01)
    assert obs["state"][4] == pytest.approx(0.08, abs=0.002)


def test_the_gripper_follows_commanded_poses(make_env):
    env = make_env("PickHighlight")
    env.reset(0, "easy")
    command = np.array([0.1, -0.05, 0.12, 0.4, -1.0])
    for _ in range(15):
        obs, *_ = env.step(command)
    np.testing.assert_allclose(obs["state"][:4], command[:4], atol=0.005)
    assert obs["state"][4] < 0.002


@pytest.mark.parametrize("task", TASK_NAMES)
def test_seeds_reproduce_episodes_exactly(task, make_env, run_episode):
    env = make_env(task)
    first = run_episode(env, 7, "hard")
    other = run_episode(env, 8, "hard")
    again = run_episode(make_env(task), 7, "hard")
    assert first[0] == again[0]
    assert len(first[1]) == len(again[1])
    assert all(np.array_equal(a, b) for a, b in zip(first[1], again[1]))
    assert all(np.array_equal(a["state"], b["state"]) for a, b in zip(first[2], again[2]))
    assert len(first[1]) != len(other[1]) or any(not np.array_equal(a, b) for a, b in zip(first[1], other[1]))


def test_difficulties_change_the_scene(make_env):
    env = make_env("VideoUnmask")
    counts = {}
    for difficulty in DIFFICULTIES:
        env.reset(0, difficulty)
        counts[difficulty] = (len(env.colors), len(env.layout.swaps))
    assert counts == {"easy": (3, 0), "medium": (3, 1), "hard": (4, 2)}


def test_an_expert_made_before_reset_follows_each_new_episode(make_env):
    env = make_env("VideoUnmask")
    expert = make_expert(env)
    for seed in (0, 1):
        obs, info = env.reset(seed, "easy")
        while True:
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            if terminated or truncated:
                break
        assert info["success"], info
