"""Continuous layouts (the ``*-continuous`` difficulties) and the unchanged original difficulties."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import mujoco
import numpy as np
import pytest

from t2mem_client.tasks import TASKS, make, make_expert, scene
from t2mem_client.tasks.button_unmask import READY_HOLD_STEPS, ButtonUnmask
from t2mem_client.tasks.cups import CONTINUOUS, CONTINUOUS_GAP, CupGameTask

DIGESTS = Path(__file__).with_name("reset_digests.json")
CONTINUOUS_TASKS = ("VideoUnmask", "ButtonUnmask")


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def reset_digests(env, seed: int, difficulty: str) -> dict[str, object]:
    """What a reset produced: prompt, prefix length, state / model / colour digests, first frames.

    ``reset_digests.json`` holds these for seed 100000 of every original difficulty and seed 0 of
    easy, made with this function on the code before the continuous layouts existed (commit
    2e4c1c4; 32 px, MUJOCO_GL=egl).
    """
    obs, info = env.reset(seed=seed, difficulty=difficulty)
    out: dict[str, object] = {
        "prompt": obs["prompt"],
        "demo_frames": len(info["demo"]),
        "qpos": _digest(env.data.qpos),
        "body_pos": _digest(env.model.body_pos),
        "mat_rgba": _digest(env.model.mat_rgba),
        "front": _digest(obs["images"]["front"]),
        "wrist": _digest(obs["images"]["wrist"]),
    }
    if info["demo"]:
        out["demo0_front"] = _digest(info["demo"][0]["images"]["front"])
    return out


def test_original_difficulties_reset_bit_identically():
    golden = json.loads(DIGESTS.read_text())
    assert os.environ.get("MUJOCO_GL") == golden["mujoco_gl"], "the frame digests were made with EGL"
    envs = {name: make(name, image_size=golden["image_size"]) for name in TASKS}
    try:
        for key, expected in golden["digests"].items():
            name, difficulty, seed = key.split("/")
            assert reset_digests(envs[name], int(seed), difficulty) == expected, key
    finally:
        for env in envs.values():
            env.close()
    assert len(golden["digests"]) == len(TASKS) * 4


def test_only_the_cup_tasks_have_continuous_layouts(make_env):
    for name, task in TASKS.items():
        assert task.difficulties[:3] == ("easy", "medium", "hard")
        assert set(task.difficulties[3:]) == (set(CONTINUOUS) if name in CONTINUOUS_TASKS else set())
    with pytest.raises(ValueError, match=r"difficulty: expected one of \('easy', 'medium', 'hard'\)"):
        make_env("PickHighlight").reset(0, "easy-continuous")


@pytest.mark.parametrize("difficulty", sorted(CONTINUOUS))
def test_continuous_layouts_are_grippable_and_in_view(difficulty):
    for seed in range(2000):
        episode = CupGameTask.draw_cups(np.random.default_rng(seed), difficulty)
        slots = episode.layout.slots  # [3, 2]
        gaps = np.diff(slots[:, 0])
        assert np.all(gaps >= CONTINUOUS_GAP[0]) and np.all(gaps <= CONTINUOUS_GAP[1])
        assert np.abs(slots[:, 0]).max() < 0.17 and -0.05 < slots[:, 1].min() and slots[:, 1].max() < 0.09
        assert sorted(episode.colors) == ["blue", "green", "red"]
        assert len(episode.layout.swaps) == CupGameTask.cup_swaps[difficulty]
    targets = [CupGameTask.draw_cups(np.random.default_rng(s), difficulty).target_cup for s in range(3000)]
    assert np.bincount(targets).min() > 900  # uniform over the 3 cups


@pytest.mark.parametrize("task", CONTINUOUS_TASKS)
def test_info_layout_is_the_seed_draw_and_the_expert_succeeds(task, make_env, run_episode):
    env = make_env(task)
    for seed in (3, 100_003):
        _, info = env.reset(seed, "easy-continuous")
        drawn = CupGameTask.draw_cups(np.random.default_rng(seed), "easy-continuous").params()
        assert {k: info["layout"][k] for k in drawn} == drawn
        cube_xy = [env.cube_xy(i).tolist() for i in range(3)]
        assert np.allclose(cube_xy, drawn["slots"], atol=1e-9)
        last, _, _ = run_episode(env, seed, "easy-continuous")
        assert last["success"], last["reason"]
    _, other = env.reset(4, "easy-continuous")
    assert other["layout"]["slots"] != info["layout"]["slots"]


def test_button_unmask_cue_ends_more_than_an_execution_horizon_before_the_lift(make_env):
    """The colours are visible at the Act-committed write (step 0) and the midpoint write (16),
    hidden from some step c on, and the cups become liftable (lit button) more than 32 steps later."""
    env = make_env("ButtonUnmask", render=True, image_size=48)
    obs, info = env.reset(7, "easy-continuous")
    expert = make_expert(env)
    renderer = mujoco.Renderer(env.model, 48, 48)

    def colours_visible() -> bool:
        rgba = env.model.mat_rgba.copy()
        views = []
        for recolour in (False, True):
            if recolour:
                for cube in range(3):
                    env.set_cube_color(cube, scene.COLORS["purple"])
            renderer.update_scene(env.data, camera="front")
            views.append(renderer.render().copy())
        env.model.mat_rgba[:] = rgba
        return not np.array_equal(*views)

    visible, ready_step = [], None
    cap = env.model.geom("button0_cap").id
    try:
        while ready_step is None:
            visible.append(colours_visible())
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            assert not (terminated or truncated), info
            if env.cups_settled:
                ready_step = env.steps
                assert not np.allclose(env.model.geom_rgba[cap], scene.RGBA_BUTTON_CAP)  # lit
    finally:
        renderer.close()
    hidden_from = max(i for i, v in enumerate(visible) if v) + 1
    assert visible[0] and visible[16]
    assert not any(visible[hidden_from:])
    assert ready_step - hidden_from > 32 and ready_step - hidden_from >= READY_HOLD_STEPS
    assert ButtonUnmask.step_limits["easy-continuous"] > ready_step + 40
