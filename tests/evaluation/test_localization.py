"""The first-chunk localization diagnostic: its error figures and its argument checks."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from t2mem_client.sdk import T2MemClient
from t2mem_client.tasks import make
from t2mem_evaluation.localization import (
    expert_actions,
    first_chunk,
    follow,
    parse_args,
    seed_range,
    xy_errors,
)


def test_errors_are_xy_distances_in_cm_against_the_mean_plan():
    rng = np.random.default_rng(0)
    experts = rng.uniform(-0.1, 0.1, size=(6, 4, 5)).astype(np.float32)  # [seeds, steps, A]
    assert xy_errors(experts, experts)["policy_cm"] == 0.0
    shifted = experts.copy()
    shifted[:, :, 0] += 0.03  # 3 cm in x; z, yaw and gripper do not count
    shifted[:, :, 2:] += 1.0
    got = xy_errors(shifted, experts)
    assert got["policy_cm"] == pytest.approx(3.0, abs=1e-4) and got["end_cm"] == pytest.approx(3.0, abs=1e-4)
    # the image-blind predictor: every seed's plan replaced by the group's mean plan
    mean = experts.mean(axis=0)  # [steps, A]
    expected = np.linalg.norm(experts[:, -1, :2] - mean[-1, :2], axis=1).mean() * 100
    assert got["mean_end_cm"] == pytest.approx(expected, rel=1e-5)
    # identical layouts: the mean plan is exact
    same = np.repeat(experts[:1], 6, axis=0)
    assert xy_errors(same, same)["mean_cm"] == pytest.approx(0.0, abs=1e-5)


def test_follow_is_the_slope_of_the_chunks_end_on_the_experts():
    rng = np.random.default_rng(1)
    expert = rng.uniform(-0.1, 0.1, size=(40, 2))  # [seeds, xy]
    assert follow(expert, expert) == pytest.approx(1.0)
    assert follow(expert + 0.05, expert) == pytest.approx(1.0)  # a constant offset still follows
    assert follow(0.5 * expert, expert) == pytest.approx(0.5)  # half way towards each goal
    fixed = np.repeat(expert.mean(axis=0, keepdims=True), 40, axis=0)  # the same place every time
    assert follow(fixed, expert) == pytest.approx(0.0, abs=1e-12)
    independent = rng.uniform(-0.1, 0.1, size=(40, 2))  # a random place, wherever the goal is
    assert abs(follow(independent, expert)) < 0.4
    assert follow(expert, np.zeros((40, 2))) == 0.0  # every goal the same: nothing to follow
    experts = np.stack([expert] * 3, axis=1)  # [seeds, steps, 2]: xy_errors reports the last step's
    assert xy_errors(experts, experts)["end_follow"] == pytest.approx(1.0)


def test_expert_actions_are_the_experts_first_steps():
    env = make("ButtonUnmask", render=False)
    try:
        a = expert_actions(env, 3, "easy-continuous", 32)
        b = expert_actions(env, 3, "easy-continuous", 32)
        _, info = env.reset(3, "easy-continuous")
        button = np.asarray(info["layout"]["button"])
    finally:
        env.close()
    assert a.shape == (32, 5) and np.array_equal(a, b)
    # by its 16th step the expert is over the button (it presses at step ~14)
    assert np.linalg.norm(a[16, :2] - button) < 0.01, (a[16], button)


def test_seed_ranges_and_bad_arguments(capsys):
    assert seed_range("100000:50") == range(100_000, 100_050)
    for bad in ("5", "a:b", "-1:3", "0:0"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected"):
            seed_range(bad)
    with pytest.raises(SystemExit):
        parse_args(["--ckpt", "x", "--task", "MoveCube", "--seeds", "0:2"])  # no easy-continuous
    assert "--difficulty: MoveCube has easy, medium, hard, got 'easy-continuous'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--ckpt", "x", "--seeds", "0"])
    assert "FIRST:COUNT" in capsys.readouterr().err


def test_first_chunks_use_the_fixed_noise(server):
    """A rerun gives the same chunk for the same noise seed, and another seed another chunk."""
    env = make("ButtonUnmask", image_size=64)  # the tiny config's cameras
    try:
        with T2MemClient(server.address("grpc"), "grpc") as client:
            a = first_chunk(env, client, 5, "easy-continuous", noise_seed=3)
            b = first_chunk(env, client, 5, "easy-continuous", noise_seed=3)
            c = first_chunk(env, client, 5, "easy-continuous", noise_seed=4)
    finally:
        env.close()
    assert a.shape == b.shape and np.array_equal(a, b)
    assert not np.allclose(a, c)
