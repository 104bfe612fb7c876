"""SwingXtimes: move the red cube between two targets exactly N times, then press the button."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from t2mem_client.tasks import scene
from t2mem_client.tasks.env import RUNNING, MemoryTaskEnv, Outcome, failed, succeeded
from t2mem_client.tasks.expert import CUBE_GRASP_HEIGHT, Action, ScriptedExpert
from t2mem_client.tasks.scene import SceneSpec

RIGHT, LEFT = 0, 1
TARGET_NAMES = ("right", "left")
TARGET_X = 0.12
BUTTON_XY = (0.0, -0.14)
DISTRACTOR_XY = (0.0, 0.12)
SWING_COUNTS = {"easy": (1, 2), "medium": (2, 3), "hard": (3, 4)}
TARGET_JITTER = {"easy": 0.0, "medium": 0.02, "hard": 0.02}
CARRY_HEIGHT = 0.08
RELEASE_HEIGHT = scene.CUBE_HALF + 0.005


class SwingXtimes(MemoryTaskEnv):
    """The red cube starts on the right target; a move counts once it rests on the other target."""

    name = "SwingXtimes"
    step_limits = {"easy": 150, "medium": 200, "hard": 260}

    @classmethod
    def scene_spec(cls, difficulty: str) -> SceneSpec:
        return SceneSpec(cubes=2 if difficulty == "hard" else 1, buttons=1, targets=2)

    def _begin_episode(self, rng: np.random.Generator) -> None:
        jitter = TARGET_JITTER[self.difficulty]
        for target, sign in ((RIGHT, 1.0), (LEFT, -1.0)):
            xy = np.array([sign * TARGET_X, 0.0]) + rng.uniform(-jitter, jitter, size=2)
            self.place_static(self.index.targets[target], np.array([*xy, 0.0]))
        self.place_static(self.index.buttons[0], np.array([*BUTTON_XY, 0.0]))
        self.required_swings = int(rng.choice(SWING_COUNTS[self.difficulty]))
        self.set_cube_color(0, scene.COLORS["red"])
        self.set_free_pose(self.index.cubes[0], np.array([*self.target_xy(RIGHT), scene.CUBE_HALF]))
        if self.difficulty == "hard":
            self.set_cube_color(1, scene.COLORS["green"])
            self.set_free_pose(self.index.cubes[1], np.array([*DISTRACTOR_XY, scene.CUBE_HALF]))
        self.swings = 0
        self.cube_at = RIGHT
        self.prompt = (
            f"move the red cube between the two targets {self.required_swings} "
            f"{'time' if self.required_swings == 1 else 'times'}, then press the button"
        )

    def _evaluate(self) -> Outcome:
        other = 1 - self.cube_at
        if self.cube_placed_on(0, self.target_xy(other)):
            self.swings += 1
            self.cube_at = other
        if self.swings > self.required_swings:
            return failed(f"moved the cube {self.swings} times, asked for {self.required_swings}")
        if not self.button_press_started():
            return RUNNING
        if self.swings < self.required_swings:
            return failed(
                f"pressed the button too early, after {self.swings} of {self.required_swings} moves"
            )
        if not self.cube_placed_on(0, self.target_xy(self.cube_at)):
            return failed("pressed the button while the cube was not placed on a target")
        return succeeded(f"pressed the button after {self.swings} moves with the cube placed")


class SwingXtimesExpert(ScriptedExpert):
    """Picks and places the cube ``swings`` times (default: as prompted), then presses the button."""

    env: SwingXtimes

    def __init__(self, env: SwingXtimes, swings: int | None = None) -> None:
        super().__init__(env)
        self.swings_override = swings

    def plan(self) -> Iterator[Action]:
        swings = self.env.required_swings if self.swings_override is None else self.swings_override
        side = RIGHT
        for _ in range(swings):
            side = 1 - side
            yield from self.motion.pick(
                self.env.cube_xy(0), CUBE_GRASP_HEIGHT, CARRY_HEIGHT, self.env.cube_yaw(0)
            )
            yield from self.motion.place(self.env.target_xy(side), RELEASE_HEIGHT, CARRY_HEIGHT)
        yield from self.motion.press_button(self.env.button_xy())
