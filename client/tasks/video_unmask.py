"""VideoUnmask: remember which cup a video showed covering which colour, then lift the right cup."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from t2mem_client.tasks.cups import DESCEND_STEPS, SWAP_PAUSE_STEPS, SWAP_STEPS, CupGameTask, LiftCupExpert
from t2mem_client.tasks.env import Observation, Outcome
from t2mem_client.tasks.expert import Action
from t2mem_client.tasks.scene import SceneSpec

OCCLUSION_FRAME = 32
HOVER_FRAMES = OCCLUSION_FRAME - DESCEND_STEPS
TAIL_FRAMES = 33
PREFIX_FRAMES = {
    difficulty: OCCLUSION_FRAME + 1 + swaps * (SWAP_PAUSE_STEPS + SWAP_STEPS) + TAIL_FRAMES
    for difficulty, swaps in CupGameTask.cup_swaps.items()
}


class VideoUnmask(CupGameTask):
    """The video prefix shows the coloured cubes, then identical cups cover them (frame 32)."""

    name = "VideoUnmask"
    step_limits = {"easy": 80, "medium": 80, "hard": 100, "easy-continuous": 80, "medium-continuous": 80}

    @classmethod
    def scene_spec(cls, difficulty: str) -> SceneSpec:
        count = cls.cup_counts[difficulty]
        return SceneSpec(cubes=count, cups=count)

    def _begin_episode(self, rng: np.random.Generator) -> None:
        self._lay_out_cups(rng)
        self.prompt = f"lift the cup hiding the {self.prompt_color} cube"

    def _record_demo(self) -> list[Observation]:
        self._start_shuffle(HOVER_FRAMES)
        frames = [self._observe()]
        hold = self.hold_action()
        for _ in range(PREFIX_FRAMES[self.difficulty] - 1):
            self._demo_control_step(hold, len(frames))
            frames.append(self._observe())
        return frames

    def _evaluate(self) -> Outcome:
        return self._judge_cups()


class VideoUnmaskExpert(LiftCupExpert):
    def plan(self) -> Iterator[Action]:
        yield from self.lift_cup()
