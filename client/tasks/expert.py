"""Scripted experts: waypoint plans with smooth (cosine-eased) motions, read from privileged state.

An expert's plan is a generator of actions written as a script (``yield from motion.move_to(...)``);
:class:`ScriptedExpert` restarts the plan whenever the environment starts a new episode and,
once a plan is exhausted, keeps repeating its last action.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from t2mem_client.tasks import scene
from t2mem_client.tasks.env import MemoryTaskEnv, Observation

OPEN = 1.0
CLOSED = -1.0
SAFE_HEIGHT = 0.1
CUBE_GRASP_HEIGHT = scene.CUBE_HALF
KNOB_GRASP_HEIGHT = scene.KNOB_CENTER_Z + 0.004
BUTTON_HOVER_HEIGHT = scene.BUTTON_CAP_TOP_Z - scene.FINGER_TIP_Z + 0.01
BUTTON_PRESS_HEIGHT = scene.BUTTON_CAP_TOP_Z - scene.FINGER_TIP_Z - 0.016
GRIP_STEPS = 6
PRESS_DWELL = 3  # control steps a press holds the cap down
CRUISE_SPEED = 0.5  # m/s, mean speed of a cosine-eased move
CONTROL_DT = 1.0 / scene.CONTROL_HZ

Action = np.ndarray


class Motion:
    """The expert's commanded pose; its methods yield the actions of one motion primitive."""

    def __init__(self, pos: np.ndarray, yaw: float, grip: float) -> None:
        self.pos = np.asarray(pos, dtype=np.float64).copy()
        self.yaw = float(yaw)
        self.grip = float(grip)

    def action(self) -> Action:
        return np.array([*self.pos, self.yaw, self.grip], dtype=np.float32)

    def move_to(
        self, pos: np.ndarray, yaw: float | None = None, speed: float = CRUISE_SPEED, min_steps: int = 3
    ) -> Iterator[Action]:
        """Cosine-eased straight-line move of the TCP (and yaw) to ``pos``."""
        start, goal = self.pos.copy(), np.asarray(pos, dtype=np.float64)
        start_yaw = self.yaw
        goal_yaw = start_yaw if yaw is None else float(yaw)
        distance = float(np.linalg.norm(goal - start))
        steps = max(min_steps, math.ceil(distance / (speed * CONTROL_DT)))
        for i in range(1, steps + 1):
            eased = 0.5 - 0.5 * math.cos(math.pi * i / steps)
            self.pos = start + eased * (goal - start)
            self.yaw = start_yaw + eased * (goal_yaw - start_yaw)
            yield self.action()

    def set_grip(self, grip: float, steps: int = GRIP_STEPS) -> Iterator[Action]:
        """Commands the gripper and holds the pose for ``steps`` control steps."""
        self.grip = grip
        for _ in range(steps):
            yield self.action()

    def hold(self, steps: int) -> Iterator[Action]:
        for _ in range(steps):
            yield self.action()

    def wait_until(self, condition: Callable[[], bool], max_steps: int) -> Iterator[Action]:
        """Holds the pose until ``condition`` holds (checked before each step), at most ``max_steps``."""
        for _ in range(max_steps):
            if condition():
                return
            yield self.action()

    # ---------------------------------------------------------------- composite primitives
    def pick(self, xy: np.ndarray, grasp_height: float, lift_to: float, yaw: float = 0.0) -> Iterator[Action]:
        """Approach from above with the gripper open, descend, close and lift straight up."""
        yield from self.move_to(np.array([*xy, SAFE_HEIGHT + grasp_height]), yaw)
        yield from self.set_grip(OPEN, 0)
        yield from self.move_to(np.array([*xy, grasp_height]), speed=0.3)
        yield from self.set_grip(CLOSED)
        yield from self.move_to(np.array([*xy, lift_to]), speed=0.35)

    def place(self, xy: np.ndarray, release_height: float, carry_height: float) -> Iterator[Action]:
        """Carry at ``carry_height`` to above ``xy``, lower, open and retreat upwards."""
        yield from self.move_to(np.array([*xy, carry_height]))
        yield from self.move_to(np.array([*xy, release_height]), speed=0.3)
        yield from self.set_grip(OPEN)
        yield from self.move_to(np.array([*xy, carry_height]), speed=0.35)

    def hover_over_button(self, xy: np.ndarray) -> Iterator[Action]:
        """Closed fingers just above the button cap."""
        yield from self.move_to(np.array([*xy, BUTTON_HOVER_HEIGHT]), 0.0)
        yield from self.set_grip(CLOSED, 0)

    def push_button(self, xy: np.ndarray, dwell: int = PRESS_DWELL) -> Iterator[Action]:
        """From hover: down onto the cap (past the press depth), hold ``dwell`` steps, back up."""
        yield from self.move_to(np.array([*xy, BUTTON_PRESS_HEIGHT]), speed=0.3, min_steps=2)
        yield from self.hold(dwell)
        yield from self.move_to(np.array([*xy, BUTTON_HOVER_HEIGHT]), speed=0.3, min_steps=2)

    def press_button(self, xy: np.ndarray, dwell: int = PRESS_DWELL) -> Iterator[Action]:
        yield from self.hover_over_button(xy)
        yield from self.push_button(xy, dwell)


class ScriptedExpert(ABC):
    """Base of the per-task experts: ``act(obs, info) -> float32[5]`` following a scripted plan."""

    def __init__(self, env: MemoryTaskEnv) -> None:
        self.env = env
        self._episode = -1
        self._plan: Iterator[Action] = iter(())
        self.motion = Motion(np.array(scene.GRIPPER_HOME), 0.0, OPEN)
        self._last: Action = self.motion.action()

    def act(self, obs: Observation, info: dict[str, Any]) -> Action:
        if self._episode != self.env.episode_index:
            self._episode = self.env.episode_index
            state = self.env.gripper_state()
            self.motion = Motion(state[:3], float(state[3]), OPEN)
            self._last = self.motion.action()
            self._plan = self.plan()
        self._last = next(self._plan, self._last)
        return self._last.copy()

    @abstractmethod
    def plan(self) -> Iterator[Action]:
        """The episode's actions, in order (may read the environment's privileged state)."""
