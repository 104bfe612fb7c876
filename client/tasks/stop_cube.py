"""StopCube: a cube slides back and forth through a target; stop it there on the k-th pass."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from t2mem_client.tasks import scene
from t2mem_client.tasks.env import PLACE_RADIUS, RUNNING, MemoryTaskEnv, Outcome, failed, succeeded
from t2mem_client.tasks.expert import CONTROL_DT, Action, ScriptedExpert
from t2mem_client.tasks.scene import SceneSpec

TARGET_XY = (0.0, 0.0)
BUTTON_XY = (0.0, -0.14)
AMPLITUDE = 0.15
MIN_START_OFFSET = 0.08
SPEEDS = {"easy": 0.1, "medium": 0.15, "hard": 0.2}
PASSES = {"easy": (1, 2), "medium": (2, 3), "hard": (3, 4)}
PRESS_LEAD_STEPS = 2  # control steps from starting the press to a registered press


def ordinal(n: int) -> str:
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def bounce(start: float, direction: float, distance: float, amplitude: float) -> float:
    """Offset after travelling ``distance`` from ``start`` while reflecting at +-``amplitude``."""
    period = 4 * amplitude
    unfolded = (start + direction * distance + amplitude) % period
    if unfolded > 2 * amplitude:
        unfolded = period - unfolded
    return unfolded - amplitude


class StopCube(MemoryTaskEnv):
    """A kinematically driven cube slides along x through the target at constant speed."""

    name = "StopCube"
    step_limits = {"easy": 150, "medium": 180, "hard": 180}

    @classmethod
    def scene_spec(cls, difficulty: str) -> SceneSpec:
        return SceneSpec(cubes=1, buttons=1, targets=1)

    def _begin_episode(self, rng: np.random.Generator) -> None:
        self.place_static(self.index.targets[0], np.array([*TARGET_XY, 0.0]))
        self.place_static(self.index.buttons[0], np.array([*BUTTON_XY, 0.0]))
        self.set_cube_color(0, scene.COLORS["red"])
        if self.difficulty == "easy":
            self._start_offset, self._direction = -AMPLITUDE, 1.0
        else:
            self._start_offset = float(rng.choice([-1.0, 1.0]) * rng.uniform(MIN_START_OFFSET, AMPLITUDE))
            self._direction = float(rng.choice([-1.0, 1.0]))
        self.required_pass = int(rng.choice(PASSES[self.difficulty]))
        self.speed = SPEEDS[self.difficulty]
        self.passes = 0
        self._in_target = False
        self._stopped = False
        self._drive_cube(0)
        self.prompt = (
            f"press the button to stop the cube on the target on its {ordinal(self.required_pass)} pass"
        )

    def cube_offset_at(self, step: int) -> float:
        """The cube's x offset from the target centre after ``step`` control steps (if never stopped)."""
        return bounce(self._start_offset, self._direction, self.speed * step * CONTROL_DT, AMPLITUDE)

    def _drive_cube(self, step: int) -> None:
        x = TARGET_XY[0] + self.cube_offset_at(step)
        self.drive(self.index.cubes[0], np.array([x, TARGET_XY[1], scene.CUBE_HALF]))

    def _advance_motion(self) -> None:
        if not self._stopped:
            self._drive_cube(self.steps + 1)

    def _evaluate(self) -> Outcome:
        in_target = bool(np.linalg.norm(self.cube_xy(0) - np.array(TARGET_XY)) < PLACE_RADIUS)
        left_target = self._in_target and not in_target
        if in_target and not self._in_target:
            self.passes += 1
        self._in_target = in_target
        if self.button_press_started():
            self._stopped = True
            if not in_target:
                return failed(f"stopped the cube outside the target (after pass {self.passes})")
            if self.passes != self.required_pass:
                return failed(f"stopped the cube on pass {self.passes}, asked for pass {self.required_pass}")
            return succeeded(f"stopped the cube on the target on pass {self.passes}")
        if left_target and self.passes >= self.required_pass:
            return failed(f"the cube left the target on pass {self.passes} without being stopped")
        return RUNNING


class StopCubeExpert(ScriptedExpert):
    """Hovers over the button and presses so the press lands as the cube crosses the target centre.

    ``stop_pass`` overrides the pass to stop on (to script a wrong pass).
    """

    env: StopCube

    def __init__(self, env: StopCube, stop_pass: int | None = None) -> None:
        super().__init__(env)
        self.stop_pass_override = stop_pass

    def centre_crossing_step(self, wanted_pass: int) -> int:
        """The control step at which the cube is closest to the target centre on ``wanted_pass``."""
        env = self.env
        passes, inside, best, best_step = 0, False, np.inf, -1
        for step in range(1, 4 * env.step_limit):
            offset = abs(env.cube_offset_at(step))
            if offset < PLACE_RADIUS and not inside:
                passes += 1
            inside = offset < PLACE_RADIUS
            if passes == wanted_pass and inside and offset < best:
                best, best_step = offset, step
            if passes > wanted_pass:
                break
        return best_step

    def plan(self) -> Iterator[Action]:
        wanted = self.env.required_pass if self.stop_pass_override is None else self.stop_pass_override
        press_step = self.centre_crossing_step(wanted) - PRESS_LEAD_STEPS
        yield from self.motion.hover_over_button(self.env.button_xy())
        yield from self.motion.wait_until(lambda: self.env.steps >= press_step, self.env.step_limit)
        yield from self.motion.push_button(self.env.button_xy())
