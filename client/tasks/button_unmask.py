"""ButtonUnmask: the cubes are visible until the robot presses the button; then cups cover them."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from client.tasks.cups import CupGameTask, LiftCupExpert
from client.tasks.env import RUNNING, Outcome
from client.tasks.expert import Action
from client.tasks.scene import SceneSpec

BUTTON_XY = (0.0, -0.14)


class ButtonUnmask(CupGameTask):
    """Pressing the button makes the hovering cups descend over the cubes (and shuffle, if harder)."""

    name = "ButtonUnmask"
    step_limits = {"easy": 100, "medium": 130, "hard": 160}

    @classmethod
    def scene_spec(cls, difficulty: str) -> SceneSpec:
        count = cls.cup_counts[difficulty]
        return SceneSpec(cubes=count, cups=count, buttons=1)

    def _begin_episode(self, rng: np.random.Generator) -> None:
        self.place_static(self.index.buttons[0], np.array([*BUTTON_XY, 0.0]))
        self._lay_out_cups(rng)
        self.prompt = f"press the button, then lift the cup hiding the {self.prompt_color} cube"

    def _evaluate(self) -> Outcome:
        if self._shuffle is None:
            if self.button_press_started():
                self._start_shuffle(hover_steps=0)
            return RUNNING
        return self._judge_cups()


class ButtonUnmaskExpert(LiftCupExpert):
    def plan(self) -> Iterator[Action]:
        yield from self.motion.press_button(self.env.button_xy())
        yield from self.lift_cup()
