"""Fixtures of the training tests: small synthetic datasets in the on-disk format.

Each synthetic episode has a 12-frame prefix whose front image shows a bright square at one of
three places (the episode's target), then 10 execution steps whose images do not show it and
whose expert actions move linearly towards x = -0.1, 0, 0.1 by target: a toy version of
VideoUnmask that the tiny model can fit in a few updates.

``synthetic_button_data`` is a second task for multi-dataset training, a toy ButtonUnmask: no
prefix, the square shown in the first 4 of 14 execution steps, another prompt, seeds from 500.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from t2mem.train import data

CAMERAS = ("front", "wrist")
SIZE = 64
DEMO, STEPS = 12, 10


def synthetic_episode(
    seed: int, demo_frames: int = DEMO, steps: int = STEPS, prompt: str = "lift the cup", size: int = SIZE
) -> tuple[list[dict], list[dict], list[np.ndarray], int]:
    """(prefix, execution observations, actions, target). Without a prefix (``demo_frames`` 0)
    the square is shown in the first 4 execution frames instead."""
    rng = np.random.default_rng(seed)
    target = int(rng.integers(3))
    base = rng.integers(0, 40, (size, size, 3), dtype=np.uint8)

    def obs(state: np.ndarray, show: bool) -> dict:
        front = base.copy()
        if show:
            x0 = (8 + 20 * target) * size // SIZE
            front[24 * size // SIZE : 40 * size // SIZE, x0 : x0 + 12 * size // SIZE] = (250, 40, 40)
        return {
            "images": {"front": front, "wrist": base[::-1].copy()},
            "state": state,
            "prompt": prompt,
        }

    home = np.array([0.0, 0.1, 0.17, 0.0, 0.08], np.float32)
    demo = [obs(home, show=i < 6) for i in range(demo_frames)]
    goal = np.array([-0.1 + 0.1 * target, 0.0, 0.05, 0.0, -1.0], np.float32)
    frames, actions = [], []
    for t in range(steps):
        state = home + (goal - home) * t / steps
        frames.append(obs(state.astype(np.float32), show=not demo_frames and t < 4))
        actions.append((home + (goal - home) * (t + 1) / steps).astype(np.float32))
    return demo, frames, actions, target


def write_synthetic(
    root: Path,
    episodes: int = 6,
    *,
    task: str = "Synthetic",
    seed_start: int = 0,
    demo_frames: int = DEMO,
    steps: int = STEPS,
    prompt: str = "lift the cup",
    size: int = SIZE,
) -> Path:
    manifest = data.Manifest(task, "easy", size, CAMERAS, 5, 5)
    for seed in range(seed_start, seed_start + episodes):
        demo, frames, actions, target = synthetic_episode(seed, demo_frames, steps, prompt, size)
        info = data.write_episode(
            root,
            seed,
            demo,
            frames,
            actions,
            cameras=CAMERAS,
            success=True,
            reason="ok",
            meta={"target_cup": target},
        )
        manifest.episodes.append(info)
    data.write_manifest(root, manifest)
    eps = [data.read_episode(root, e, manifest) for e in manifest.episodes]
    data.write_norm_stats(root, data.compute_norm_stats([e.state for e in eps], [e.actions for e in eps]))
    return root


def write_synthetic_button(root: Path, episodes: int = 3, **kw) -> Path:
    """The toy ButtonUnmask (module docstring)."""
    args = dict(task="SyntheticButton", seed_start=500, demo_frames=0, steps=14, prompt="press, then lift")
    return write_synthetic(root, episodes, **{**args, **kw})


@pytest.fixture(scope="session")
def synthetic_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("synthetic"))


@pytest.fixture(scope="session")
def synthetic_button_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_button(tmp_path_factory.mktemp("synthetic-button"))
