"""PickHighlight: pressing the button makes some cubes glow for a while; then pick every one of them."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from t2mem_client.tasks import scene
from t2mem_client.tasks.env import RUNNING, MemoryTaskEnv, Outcome, failed, succeeded
from t2mem_client.tasks.expert import CUBE_GRASP_HEIGHT, Action, ScriptedExpert
from t2mem_client.tasks.scene import SceneSpec

BUTTON_XY = (0.0, -0.14)
ROW_Y = 0.04
CUBE_COLORS = ("red", "green", "blue", "yellow", "purple")
CUBE_COUNTS = {"easy": 3, "medium": 4, "hard": 5}
SPACINGS = {"easy": 0.12, "medium": 0.1, "hard": 0.09}
JITTER = {"easy": 0.0, "medium": 0.015, "hard": 0.01}
HIGHLIGHT_COUNTS = {"easy": (1,), "medium": (2,), "hard": (2, 3)}
GLOW_STEPS = {"easy": 30, "medium": 20, "hard": 12}
GLOW_WHITENING = 0.45
GLOW_EMISSION = 0.5
LIFT_TO = 0.09
RELEASE_HEIGHT = scene.CUBE_HALF + 0.005


def glowing(rgba: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """A colour blended towards white: how a highlighted cube looks."""
    r, g, b, a = rgba
    w = GLOW_WHITENING
    return (r + w * (1.0 - r), g + w * (1.0 - g), b + w * (1.0 - b), a)


class PickHighlight(MemoryTaskEnv):
    """A row of differently coloured cubes; the press lights up a random subset for a few steps."""

    name = "PickHighlight"
    step_limits = {"easy": 100, "medium": 160, "hard": 200}

    @classmethod
    def scene_spec(cls, difficulty: str) -> SceneSpec:
        return SceneSpec(cubes=CUBE_COUNTS[difficulty], buttons=1)

    def _begin_episode(self, rng: np.random.Generator) -> None:
        count = CUBE_COUNTS[self.difficulty]
        self.place_static(self.index.buttons[0], np.array([*BUTTON_XY, 0.0]))
        xs = (np.arange(count) - (count - 1) / 2) * SPACINGS[self.difficulty]
        jitter = JITTER[self.difficulty]
        self.colors = [CUBE_COLORS[i] for i in rng.permutation(count)]
        for cube, x in enumerate(xs):
            xy = np.array([x, ROW_Y]) + rng.uniform(-jitter, jitter, size=2)
            self.set_free_pose(self.index.cubes[cube], np.array([*xy, scene.CUBE_HALF]))
            self.set_cube_color(cube, scene.COLORS[self.colors[cube]])
            self.set_cube_glow(cube, 0.0)
        highlights = int(rng.choice(HIGHLIGHT_COUNTS[self.difficulty]))
        self.highlighted = sorted(int(c) for c in rng.choice(count, size=highlights, replace=False))
        self.picked: set[int] = set()
        self.pressed = False
        self._glow_until = -1
        self.prompt = "press the button, then pick up every cube that lights up"

    def _set_highlight(self, on: bool) -> None:
        for cube in self.highlighted:
            color = scene.COLORS[self.colors[cube]]
            self.set_cube_color(cube, glowing(color) if on else color)
            self.set_cube_glow(cube, GLOW_EMISSION if on else 0.0)

    def _evaluate(self) -> Outcome:
        if not self.pressed and self.button_press_started():
            self.pressed = True
            self._glow_until = self.steps + GLOW_STEPS[self.difficulty]
            self._set_highlight(True)
        elif self.steps == self._glow_until:
            self._set_highlight(False)
        for cube, color in enumerate(self.colors):
            if not self.cube_lifted(cube):
                continue
            if not self.pressed or cube not in self.highlighted:
                return failed(f"lifted a cube that was not highlighted ({color})")
            self.picked.add(cube)
        if self.pressed and self.picked == set(self.highlighted):
            return succeeded(f"picked all {len(self.highlighted)} highlighted cubes")
        return RUNNING


class PickHighlightExpert(ScriptedExpert):
    """Presses the button, then lifts each highlighted cube and puts it back down.

    ``cubes`` overrides which cubes to pick (to script a wrong pick).
    """

    env: PickHighlight

    def __init__(self, env: PickHighlight, cubes: list[int] | None = None) -> None:
        super().__init__(env)
        self.cubes_override = cubes

    def plan(self) -> Iterator[Action]:
        cubes = self.env.highlighted if self.cubes_override is None else self.cubes_override
        yield from self.motion.press_button(self.env.button_xy())
        for cube in cubes:
            home = self.env.cube_xy(cube)
            yield from self.motion.pick(home, CUBE_GRASP_HEIGHT, LIFT_TO, self.env.cube_yaw(cube))
            yield from self.motion.place(home, RELEASE_HEIGHT, LIFT_TO)
