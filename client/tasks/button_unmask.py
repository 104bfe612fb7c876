"""ButtonUnmask: the cubes are visible until the robot presses the button; then cups cover them.

At the ``*-continuous`` difficulties the cue is remembered over more than one execution horizon:
after covering (and any swaps) the cups stay down ``READY_HOLD_STEPS`` control steps before the
button cap lights up green; only then are they released (liftable), so the expert's lift starts
more than 32 control steps after the last frame that showed a colour.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from t2mem_client.tasks import scene
from t2mem_client.tasks.cups import CONTINUOUS, CupGameTask, LiftCupExpert
from t2mem_client.tasks.env import RUNNING, Outcome
from t2mem_client.tasks.expert import KNOB_GRASP_HEIGHT, OPEN, PRESS_DWELL, SAFE_HEIGHT, Action
from t2mem_client.tasks.scene import SceneSpec

BUTTON_XY = (0.0, -0.14)
CONTINUOUS_BUTTON_X = (-0.08, 0.08)  # continuous difficulties: button x (m), uniform
CONTINUOUS_BUTTON_Y = (-0.17, -0.12)  # ... and y (m), clear of the cups (row y >= -0.045)
COVERED_PAUSE_STEPS = 8  # ButtonUnmaskExpert(wait_over_cup=True): still steps after the covering
READY_HOLD_STEPS = 40  # continuous difficulties: still, covered steps before the cups are released
RGBA_READY = (0.1, 0.8, 0.25, 1.0)  # the lit button cap: the cups may be lifted


class ButtonUnmask(CupGameTask):
    """Pressing the button makes the hovering cups descend over the cubes (and shuffle, if harder)."""

    name = "ButtonUnmask"
    step_limits = {"easy": 100, "medium": 130, "hard": 160, "easy-continuous": 160, "medium-continuous": 190}

    @classmethod
    def scene_spec(cls, difficulty: str) -> SceneSpec:
        count = cls.cup_counts[difficulty]
        return SceneSpec(cubes=count, cups=count, buttons=1)

    def _begin_episode(self, rng: np.random.Generator) -> None:
        if self.difficulty in CONTINUOUS:
            self._lay_out_cups(rng)
            xy = (rng.uniform(*CONTINUOUS_BUTTON_X), rng.uniform(*CONTINUOUS_BUTTON_Y))
            self.place_static(self.index.buttons[0], np.array([*xy, 0.0]))
            self._set_ready_light(False)
        else:
            self.place_static(self.index.buttons[0], np.array([*BUTTON_XY, 0.0]))
            self._lay_out_cups(rng)
        self.ready = False
        if self.difficulty in CONTINUOUS:  # 48 byte tokens at most: what the shipped configs take
            self.prompt = f"press the button, then uncover the {self.prompt_color} cube"
        else:
            self.prompt = f"press the button, then lift the cup hiding the {self.prompt_color} cube"

    def layout_params(self) -> dict[str, Any]:
        return {**super().layout_params(), "button": self.button_xy().tolist()}

    def _set_ready_light(self, on: bool) -> None:
        cap = self.model.geom("button0_cap").id
        self.model.geom_rgba[cap] = RGBA_READY if on else scene.RGBA_BUTTON_CAP

    def _evaluate(self) -> Outcome:
        if self._shuffle is None:
            if self.button_press_started():
                hold = READY_HOLD_STEPS if self.difficulty in CONTINUOUS else 0
                self._start_shuffle(hover_steps=0, hold_steps=hold)
            return RUNNING
        if self.cups_settled and not self.ready:
            self.ready = True
            if self.difficulty in CONTINUOUS:
                self._set_ready_light(True)
        return self._judge_cups()


class ButtonUnmaskExpert(LiftCupExpert):
    """Presses the button (holding it ``press_dwell`` control steps), then lifts the cup.

    By default it waits above the button until the cups are released. With ``wait_over_cup`` it
    waits there only until the cups have covered the cubes and ``COVERED_PAUSE_STEPS`` more, then
    moves above the chosen cup's knob with the fingers open and waits there for the release. The
    cup is still chosen after the colours are hidden: the move starts after step 32, the first
    replanning point of the SDK's default horizon, and until then its actions are the default
    expert's (``tests/evaluation/test_collect.py`` checks both on seeds 0-19 and 100000-100029).
    The grasp that follows the release is a straight descent.
    """

    def __init__(
        self,
        env: CupGameTask,
        cup: int | None = None,
        press_dwell: int = PRESS_DWELL,
        wait_over_cup: bool = False,
    ) -> None:
        if isinstance(press_dwell, bool) or not isinstance(press_dwell, int) or press_dwell < 1:
            raise ValueError(f"press_dwell: expected an integer >= 1, got {press_dwell!r}")
        if not isinstance(wait_over_cup, bool):
            raise ValueError(f"wait_over_cup: expected true or false, got {wait_over_cup!r}")
        super().__init__(env, cup)
        self.press_dwell = press_dwell
        self.wait_over_cup = wait_over_cup

    def plan(self) -> Iterator[Action]:
        yield from self.motion.press_button(self.env.button_xy(), self.press_dwell)
        if self.wait_over_cup:
            yield from self.motion.wait_until(lambda: self.env.cups_covered, max_steps=self.env.step_limit)
            yield from self.motion.hold(COVERED_PAUSE_STEPS)
            xy = self.env.cup_xy(self.chosen_cup())
            yield from self.motion.set_grip(OPEN, 0)
            yield from self.motion.move_to(np.array([*xy, SAFE_HEIGHT + KNOB_GRASP_HEIGHT]))
        yield from self.lift_cup()
