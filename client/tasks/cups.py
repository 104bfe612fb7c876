"""The cup game shared by VideoUnmask and ButtonUnmask: cups cover coloured cubes, maybe get swapped.

Cup ``i`` always hides cube ``i``. The cups hover above the cubes, descend until their rims
touch the table (the cubes are then hidden from every camera: the cups are identical, opaque
and closed on top) and may then swap places pairwise along half ellipses, carrying their cubes.
The whole motion is kinematic and precomputed as keyframes, one per control step; afterwards
cups and cubes are handed back to the physics at rest.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from t2mem_client.tasks import scene
from t2mem_client.tasks.env import (
    DIFFICULTIES,
    LIFT_HEIGHT,
    RUNNING,
    MemoryTaskEnv,
    Outcome,
    failed,
    succeeded,
)
from t2mem_client.tasks.expert import KNOB_GRASP_HEIGHT, Action, ScriptedExpert

HOVER_HEIGHT = 0.32
DESCEND_STEPS = 16
SWAP_STEPS = 20
SWAP_PAUSE_STEPS = 4
SWAP_SWING_RATIO = 1.5
SWAP_SWING_LIMITS = (0.09, 0.16)
CUP_LIFT_TARGET = 0.28  # TCP height that lifts a grasped cup's rim to ~0.2 m

CUP_COLORS = ("red", "green", "blue", "yellow")

# Continuous layouts (the ``*-continuous`` difficulties): a row of cups with random gaps, a random
# row offset and a random depth per cup, so no two seeds share a layout.
CONTINUOUS = {"easy-continuous": "easy", "medium-continuous": "medium"}  # -> the difficulty it varies
CONTINUOUS_GAP = (0.10, 0.13)  # neighbour distance along x (m): grippable, clear of each other
CONTINUOUS_ROW_X = (-0.03, 0.03)  # row centre x (m)
CONTINUOUS_ROW_Y = (-0.02, 0.06)  # row y (m)
CONTINUOUS_DEPTH = 0.025  # each cup's own y offset from the row, uniform in +-this (m)


def _eased(fraction: float) -> float:
    return 0.5 - 0.5 * math.cos(math.pi * fraction)


@dataclass(frozen=True)
class CupLayout:
    """Where the cubes stand and which slot pairs get swapped after covering."""

    slots: np.ndarray  # [n, 2] xy of the cubes / cup positions
    swaps: tuple[tuple[int, int], ...]


class CupShuffle:
    """Keyframes (one per control step) of every cup's rim centre: hover, descend, swaps, hold.

    ``hold_steps`` still frames after the last swap keep the cups driven (not yet liftable).
    """

    def __init__(self, layout: CupLayout, hover_steps: int, hold_steps: int = 0) -> None:
        slots = np.asarray(layout.slots, dtype=np.float64)
        frames = [self._frame(slots, HOVER_HEIGHT)] * hover_steps
        frames += [
            self._frame(slots, HOVER_HEIGHT * (1 - _eased(i / DESCEND_STEPS)))
            for i in range(1, DESCEND_STEPS + 1)
        ]
        self.covered_step = len(frames)
        xy = slots.copy()
        for a, b in layout.swaps:
            frames += [self._frame(xy, 0.0)] * SWAP_PAUSE_STEPS
            cup_a, cup_b = self._cups_at(xy, slots[a]), self._cups_at(xy, slots[b])
            for i in range(1, SWAP_STEPS + 1):
                xy = xy.copy()
                xy[cup_a], xy[cup_b] = _half_ellipse(slots[a], slots[b], _eased(i / SWAP_STEPS))
                frames.append(self._frame(xy, 0.0))
            xy[cup_a], xy[cup_b] = slots[b], slots[a]
        frames += [self._frame(xy, 0.0)] * hold_steps
        self.frames = frames

    @staticmethod
    def _frame(xy: np.ndarray, height: float) -> np.ndarray:
        return np.column_stack([xy, np.full(len(xy), height)])

    @staticmethod
    def _cups_at(xy: np.ndarray, slot: np.ndarray) -> int:
        return int(np.argmin(np.linalg.norm(xy - slot, axis=1)))

    def __len__(self) -> int:
        return len(self.frames)


def _half_ellipse(start_a: np.ndarray, start_b: np.ndarray, progress: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions of two cups that swap places along opposite halves of one ellipse.

    The ellipse's axis through both cups has their half distance as semi-axis; the other one
    is wider (``SWAP_SWING_RATIO``, within ``SWAP_SWING_LIMITS``) so the cups clear each other
    and the cups standing in between.
    """
    centre = (start_a + start_b) / 2
    along = start_a - centre
    half_distance = float(np.linalg.norm(along))
    across = np.array([-along[1], along[0]]) / half_distance
    swing = float(np.clip(SWAP_SWING_RATIO * half_distance, *SWAP_SWING_LIMITS))
    angle = math.pi * progress
    offset = math.cos(angle) * along + math.sin(angle) * swing * across
    return centre + offset, centre - offset


def cup_layout(rng: np.random.Generator, count: int, spacing: float, jitter: float, swaps: int) -> CupLayout:
    """A row of ``count`` slots centred on x = 0 at y = 0, jittered, with ``swaps`` random swaps."""
    xs = (np.arange(count) - (count - 1) / 2) * spacing
    slots = np.column_stack([xs, np.zeros(count)])
    if jitter > 0:
        slots += rng.uniform(-jitter, jitter, size=slots.shape)
    pairs = []
    for _ in range(swaps):
        a, b = rng.choice(count, size=2, replace=False)
        pairs.append((int(a), int(b)))
    return CupLayout(slots, tuple(pairs))


def continuous_cup_layout(rng: np.random.Generator, count: int, swaps: int) -> CupLayout:
    """A row of ``count`` slots with random gaps (``CONTINUOUS_GAP``), centre, row y and per-cup
    depth, then ``swaps`` random swaps. O(count) draws; every parameter is continuous."""
    gaps = rng.uniform(*CONTINUOUS_GAP, size=count - 1)
    xs = np.concatenate([[0.0], np.cumsum(gaps)])
    xs += rng.uniform(*CONTINUOUS_ROW_X) - xs[-1] / 2
    ys = rng.uniform(*CONTINUOUS_ROW_Y) + rng.uniform(-CONTINUOUS_DEPTH, CONTINUOUS_DEPTH, size=count)
    pairs = []
    for _ in range(swaps):
        a, b = rng.choice(count, size=2, replace=False)
        pairs.append((int(a), int(b)))
    return CupLayout(np.column_stack([xs, ys]), tuple(pairs))


@dataclass(frozen=True)
class CupEpisode:
    """What a seed draws for a cup task: the layout, the colour under each cup, the prompted cup."""

    layout: CupLayout
    colors: tuple[str, ...]
    target_cup: int

    def params(self) -> dict[str, Any]:
        """JSON-ready layout parameters (positions in m, full float64 precision)."""
        return {
            "slots": self.layout.slots.tolist(),
            "swaps": [list(p) for p in self.layout.swaps],
            "colors": list(self.colors),
            "target_cup": self.target_cup,
        }


class CupGameTask(MemoryTaskEnv):
    """Common state and predicates of the cup tasks."""

    difficulties = (*DIFFICULTIES, *CONTINUOUS)
    cup_spacing: dict[str, float] = {"easy": 0.12, "medium": 0.12, "hard": 0.11}
    cup_counts: dict[str, int] = {
        "easy": 3,
        "medium": 3,
        "hard": 4,
        "easy-continuous": 3,
        "medium-continuous": 3,
    }
    cup_jitter: dict[str, float] = {"easy": 0.0, "medium": 0.015, "hard": 0.01}
    cup_swaps: dict[str, int] = {
        "easy": 0,
        "medium": 1,
        "hard": 2,
        "easy-continuous": 0,
        "medium-continuous": 1,
    }

    @classmethod
    def draw_cups(cls, rng: np.random.Generator, difficulty: str) -> CupEpisode:
        """The seed's first draws (layout, colours, prompted cup): a pure function of ``rng``'s state."""
        count, swaps = cls.cup_counts[difficulty], cls.cup_swaps[difficulty]
        if difficulty in CONTINUOUS:
            layout = continuous_cup_layout(rng, count, swaps)
        else:
            layout = cup_layout(rng, count, cls.cup_spacing[difficulty], cls.cup_jitter[difficulty], swaps)
        colors = tuple(CUP_COLORS[i] for i in rng.permutation(count))
        return CupEpisode(layout, colors, int(rng.integers(count)))

    def _lay_out_cups(self, rng: np.random.Generator) -> None:
        episode = self.draw_cups(rng, self.difficulty)
        layout = episode.layout
        self.colors = list(episode.colors)
        self.target_cup = episode.target_cup
        self.cup_episode = episode
        for cube, color in enumerate(self.colors):
            self.set_cube_color(cube, scene.COLORS[color])
            self.set_free_pose(self.index.cubes[cube], np.array([*layout.slots[cube], scene.CUBE_HALF]))
        self.layout = layout
        self._shuffle: CupShuffle | None = None
        self._shuffle_step = 0
        self.cups_settled = False
        self._hold_cups_hovering(layout.slots)

    def _hold_cups_hovering(self, slots: np.ndarray) -> None:
        for cup, xy in zip(self.index.cups, slots):
            self.drive(cup, np.array([*xy, HOVER_HEIGHT]))

    def layout_params(self) -> dict[str, Any]:
        return self.cup_episode.params()

    def _start_shuffle(self, hover_steps: int, hold_steps: int = 0) -> None:
        self._shuffle = CupShuffle(self.layout, hover_steps, hold_steps)
        self._shuffle_step = 0

    def _advance_motion(self) -> None:
        if self._shuffle is None or self.cups_settled:
            return
        self._shuffle_step += 1
        frame = self._shuffle.frames[min(self._shuffle_step, len(self._shuffle)) - 1]
        swapping = self._shuffle_step > self._shuffle.covered_step
        for i, (cup, cube) in enumerate(zip(self.index.cups, self.index.cubes)):
            self.drive(cup, frame[i])
            if swapping:
                self.drive(cube, np.array([*frame[i, :2], scene.CUBE_HALF]))
        if self._shuffle_step >= len(self._shuffle):
            for cup, cube in zip(self.index.cups, self.index.cubes):
                self.release(cup)
                self.release(cube)
            self.cups_settled = True

    @property
    def cups_covered(self) -> bool:
        """Whether the cups have come down over the cubes (the colours are hidden from here on)."""
        return self.cups_settled or (
            self._shuffle is not None and self._shuffle_step >= self._shuffle.covered_step
        )

    @property
    def prompt_color(self) -> str:
        return self.colors[self.target_cup]

    def cup_xy(self, cup: int) -> np.ndarray:
        return self.body_xy(self.index.cups[cup].body)

    def _judge_cups(self) -> Outcome:
        if not self.cups_settled:
            return RUNNING
        for cup, color in enumerate(self.colors):
            if cup != self.target_cup and self.cup_lift(cup) > LIFT_HEIGHT:
                return failed(f"lifted wrong cup ({color})")
        if self.cup_lifted(self.target_cup):
            return succeeded(f"lifted the cup hiding the {self.prompt_color} cube")
        return RUNNING


class LiftCupExpert(ScriptedExpert):
    """Waits for the cups to settle, then grasps the knob of the cup hiding the prompted colour.

    ``cup`` overrides the choice (to script a wrong pick).
    """

    env: CupGameTask

    def __init__(self, env: CupGameTask, cup: int | None = None) -> None:
        super().__init__(env)
        self.cup_override = cup

    def chosen_cup(self) -> int:
        return self.env.target_cup if self.cup_override is None else self.cup_override

    def lift_cup(self) -> Iterator[Action]:
        yield from self.motion.wait_until(lambda: self.env.cups_settled, max_steps=self.env.step_limit)
        xy = self.env.cup_xy(self.chosen_cup())
        yield from self.motion.pick(xy, KNOB_GRASP_HEIGHT, CUP_LIFT_TARGET)
        yield from self.motion.hold(10)
