"""MoveCube: a video shows the cube moved onto the target by pushing or by pick-and-place; do the same."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from t2mem_client.tasks import scene
from t2mem_client.tasks.env import (
    ON_TABLE_HEIGHT,
    RUNNING,
    MemoryTaskEnv,
    Observation,
    Outcome,
    failed,
    succeeded,
    yaw_quat,
)
from t2mem_client.tasks.expert import CUBE_GRASP_HEIGHT, SAFE_HEIGHT, Action, ScriptedExpert
from t2mem_client.tasks.scene import SceneSpec

PUSH, PICK = "push", "pick"
METHODS = (PUSH, PICK)
EASY_CUBE_XY = (-0.1, 0.0)
EASY_TARGET_XY = (0.1, 0.0)
LAYOUT_BOUNDS = (0.2, 0.15)
MOVE_DISTANCE = (0.15, 0.22)
DISTRACTOR_CLEARANCE = 0.1
PUSH_GRIP = -0.5  # fingers 2 cm apart: both fingers bear on the cube's face
PUSH_HEIGHT = 0.018
PUSH_GAP = 0.02
PUSH_SPEED = 0.15
PUSHER_HALF_DEPTH = scene.FINGER_HALF[1]
PUSH_CONTACT_OFFSET = scene.CUBE_HALF + PUSHER_HALF_DEPTH  # TCP to cube centre while pushing
CARRY_HEIGHT = 0.08
RELEASE_HEIGHT = scene.CUBE_HALF + 0.005
DEMO_MAX_FRAMES = 120
DEMO_TAIL_FRAMES = 5


@dataclass(frozen=True)
class MoveLayout:
    """Where the red cube starts, the target, and the distractor cube (hard only)."""

    cube: np.ndarray
    target: np.ndarray
    distractor: np.ndarray | None

    @property
    def direction(self) -> np.ndarray:
        delta = self.target - self.cube
        return delta / np.linalg.norm(delta)

    @property
    def heading(self) -> float:
        return math.atan2(self.direction[1], self.direction[0])


def _distance_to_segment(point: np.ndarray, start: np.ndarray, end: np.ndarray) -> float:
    along = np.clip(np.dot(point - start, end - start) / np.dot(end - start, end - start), 0.0, 1.0)
    return float(np.linalg.norm(point - (start + along * (end - start))))


def random_layout(rng: np.random.Generator, with_distractor: bool) -> MoveLayout:
    """Cube and target inside the layout bounds, 15-22 cm apart; a distractor well off the path."""
    bounds = np.array(LAYOUT_BOUNDS)
    while True:
        cube = rng.uniform(-bounds, bounds)
        angle, distance = rng.uniform(-math.pi, math.pi), rng.uniform(*MOVE_DISTANCE)
        target = cube + distance * np.array([math.cos(angle), math.sin(angle)])
        if np.all(np.abs(target) <= bounds):
            break
    distractor = None
    while with_distractor:
        distractor = rng.uniform(-bounds, bounds)
        pusher_start = cube - (PUSH_CONTACT_OFFSET + PUSH_GAP) * (target - cube) / distance
        if _distance_to_segment(distractor, pusher_start, target) > DISTRACTOR_CLEARANCE:
            break
    return MoveLayout(cube, target, distractor)


def wrap_half_turn(angle: float) -> float:
    """Folds an angle into [-pi/2, pi/2) (the gripper is symmetric under a half turn)."""
    return (angle + math.pi / 2) % math.pi - math.pi / 2


class MoveCube(MemoryTaskEnv):
    """The demonstration's method is drawn per seed; the episode replays the same move."""

    name = "MoveCube"
    step_limits = {"easy": 120, "medium": 120, "hard": 120}

    @classmethod
    def scene_spec(cls, difficulty: str) -> SceneSpec:
        return SceneSpec(cubes=2 if difficulty == "hard" else 1, targets=1)

    def _begin_episode(self, rng: np.random.Generator) -> None:
        self.method = str(rng.choice(METHODS))
        if self.difficulty == "easy":
            self.demo_layout = MoveLayout(np.array(EASY_CUBE_XY), np.array(EASY_TARGET_XY), None)
        else:
            self.demo_layout = random_layout(rng, with_distractor=self.difficulty == "hard")
        self.layout = (
            random_layout(rng, with_distractor=True) if self.difficulty == "hard" else self.demo_layout
        )
        self.set_cube_color(0, scene.COLORS["red"])
        if self.difficulty == "hard":
            self.set_cube_color(1, scene.COLORS["blue"])
        self._apply_layout(self.demo_layout)
        self.prompt = "move the red cube onto the target the same way as in the video"

    def _apply_layout(self, layout: MoveLayout) -> None:
        self.active_layout = layout
        self.place_static(self.index.targets[0], np.array([*layout.target, 0.0]))
        cube_pos = np.array([*layout.cube, scene.CUBE_HALF])
        self.set_free_pose(self.index.cubes[0], cube_pos, yaw_quat(layout.heading))
        if layout.distractor is not None:
            self.set_free_pose(self.index.cubes[1], np.array([*layout.distractor, scene.CUBE_HALF]))
        self.left_table = False
        self.was_lifted = False

    def _record_demo(self) -> list[Observation]:
        demonstrator = MoveCubeExpert(self, method=self.method)
        frames = [self._observe()]
        tail = DEMO_TAIL_FRAMES
        self.demo_succeeded = False
        while len(frames) < DEMO_MAX_FRAMES and tail > 0:
            self._demo_control_step(demonstrator.act(frames[-1], {}), len(frames))
            frames.append(self._observe())
            self.demo_succeeded |= self._evaluate().success
            if self.demo_succeeded:
                tail -= 1
        self._restart_physics()
        self._apply_layout(self.layout)
        return frames

    def current_target(self) -> np.ndarray:
        """The target of the layout being played (the demonstration's during the video)."""
        return self.active_layout.target.copy()

    def _evaluate(self) -> Outcome:
        self.left_table |= self.cube_lift(0) > ON_TABLE_HEIGHT
        self.was_lifted |= self.cube_lifted(0)
        if self.method == PUSH and self.left_table:
            return failed("lifted the cube off the table; the video pushed it")
        if not self.cube_placed_on(0, self.current_target()):
            return RUNNING
        if self.method == PICK and not self.was_lifted:
            return failed("moved the cube onto the target without lifting it; the video picked it up")
        how = "pushed" if self.method == PUSH else "picked and placed"
        return succeeded(f"{how} the cube onto the target, as in the video")


class MoveCubeExpert(ScriptedExpert):
    """Pushes (fingers half open, face-on, slowly) or picks and places, as demonstrated.

    ``method`` overrides the demonstrated method (to script the wrong one).
    """

    env: MoveCube

    def __init__(self, env: MoveCube, method: str | None = None) -> None:
        super().__init__(env)
        if method is not None and method not in METHODS:
            raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
        self.method_override = method

    def plan(self) -> Iterator[Action]:
        method = self.env.method if self.method_override is None else self.method_override
        cube, target = self.env.cube_xy(0), self.env.current_target()
        if method == PUSH:
            yield from self.push(cube, target)
        else:
            yield from self.motion.pick(cube, CUBE_GRASP_HEIGHT, CARRY_HEIGHT, self.env.cube_yaw(0))
            yield from self.motion.place(target, RELEASE_HEIGHT, CARRY_HEIGHT)

    def push(self, cube: np.ndarray, target: np.ndarray) -> Iterator[Action]:
        direction = (target - cube) / np.linalg.norm(target - cube)
        yaw = wrap_half_turn(math.atan2(direction[1], direction[0]) + math.pi / 2)
        start = cube - direction * (PUSH_CONTACT_OFFSET + PUSH_GAP)
        end = target - direction * PUSH_CONTACT_OFFSET
        yield from self.motion.move_to(np.array([*start, SAFE_HEIGHT]), yaw)
        yield from self.motion.set_grip(PUSH_GRIP, 3)
        yield from self.motion.move_to(np.array([*start, PUSH_HEIGHT]), speed=0.3)
        yield from self.motion.move_to(np.array([*end, PUSH_HEIGHT]), speed=PUSH_SPEED)
        retreat = end - direction * PUSH_GAP
        yield from self.motion.move_to(np.array([*retreat, PUSH_HEIGHT]), speed=0.2)
        yield from self.motion.move_to(np.array([*retreat, SAFE_HEIGHT]), speed=0.3)
