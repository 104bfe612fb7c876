"""The cup game's kinematic keyframes: covering, then swapping without the cups colliding."""

from __future__ import annotations

import numpy as np
import pytest

from t2mem_client.tasks import scene
from t2mem_client.tasks.cups import DESCEND_STEPS, CupGameTask, CupLayout, CupShuffle, cup_layout


def layout_for(seed: int, difficulty: str) -> CupLayout:
    return cup_layout(
        np.random.default_rng(seed),
        CupGameTask.cup_counts[difficulty],
        CupGameTask.cup_spacing[difficulty],
        CupGameTask.cup_jitter[difficulty],
        CupGameTask.cup_swaps[difficulty],
    )


@pytest.mark.parametrize("difficulty", ["medium", "hard"])
def test_swapping_cups_never_overlap(difficulty):
    closest = np.inf
    for seed in range(300):
        frames = np.array(CupShuffle(layout_for(seed, difficulty), hover_steps=0).frames)[:, :, :2]
        gaps = np.abs(frames[:, :, None, :] - frames[:, None, :, :]).max(axis=-1)
        cups = frames.shape[1]
        closest = min(closest, gaps[:, ~np.eye(cups, dtype=bool)].min())
    assert closest > 2 * scene.CUP_HALF


def test_cups_cover_the_cubes_then_swap_slots():
    layout = layout_for(0, "medium")
    shuffle = CupShuffle(layout, hover_steps=5)
    frames = np.array(shuffle.frames)
    assert shuffle.covered_step == 5 + DESCEND_STEPS
    assert np.all(frames[: shuffle.covered_step - 1, :, 2] > 0.0)
    assert np.all(frames[shuffle.covered_step - 1 :, :, 2] == 0.0)
    ((a, b),) = layout.swaps
    assert np.allclose(frames[-1, [a, b], :2], layout.slots[[b, a]])
    others = [cup for cup in range(len(layout.slots)) if cup not in (a, b)]
    assert np.allclose(frames[-1, others, :2], layout.slots[others])
