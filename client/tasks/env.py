"""The shared environment core: action/observation spec, stepping, rendering and object predicates.

A task subclasses :class:`MemoryTaskEnv` and supplies its scene contents per difficulty, the
episode setup (layout, colours, prompt), optional kinematically driven motion, an optional
video prefix and its success/failure predicates. Everything else (action validation and
clipping, the mocap-driven gripper, 20 Hz control with physics substeps, the two cameras and
the grasp/lift/place/press predicates) lives here.
"""

from __future__ import annotations

import dataclasses
import math
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypedDict

import mujoco
import numpy as np

from t2mem_client.tasks import scene
from t2mem_client.tasks.scene import SceneSpec

DIFFICULTIES = ("easy", "medium", "hard")
ACTION_FIELDS = ("x", "y", "z", "yaw", "gripper")
ACTION_LOW = np.array([-0.3, -0.25, 0.015, -math.pi / 2, -1.0])
ACTION_HIGH = np.array([0.3, 0.25, 0.4, math.pi / 2, 1.0])
MAX_EE_STEP = 0.05  # metres per control step (1 m/s)
MAX_YAW_STEP = 0.25  # radians per control step (5 rad/s)
CAMERAS = ("front", "wrist")
MAX_RENDERED_GEOMS = 500

LIFT_HEIGHT = 0.05
CUP_LIFT_HEIGHT = 0.15
PLACE_RADIUS = scene.TARGET_RADIUS
ON_TABLE_HEIGHT = 0.01
BUTTON_PRESS_DEPTH = 0.005
GRASP_NORMAL_ALIGNMENT = 0.7
# Privileged task facts that ``layout_params`` reports where a task has them.
LAYOUT_FACTS = ("colors", "target_cup", "method", "required_swings", "required_pass", "highlighted")


class Observation(TypedDict):
    """One observation: camera images (empty without rendering), proprioception and the prompt."""

    images: dict[str, np.ndarray]
    state: np.ndarray
    prompt: str


@dataclass(frozen=True)
class Outcome:
    """What a control step decided about the episode."""

    success: bool = False
    failure: bool = False
    reason: str = ""

    @property
    def terminal(self) -> bool:
        return self.success or self.failure


RUNNING = Outcome()
# The failure of an episode whose physics MuJoCo reset mid-step (``_simulate_control_step``).
UNSTABLE = "simulation unstable (MuJoCo reset the physics)"


_BAD_VALUE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


class PhysicsUnstable(RuntimeError):
    """MuJoCo reset the physics while ``reset`` recorded an episode's demonstration prefix: the
    prefix would show the reset state, so no episode is started."""


def succeeded(reason: str) -> Outcome:
    return Outcome(success=True, reason=reason)


def failed(reason: str) -> Outcome:
    return Outcome(failure=True, reason=reason)


def yaw_quat(yaw: float) -> np.ndarray:
    """The (w, x, y, z) quaternion of a rotation by ``yaw`` about the world z axis."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def validate_action(action: Any) -> np.ndarray:
    """Checks shape and finiteness and clips to the workspace; returns float64[5]."""
    try:
        values = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action: expected 5 numbers {list(ACTION_FIELDS)}, got {action!r}") from err
    if values.shape != (len(ACTION_FIELDS),):
        raise ValueError(
            f"action: expected shape ({len(ACTION_FIELDS)},) holding {list(ACTION_FIELDS)}, "
            f"got shape {values.shape}"
        )
    for i, name in enumerate(ACTION_FIELDS):
        if not math.isfinite(values[i]):
            raise ValueError(f"action[{i}] ({name}): expected a finite value, got {values[i]}")
    return np.clip(values, ACTION_LOW, ACTION_HIGH)


def gripper_width_for(command: float) -> float:
    """Finger opening commanded by a gripper value in [-1 (closed), +1 (open)]."""
    return (command + 1.0) / 2.0 * scene.GRIPPER_MAX_WIDTH


@dataclass
class FreeBody:
    """Addresses of one free-jointed body."""

    body: int
    qpos: int
    dof: int


@dataclass
class SceneIndex:
    """Ids and state addresses of everything a task reads or writes."""

    gripper: FreeBody
    mocap: int
    fingers: tuple[int, int]
    finger_qpos: tuple[int, int]
    gripper_geoms: np.ndarray
    cubes: list[FreeBody]
    cube_materials: list[int]
    cups: list[FreeBody]
    buttons: list[int]
    button_qpos: list[int]
    targets: list[int]
    geom_body: np.ndarray = field(repr=False)

    @classmethod
    def of(cls, model: mujoco.MjModel, spec: SceneSpec) -> SceneIndex:
        def free(name: str) -> FreeBody:
            joint = model.joint(name)
            return FreeBody(model.body(name).id, int(joint.qposadr[0]), int(joint.dofadr[0]))

        fingers = (model.body("finger_left").id, model.body("finger_right").id)
        gripper_bodies = {model.body("gripper").id, *fingers}
        return cls(
            gripper=free("gripper"),
            mocap=int(model.body("ee_target").mocapid[0]),
            fingers=fingers,
            finger_qpos=(
                int(model.joint("finger_left").qposadr[0]),
                int(model.joint("finger_right").qposadr[0]),
            ),
            gripper_geoms=np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in gripper_bodies]),
            cubes=[free(f"cube{i}") for i in range(spec.cubes)],
            cube_materials=[model.material(f"cube{i}").id for i in range(spec.cubes)],
            cups=[free(f"cup{i}") for i in range(spec.cups)],
            buttons=[model.body(f"button{i}").id for i in range(spec.buttons)],
            button_qpos=[int(model.joint(f"button{i}").qposadr[0]) for i in range(spec.buttons)],
            targets=[model.body(f"target{i}").id for i in range(spec.targets)],
            geom_body=model.geom_bodyid.copy(),
        )


def _make_renderer(model: mujoco.MjModel, image_size: int) -> mujoco.Renderer:
    """One offscreen renderer per compiled scene; it renders both cameras."""
    try:
        return mujoco.Renderer(model, image_size, image_size, max_geom=MAX_RENDERED_GEOMS)
    except Exception as err:  # MuJoCo raises FatalError or a GL backend error without a display
        backend = os.environ.get("MUJOCO_GL")
        raise RuntimeError(
            f"offscreen rendering failed (MUJOCO_GL={backend!r}); headless machines need MUJOCO_GL=egl "
            "(or osmesa) set before mujoco is first imported, e.g. by importing t2mem_client.tasks first"
        ) from err


@dataclass
class CompiledScene:
    model: mujoco.MjModel
    data: mujoco.MjData
    index: SceneIndex
    renderer: mujoco.Renderer | None


class MemoryTaskEnv(ABC):
    """Base class of the memory tasks; see the package docstring for the full spec."""

    name: ClassVar[str]
    step_limits: ClassVar[Mapping[str, int]]
    difficulties: ClassVar[tuple[str, ...]] = DIFFICULTIES  # what ``reset`` accepts

    def __init__(self, image_size: int = 224, render: bool = True) -> None:
        if not isinstance(image_size, int) or image_size < 16:
            raise ValueError(f"image_size: expected an int >= 16, got {image_size!r}")
        self.image_size = image_size
        self.render_images = render
        self._scenes: dict[str, CompiledScene] = {}
        self._scene: CompiledScene | None = None
        self.difficulty = "easy"
        self.seed = 0
        self.prompt = ""
        self.episode_index = 0
        self.steps = 0
        self._done = True
        self._mocap_pos = np.array(scene.GRIPPER_HOME)
        self._mocap_yaw = 0.0
        self._driven: dict[int, tuple[int, np.ndarray]] = {}  # qpos address -> (dof address, pose)
        self._pressed = np.zeros(0, dtype=bool)
        self._new_presses = np.zeros(0, dtype=bool)
        self.episode_layout: dict[str, Any] = {}  # layout_params() of the current episode

    # ------------------------------------------------------------------ task hooks
    @classmethod
    @abstractmethod
    def scene_spec(cls, difficulty: str) -> SceneSpec:
        """The objects the scene of ``difficulty`` contains (image size is filled in by the env)."""

    @abstractmethod
    def _begin_episode(self, rng: np.random.Generator) -> None:
        """Lays out the objects, sets colours, the prompt and the task's bookkeeping."""

    @abstractmethod
    def _evaluate(self) -> Outcome:
        """Updates the task's bookkeeping after a control step and judges the episode."""

    def _record_demo(self) -> list[Observation]:
        """Plays the video prefix (if the task has one) and returns its frames."""
        return []

    def layout_params(self) -> dict[str, Any]:
        """The episode's layout as JSON-ready numbers, read right after it is laid out (before any
        prefix): free-body xyz, button and target xy, and the task's privileged facts. Read-only."""
        data, model, index = self.data, self.model, self.index
        params: dict[str, Any] = {
            "cubes": [data.qpos[b.qpos : b.qpos + 3].tolist() for b in index.cubes],
            "cups": [data.qpos[b.qpos : b.qpos + 3].tolist() for b in index.cups],
            "buttons": [model.body_pos[b, :2].tolist() for b in index.buttons],
            "targets": [model.body_pos[b, :2].tolist() for b in index.targets],
        }
        for key in LAYOUT_FACTS:
            value = getattr(self, key, None)
            if value is not None:
                params[key] = value.tolist() if isinstance(value, np.ndarray) else value
        return params

    def _advance_motion(self) -> None:
        """Updates kinematically driven bodies (see :meth:`drive`) before a control step's physics.

        By default nothing is driven by script.
        """
        return None

    # ------------------------------------------------------------------ public API
    def reset(self, seed: int, difficulty: str = "easy") -> tuple[Observation, dict[str, Any]]:
        """Starts the episode that ``seed`` and ``difficulty`` determine (after its video prefix, if any).

        ``info["demo"]`` holds the prefix frames (observations; an empty list without a prefix),
        ``info["layout"]`` the episode's layout parameters (:meth:`layout_params`).
        """
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
        if difficulty not in self.difficulties:
            raise ValueError(f"difficulty: expected one of {self.difficulties}, got {difficulty!r}")
        self._scene = self._compiled(difficulty)
        self.difficulty = difficulty
        self.seed = int(seed)
        self.episode_index += 1
        self._restart_physics()
        self._begin_episode(np.random.default_rng(self.seed))
        layout = self.episode_layout = self.layout_params()
        mujoco.mj_forward(self.model, self.data)
        demo = self._record_demo()
        mujoco.mj_forward(self.model, self.data)
        self.steps = 0
        self._done = False
        info = {"demo": demo, "layout": layout, "success": False, "failure": False, "reason": "", "step": 0}
        return self._observe(), info

    def step(self, action: Any) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        """One 20 Hz control step; returns ``(obs, reward, terminated, truncated, info)``.

        The predicates are judged after the step's physics; reward is 1.0 on success, else 0.0.
        """
        target = validate_action(action)
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        stable = self._simulate_control_step(target)
        self.steps += 1
        outcome = self._evaluate() if stable else failed(UNSTABLE)
        truncated = not outcome.terminal and self.steps >= self.step_limits[self.difficulty]
        reason = "step limit reached" if truncated else outcome.reason
        self._done = outcome.terminal or truncated
        info = {"success": outcome.success, "failure": outcome.failure, "reason": reason, "step": self.steps}
        return self._observe(), float(outcome.success), outcome.terminal, truncated, info

    def close(self) -> None:
        """Frees the compiled scenes and their renderers; a later reset() compiles them again."""
        for compiled in self._scenes.values():
            if compiled.renderer is not None:
                compiled.renderer.close()
        self._scenes.clear()
        self._scene = None

    @property
    def step_limit(self) -> int:
        return self.step_limits[self.difficulty]

    # ------------------------------------------------------------------ scene access
    @property
    def model(self) -> mujoco.MjModel:
        return self._active().model

    @property
    def data(self) -> mujoco.MjData:
        return self._active().data

    @property
    def index(self) -> SceneIndex:
        return self._active().index

    def _active(self) -> CompiledScene:
        if self._scene is None:
            raise RuntimeError("no episode: call reset() first")
        return self._scene

    def _compiled(self, difficulty: str) -> CompiledScene:
        if difficulty not in self._scenes:
            spec = dataclasses.replace(self.scene_spec(difficulty), image_size=self.image_size)
            model = mujoco.MjModel.from_xml_string(scene.scene_xml(spec))
            renderer = _make_renderer(model, self.image_size) if self.render_images else None
            self._scenes[difficulty] = CompiledScene(
                model, mujoco.MjData(model), SceneIndex.of(model, spec), renderer
            )
        return self._scenes[difficulty]

    def _restart_physics(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self._driven = {}
        self._mocap_pos = np.array(scene.GRIPPER_HOME)
        self._mocap_yaw = 0.0
        self._place_gripper(self._mocap_pos, self._mocap_yaw)
        buttons = len(self.index.buttons)
        self._pressed = np.zeros(buttons, dtype=bool)
        self._new_presses = np.zeros(buttons, dtype=bool)

    def _place_gripper(self, pos: np.ndarray, yaw: float) -> None:
        """Puts gripper and mocap at a pose, with the fingers open."""
        quat = yaw_quat(yaw)
        self.set_free_pose(self.index.gripper, pos, quat)
        self.data.mocap_pos[self.index.mocap] = pos
        self.data.mocap_quat[self.index.mocap] = quat
        self.data.qpos[list(self.index.finger_qpos)] = scene.FINGER_MAX_OPENING
        self.data.ctrl[:2] = scene.FINGER_MAX_OPENING

    # ------------------------------------------------------------------ simulation
    def _demo_control_step(self, target: np.ndarray, frame: int) -> None:
        """``_simulate_control_step`` while ``reset`` records prefix frame ``frame``; raises
        ``PhysicsUnstable`` where MuJoCo reset the physics."""
        if not self._simulate_control_step(target):
            raise PhysicsUnstable(f"{self.name}: {UNSTABLE} while recording prefix frame {frame}")

    def _simulate_control_step(self, target: np.ndarray) -> bool:
        """Moves the mocap towards ``target`` (speed-limited) over the physics substeps; whether
        the physics stayed stable: MuJoCo resets its state on a NaN, infinite or huge position,
        velocity or acceleration (its "simulation is unstable" warning), which sets its clock
        back, so a control step whose clock did not advance by its substeps was reset."""
        start_time, resets = self.data.time, self._physics_resets()
        start_pos, start_yaw = self._mocap_pos.copy(), self._mocap_yaw
        delta = target[:3] - start_pos
        distance = float(np.linalg.norm(delta))
        if distance > MAX_EE_STEP:
            delta *= MAX_EE_STEP / distance
        yaw_delta = float(np.clip(target[3] - start_yaw, -MAX_YAW_STEP, MAX_YAW_STEP))
        self.data.ctrl[:2] = gripper_width_for(float(target[4])) / 2
        self._advance_motion()
        model, data, mocap = self.model, self.data, self.index.mocap
        for k in range(1, scene.SUBSTEPS + 1):
            fraction = k / scene.SUBSTEPS
            data.mocap_pos[mocap] = start_pos + fraction * delta
            data.mocap_quat[mocap] = yaw_quat(start_yaw + fraction * yaw_delta)
            self._apply_driven_poses()
            mujoco.mj_step(model, data)
        self._apply_driven_poses()
        mujoco.mj_forward(model, data)
        self._mocap_pos = start_pos + delta
        self._mocap_yaw = start_yaw + yaw_delta
        self._update_buttons()
        expected = start_time + scene.SUBSTEPS * model.opt.timestep
        return abs(data.time - expected) < model.opt.timestep / 2 and self._physics_resets() == resets

    def _physics_resets(self) -> int:
        """How many times MuJoCo has reset this episode's physics for a NaN, infinite or huge
        position, velocity or acceleration (its warning counters, which survive the reset)."""
        warnings = self.data.warning
        return sum(int(warnings[int(w)].number) for w in _BAD_VALUE_WARNINGS)

    def _apply_driven_poses(self) -> None:
        """Driven bodies are kinematic: their pose is set and their velocity held at zero, so
        that neither gravity nor a contact (the gripper pushing a hovering cup) builds up a
        velocity that the next substep's contacts turn into a huge force."""
        data = self.data
        for qpos_adr, (dof_adr, pose) in self._driven.items():
            data.qpos[qpos_adr : qpos_adr + 7] = pose
            data.qvel[dof_adr : dof_adr + 6] = 0.0

    def _update_buttons(self) -> None:
        depths = -self.data.qpos[self.index.button_qpos]
        pressed = depths > BUTTON_PRESS_DEPTH
        self._new_presses = pressed & ~self._pressed
        self._pressed = pressed

    def drive(self, body: FreeBody, pos: np.ndarray) -> None:
        """Holds ``body`` kinematically at ``pos`` (upright) until :meth:`release`, every substep."""
        pose = np.concatenate([pos, yaw_quat(0.0)])
        self._driven[body.qpos] = (body.dof, pose)
        self.set_free_pose(body, pos)

    def release(self, body: FreeBody) -> None:
        """Hands a driven body back to the physics, at rest."""
        self._driven.pop(body.qpos, None)
        self.data.qvel[body.dof : body.dof + 6] = 0.0

    def set_free_pose(self, body: FreeBody, pos: np.ndarray, quat: np.ndarray | None = None) -> None:
        self.data.qpos[body.qpos : body.qpos + 3] = pos
        self.data.qpos[body.qpos + 3 : body.qpos + 7] = yaw_quat(0.0) if quat is None else quat
        self.data.qvel[body.dof : body.dof + 6] = 0.0

    def place_static(self, body_id: int, pos: np.ndarray) -> None:
        """Moves a static body (button, target) for this episode."""
        self.model.body_pos[body_id] = pos

    def set_cube_color(self, cube: int, rgba: tuple[float, float, float, float]) -> None:
        self.model.mat_rgba[self.index.cube_materials[cube]] = rgba

    def set_cube_glow(self, cube: int, emission: float) -> None:
        self.model.mat_emission[self.index.cube_materials[cube]] = emission

    # ------------------------------------------------------------------ observation
    def _observe(self) -> Observation:
        return {"images": self._render(), "state": self.gripper_state(), "prompt": self.prompt}

    def _render(self) -> dict[str, np.ndarray]:
        renderer = self._active().renderer
        if renderer is None:
            return {}
        images = {}
        for camera in CAMERAS:
            renderer.update_scene(self.data, camera=camera)
            images[camera] = renderer.render()
        return images

    def gripper_state(self) -> np.ndarray:
        """float32[5]: TCP xyz, yaw and finger opening (m)."""
        data, index = self.data, self.index
        w, _, _, z = data.xquat[index.gripper.body]
        yaw = 2.0 * math.atan2(z, w)
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
        width = data.qpos[index.finger_qpos[0]] + data.qpos[index.finger_qpos[1]]
        return np.array([*data.xpos[index.gripper.body], yaw, width], dtype=np.float32)

    def hold_action(self) -> np.ndarray:
        """An action that keeps the current mocap pose with the gripper open."""
        return np.array([*self._mocap_pos, self._mocap_yaw, 1.0])

    # ------------------------------------------------------------------ predicates
    def body_xy(self, body: int) -> np.ndarray:
        return self.data.xpos[body, :2].copy()

    def cube_xy(self, cube: int) -> np.ndarray:
        return self.body_xy(self.index.cubes[cube].body)

    def cube_yaw(self, cube: int) -> float:
        """A cube's rotation about z, folded into [-pi/4, pi/4] (its faces repeat every pi/2)."""
        w, _, _, z = self.data.xquat[self.index.cubes[cube].body]
        yaw = 2.0 * math.atan2(z, w)
        return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4

    def cube_lift(self, cube: int) -> float:
        """Height of a cube above its resting height on the table."""
        return float(self.data.xpos[self.index.cubes[cube].body, 2] - scene.CUBE_HALF)

    def cup_lift(self, cup: int) -> float:
        """Height of a cup's rim above the table."""
        return float(self.data.xpos[self.index.cups[cup].body, 2])

    def _gripper_contacts(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Gripper-side body ids and contact normals (pointing away from the gripper) with ``body``."""
        data = self.data
        if data.ncon == 0:
            return np.zeros(0, dtype=int), np.zeros((0, 3))
        geoms = data.contact.geom
        bodies = self.index.geom_body[geoms]
        normals = data.contact.frame[:, :3]
        gripper_first = np.isin(geoms[:, 0], self.index.gripper_geoms) & (bodies[:, 1] == body)
        gripper_second = np.isin(geoms[:, 1], self.index.gripper_geoms) & (bodies[:, 0] == body)
        touching = np.concatenate([bodies[gripper_first, 0], bodies[gripper_second, 1]])
        normals = np.concatenate([normals[gripper_first], -normals[gripper_second]])
        return touching, normals

    def is_grasped(self, body: int) -> bool:
        """Both finger pads press on ``body`` from opposite sides along the opening axis."""
        touching, normals = self._gripper_contacts(body)
        if touching.size == 0:
            return False
        opening_axis = self.data.xmat[self.index.gripper.body].reshape(3, 3)[:, 0]
        along = normals @ opening_axis
        left, right = self.index.fingers
        # The left finger sits at -x and pushes towards +x; the right one the opposite way.
        left_holds = np.any((touching == left) & (along > GRASP_NORMAL_ALIGNMENT))
        right_holds = np.any((touching == right) & (along < -GRASP_NORMAL_ALIGNMENT))
        return bool(left_holds and right_holds)

    def is_released(self, body: int) -> bool:
        """No part of the gripper touches ``body``."""
        return self._gripper_contacts(body)[0].size == 0

    def cube_placed_on(self, cube: int, point: np.ndarray) -> bool:
        """Released, resting on the table and within the placement radius of ``point``."""
        resting = self.cube_lift(cube) < ON_TABLE_HEIGHT
        near = np.linalg.norm(self.cube_xy(cube) - point) < PLACE_RADIUS
        return bool(resting and near and self.is_released(self.index.cubes[cube].body))

    def cube_lifted(self, cube: int) -> bool:
        return self.cube_lift(cube) > LIFT_HEIGHT and self.is_grasped(self.index.cubes[cube].body)

    def cup_lifted(self, cup: int) -> bool:
        return self.cup_lift(cup) > CUP_LIFT_HEIGHT and self.is_grasped(self.index.cups[cup].body)

    def button_press_started(self, button: int = 0) -> bool:
        """Whether the button's depth crossed 5 mm during the last control step."""
        return bool(self._new_presses[button])

    def target_xy(self, target: int) -> np.ndarray:
        return self.model.body_pos[self.index.targets[target], :2].copy()

    def button_xy(self, button: int = 0) -> np.ndarray:
        return self.model.body_pos[self.index.buttons[button], :2].copy()
