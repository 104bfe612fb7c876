"""Fixtures for the MuJoCo memory-task tests."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

# MuJoCo picks its OpenGL backend when first imported, so this must run before t2mem_client.tasks is.
os.environ.setdefault("MUJOCO_GL", "egl")

from t2mem_client.tasks import MemoryTaskEnv, Observation, make, make_expert  # noqa: E402

EnvFactory = Callable[..., MemoryTaskEnv]
Episode = tuple[dict[str, Any], list[np.ndarray], list[Observation]]


def play_episode(
    env: MemoryTaskEnv,
    seed: int,
    difficulty: str,
    overrides: Callable[[MemoryTaskEnv], dict[str, Any]] | None = None,
) -> Episode:
    """Resets and runs the task's expert to the end: last info, actions, observations.

    ``overrides(env)`` is called after the reset and its result passed to ``make_expert``
    (to script a deliberate mistake that depends on the episode, e.g. the wrong cup).
    """
    obs, info = env.reset(seed, difficulty)
    expert = make_expert(env, **(overrides(env) if overrides else {}))
    actions, observations = [], [obs]
    while True:
        action = expert.act(obs, info)
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        observations.append(obs)
        if terminated or truncated:
            return info, actions, observations


@pytest.fixture
def make_env() -> Iterator[EnvFactory]:
    """``make_env(name, render=False, image_size=64)``; every env made is closed afterwards."""
    made: list[MemoryTaskEnv] = []

    def factory(name: str, render: bool = False, image_size: int = 64) -> MemoryTaskEnv:
        env = make(name, image_size=image_size, render=render)
        made.append(env)
        return env

    yield factory
    for env in made:
        env.close()


@pytest.fixture
def run_episode() -> Callable[..., Episode]:
    """``run_episode(env, seed, difficulty, overrides=None) -> (info, actions, observations)``."""
    return play_episode
