"""Camera images: shapes, responsiveness, occlusion of the hidden colours, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from t2mem_client.tasks import CAMERAS, TASKS, make_expert
from t2mem_client.tasks.pick_highlight import GLOW_STEPS
from t2mem_client.tasks.video_unmask import OCCLUSION_FRAME

SIZE = 64
CHANNELS = {"red": 0, "green": 1, "blue": 2}


def saturated_pixels(image: np.ndarray, color: str) -> int:
    """How many pixels show a strongly saturated ``color`` (red, green or blue)."""
    pixels = image.astype(np.float32)
    channel = pixels[..., CHANNELS[color]]
    others = np.delete(pixels, CHANNELS[color], axis=-1)
    return int(np.sum((channel > 100) & np.all(others < 0.4 * channel[..., None], axis=-1)))


def assert_images(obs, size):
    assert set(obs["images"]) == set(CAMERAS)
    for image in obs["images"].values():
        assert image.shape == (size, size, 3) and image.dtype == np.uint8


@pytest.mark.parametrize("task", sorted(TASKS))
def test_images_have_the_declared_shape(task, make_env):
    env = make_env(task, render=True, image_size=SIZE)
    obs, info = env.reset(0, "easy")
    assert_images(obs, SIZE)
    for frame in info["demo"][:1]:
        assert_images(frame, SIZE)
    obs, *_ = env.step(env.hold_action())
    assert_images(obs, SIZE)


@pytest.mark.parametrize("size", [96, 224])
def test_other_image_sizes(size, make_env):
    env = make_env("SwingXtimes", render=True, image_size=size)
    obs, _ = env.reset(0)
    assert_images(obs, size)


def test_images_change_when_the_gripper_moves(make_env):
    env = make_env("SwingXtimes", render=True, image_size=SIZE)
    before, _ = env.reset(0, "easy")
    for _ in range(8):
        after, *_ = env.step([-0.05, 0.0, 0.08, 0.5, -1.0])
    for camera in CAMERAS:
        change = np.abs(after["images"][camera].astype(int) - before["images"][camera].astype(int))
        assert change.mean() > 1.0, camera


def test_video_unmask_shows_the_cubes_then_hides_which_cup_holds_which(make_env):
    env = make_env("VideoUnmask", render=True, image_size=SIZE)
    obs_a, info_a = env.reset(0, "easy")
    colors_a = env.colors
    obs_b, info_b = env.reset(1, "easy")
    assert env.colors != colors_a
    first_a, first_b = info_a["demo"][0]["images"]["front"], info_b["demo"][0]["images"]["front"]
    assert not np.array_equal(first_a, first_b)
    for color in CHANNELS:
        assert saturated_pixels(first_a, color) > 0, color
    for frame_a, frame_b in zip(info_a["demo"][OCCLUSION_FRAME:], info_b["demo"][OCCLUSION_FRAME:]):
        for camera in CAMERAS:
            assert np.array_equal(frame_a["images"][camera], frame_b["images"][camera]), camera
            assert all(saturated_pixels(frame_a["images"][camera], color) == 0 for color in CHANNELS)
    for camera in CAMERAS:
        assert np.array_equal(obs_a["images"][camera], obs_b["images"][camera])


def test_button_unmask_covers_the_cubes_after_the_press(make_env):
    env = make_env("ButtonUnmask", render=True, image_size=SIZE)
    covered = []
    for seed in (0, 1):
        obs, info = env.reset(seed, "easy")
        assert all(saturated_pixels(obs["images"]["front"], color) > 0 for color in CHANNELS)
        expert = make_expert(env)
        while not env.cups_settled:
            obs, *_, info = env.step(expert.act(obs, info))
        covered.append((env.colors, obs["images"]))
    (colors_a, images_a), (colors_b, images_b) = covered
    assert colors_a != colors_b
    for camera in CAMERAS:
        assert np.array_equal(images_a[camera], images_b[camera]), camera
        assert all(saturated_pixels(images_a[camera], color) == 0 for color in CHANNELS)


def test_highlighted_cubes_glow_for_a_while(make_env):
    env = make_env("PickHighlight", render=True, image_size=SIZE)
    obs, info = env.reset(0, "easy")
    expert = make_expert(env)
    while not env.pressed:
        obs, *_, info = env.step(expert.act(obs, info))
    hold_press = np.array([*obs["state"][:3], 0.0, -1.0])
    glowing = obs["images"]["front"].astype(int)
    for _ in range(GLOW_STEPS["easy"]):
        obs, *_ = env.step(hold_press)
    dark = obs["images"]["front"].astype(int)
    assert glowing.sum() > dark.sum()


@pytest.mark.parametrize("task", ["VideoUnmask", "MoveCube"])
def test_seeds_reproduce_rendered_episodes(task, make_env):
    runs = []
    for env in (make_env(task, render=True, image_size=SIZE), make_env(task, render=True, image_size=SIZE)):
        obs, info = env.reset(3, "medium")
        expert = make_expert(env)
        frames, actions = [f["images"] for f in info["demo"]] + [obs["images"]], []
        for _ in range(12):
            actions.append(expert.act(obs, info))
            obs, *_, info = env.step(actions[-1])
            frames.append(obs["images"])
        runs.append((frames, actions))
    (frames_a, actions_a), (frames_b, actions_b) = runs
    assert all(np.array_equal(a, b) for a, b in zip(actions_a, actions_b))
    assert len(frames_a) == len(frames_b)
    for a, b in zip(frames_a, frames_b):
        assert all(np.array_equal(a[camera], b[camera]) for camera in CAMERAS)
