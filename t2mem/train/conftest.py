"""Fixtures of the training tests: a small synthetic dataset in the on-disk format.

Each synthetic episode has a 12-frame prefix whose front image shows a bright square at one of
three places (the episode's target), then 10 execution steps whose images do not show it and
whose expert actions move linearly towards x = -0.1, 0, 0.1 by target: a toy version of
VideoUnmask that the tiny model can fit in a few updates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from t2mem.train import data

CAMERAS = ("front", "wrist")
SIZE = 64
DEMO, STEPS = 12, 10


def synthetic_episode(seed: int) -> tuple[list[dict], list[dict], list[np.ndarray], int]:
    rng = np.random.default_rng(seed)
    target = int(rng.integers(3))
    base = rng.integers(0, 40, (SIZE, SIZE, 3), dtype=np.uint8)

    def obs(state: np.ndarray, show: bool) -> dict:
        front = base.copy()
        if show:
            x0 = 8 + 20 * target
            front[24:40, x0 : x0 + 12] = (250, 40, 40)
        return {
            "images": {"front": front, "wrist": base[::-1].copy()},
            "state": state,
            "prompt": "lift the cup",
        }

    home = np.array([0.0, 0.1, 0.17, 0.0, 0.08], np.float32)
    demo = [obs(home, show=i < 6) for i in range(DEMO)]
    goal = np.array([-0.1 + 0.1 * target, 0.0, 0.05, 0.0, -1.0], np.float32)
    frames, actions = [], []
    for t in range(STEPS):
        state = home + (goal - home) * t / STEPS
        frames.append(obs(state.astype(np.float32), show=False))
        actions.append((home + (goal - home) * (t + 1) / STEPS).astype(np.float32))
    return demo, frames, actions, target


def write_synthetic(root: Path, episodes: int = 6) -> Path:
    manifest = data.Manifest("Synthetic", "easy", SIZE, CAMERAS, 5, 5)
    for seed in range(episodes):
        demo, frames, actions, target = synthetic_episode(seed)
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


@pytest.fixture(scope="session")
def synthetic_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("synthetic"))
