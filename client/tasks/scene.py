"""MJCF building blocks for the memory tasks: table, floating gripper, cubes, cups, buttons, targets.

Every scene is an MJCF string assembled from the functions below and compiled once per
(task, difficulty). Object positions are written into the model or the state at reset, so one
compiled model serves every seed of a difficulty.

Frames and sizes (metres, world frame): the table surface is the plane z = 0, +x points to the
robot's right as seen from the front camera, +y points away from the front camera. A cup's
body origin is the centre of its rim (so its z is how far it is lifted); a cube's is its centre.
The gripper body origin is the tool centre point (TCP), midway between the finger pads.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

TABLE_HALF_XY = (0.6, 0.6)
CUBE_HALF = 0.02
CUP_HALF = 0.035
CUP_WALL = 0.004
CUP_HEIGHT = 0.06
CUP_FOOT_RADIUS = 0.003
KNOB_HALF = (0.012, 0.012, 0.02)
KNOB_CENTER_Z = CUP_HEIGHT + KNOB_HALF[2]
FINGER_HALF = (0.006, 0.012, 0.025)
FINGER_CENTER_Z = 0.01
FINGER_TIP_Z = FINGER_CENTER_Z - FINGER_HALF[2]
FINGER_MAX_OPENING = 0.04
GRIPPER_MAX_WIDTH = 2 * FINGER_MAX_OPENING
TARGET_RADIUS = 0.05
BUTTON_HOUSING_RADIUS = 0.035
BUTTON_HOUSING_HEIGHT = 0.02
BUTTON_CAP_RADIUS = 0.022
BUTTON_CAP_HALF_HEIGHT = 0.0075
BUTTON_TRAVEL = 0.012
BUTTON_CAP_TOP_Z = BUTTON_HOUSING_HEIGHT + 2 * BUTTON_CAP_HALF_HEIGHT

TIMESTEP = 0.005
CONTROL_HZ = 20
SUBSTEPS = round(1.0 / (CONTROL_HZ * TIMESTEP))

RGBA_TABLE = (0.78, 0.76, 0.72, 1.0)
RGBA_CUP = (0.55, 0.42, 0.3, 1.0)
RGBA_GRIPPER = (0.22, 0.22, 0.25, 1.0)
RGBA_FINGER = (0.45, 0.45, 0.5, 1.0)
RGBA_TARGET = (0.2, 0.75, 0.3, 1.0)
RGBA_BUTTON_HOUSING = (0.3, 0.3, 0.32, 1.0)
RGBA_BUTTON_CAP = (0.95, 0.5, 0.05, 1.0)

COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.95, 0.08, 0.08, 1.0),
    "green": (0.08, 0.85, 0.12, 1.0),
    "blue": (0.1, 0.2, 1.0, 1.0),
    "yellow": (0.95, 0.85, 0.05, 1.0),
    "purple": (0.6, 0.1, 0.85, 1.0),
}

GRIPPER_HOME = (0.0, 0.1, 0.17)


@dataclass(frozen=True)
class SceneSpec:
    """What a task's scene contains; positions are placeholders that reset overwrites."""

    cubes: int = 0
    cups: int = 0
    buttons: int = 0
    targets: int = 0
    image_size: int = 224


def _fmt(values: Sequence[float]) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def cube_xml(index: int) -> str:
    """A free cube with its own material, so colour and glow can be set per episode."""
    return f"""
    <body name="cube{index}" pos="{0.1 * index:.3f} 0.3 {CUBE_HALF}">
      <freejoint name="cube{index}"/>
      <geom name="cube{index}" type="box" size="{_fmt([CUBE_HALF] * 3)}" material="cube{index}"
            mass="0.05" friction="1 0.01 0.001" condim="4"/>
    </body>"""


def cup_xml(index: int) -> str:
    """An upside-down open box with a knob on top; the body origin is the rim centre."""
    inner = CUP_HALF - CUP_WALL
    half_h = CUP_HEIGHT / 2
    walls = [
        ((inner + CUP_WALL / 2, 0, half_h), (CUP_WALL / 2, CUP_HALF, half_h)),
        ((-inner - CUP_WALL / 2, 0, half_h), (CUP_WALL / 2, CUP_HALF, half_h)),
        ((0, inner + CUP_WALL / 2, half_h), (inner, CUP_WALL / 2, half_h)),
        ((0, -inner - CUP_WALL / 2, half_h), (inner, CUP_WALL / 2, half_h)),
        ((0, 0, CUP_HEIGHT - CUP_WALL / 2), (inner, inner, CUP_WALL / 2)),
    ]
    wall_geoms = "".join(
        f'\n      <geom type="box" pos="{_fmt(pos)}" size="{_fmt(size)}" class="cup"/>' for pos, size in walls
    )
    corner = CUP_HALF - CUP_FOOT_RADIUS
    feet = "".join(
        f'\n      <geom pos="{_fmt((sx * corner, sy * corner, CUP_FOOT_RADIUS))}" class="cup_foot"/>'
        for sx in (-1, 1)
        for sy in (-1, 1)
    )
    return f"""
    <body name="cup{index}" pos="{0.1 * index:.3f} -0.3 0">
      <freejoint name="cup{index}"/>{wall_geoms}{feet}
      <geom name="knob{index}" type="box" pos="0 0 {KNOB_CENTER_Z:.6g}" size="{_fmt(KNOB_HALF)}" class="cup"/>
    </body>"""


def button_xml(index: int) -> str:
    """A static housing with a spring-loaded cap on a vertical slide joint."""
    cap_z = BUTTON_HOUSING_HEIGHT + BUTTON_CAP_HALF_HEIGHT
    return f"""
    <body name="button{index}" pos="0.2 {-0.1 - 0.1 * index:.3f} 0">
      <geom type="cylinder" size="{BUTTON_HOUSING_RADIUS} {BUTTON_HOUSING_HEIGHT / 2}"
            pos="0 0 {BUTTON_HOUSING_HEIGHT / 2}" rgba="{_fmt(RGBA_BUTTON_HOUSING)}"/>
      <body name="button{index}_cap" pos="0 0 {cap_z:.6g}" gravcomp="1">
        <joint name="button{index}" type="slide" axis="0 0 1" range="{-BUTTON_TRAVEL} 0" limited="true"
               stiffness="150" springref="0" damping="2"/>
        <geom name="button{index}_cap" type="cylinder" size="{BUTTON_CAP_RADIUS} {BUTTON_CAP_HALF_HEIGHT}"
              mass="0.02" rgba="{_fmt(RGBA_BUTTON_CAP)}"/>
      </body>
    </body>"""


def target_xml(index: int) -> str:
    """A flat, visual-only disc on the table; its radius is the placement tolerance."""
    return f"""
    <body name="target{index}" pos="{0.1 * index:.3f} -0.2 0">
      <geom name="target{index}" type="cylinder" size="{TARGET_RADIUS} 0.0005" pos="0 0 0.0006"
            contype="0" conaffinity="0" rgba="{_fmt(RGBA_TARGET)}"/>
    </body>"""


def gripper_xml() -> str:
    """A floating two-finger gripper welded to a mocap body; fingers slide along its local x."""
    finger_geom = f'type="box" size="{_fmt(FINGER_HALF)}" class="finger"'
    return f"""
    <body name="ee_target" mocap="true" pos="{_fmt(GRIPPER_HOME)}"/>
    <body name="gripper" pos="{_fmt(GRIPPER_HOME)}" gravcomp="1">
      <freejoint name="gripper"/>
      <geom name="palm" type="box" size="0.055 0.016 0.01" pos="0 0 0.045" mass="1.0"
            rgba="{_fmt(RGBA_GRIPPER)}"/>
      <geom name="wrist" type="cylinder" size="0.016 0.03" pos="0 0 0.085" mass="0.2"
            rgba="{_fmt(RGBA_GRIPPER)}"/>
      <camera name="wrist" pos="0 -0.05 0.06" xyaxes="1 0 0 0 0.16 0.05" fovy="80"/>
      <body name="finger_left" gravcomp="1">
        <joint name="finger_left" type="slide" axis="-1 0 0" range="0 {FINGER_MAX_OPENING}" damping="20"/>
        <geom name="finger_left" pos="{-FINGER_HALF[0]} 0 {FINGER_CENTER_Z}" {finger_geom}/>
      </body>
      <body name="finger_right" gravcomp="1">
        <joint name="finger_right" type="slide" axis="1 0 0" range="0 {FINGER_MAX_OPENING}" damping="20"/>
        <geom name="finger_right" pos="{FINGER_HALF[0]} 0 {FINGER_CENTER_Z}" {finger_geom}/>
      </body>
    </body>"""


def scene_xml(spec: SceneSpec) -> str:
    """The complete MJCF of a scene with the given objects."""
    size = spec.image_size
    bodies = "".join(
        [gripper_xml()]
        + [cube_xml(i) for i in range(spec.cubes)]
        + [cup_xml(i) for i in range(spec.cups)]
        + [button_xml(i) for i in range(spec.buttons)]
        + [target_xml(i) for i in range(spec.targets)]
    )
    materials = "".join(
        f'\n    <material name="cube{i}" rgba="{_fmt(COLORS["red"])}" specular="0.2"/>'
        for i in range(spec.cubes)
    )
    return f"""
<mujoco model="t2mem_tasks">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <global offwidth="{size}" offheight="{size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
    <rgba haze="0.15 0.2 0.25 1"/>
  </visual>
  <default>
    <geom contype="3" conaffinity="3"/>
    <default class="cup">
      <geom rgba="{_fmt(RGBA_CUP)}" density="400" friction="1 0.01 0.001" contype="2" conaffinity="2"/>
    </default>
    <default class="cup_foot">
      <geom type="sphere" size="{CUP_FOOT_RADIUS}" mass="0.001" contype="1" conaffinity="1" group="3"/>
    </default>
    <default class="finger">
      <geom rgba="{_fmt(RGBA_FINGER)}" mass="0.05" friction="1.5 0.02 0.002" condim="4"/>
    </default>
  </default>
  <asset>{materials}
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0.3 -0.6 1.5" dir="-0.2 0.4 -1" diffuse="0.5 0.5 0.5"
           castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.35 0.37 0.4 1" contype="0"
          conaffinity="0"/>
    <geom name="table" type="plane" size="{TABLE_HALF_XY[0]} {TABLE_HALF_XY[1]} 0.1"
          rgba="{_fmt(RGBA_TABLE)}" friction="0.8 0.01 0.001" contype="1" conaffinity="1"/>
    <geom name="table_body" type="box" size="{TABLE_HALF_XY[0]} {TABLE_HALF_XY[1]} 0.02" pos="0 0 -0.0205"
          rgba="{_fmt(RGBA_TABLE)}" contype="0" conaffinity="0"/>
    <camera name="front" pos="0 -0.42 0.38" xyaxes="1 0 0 0 0.66 0.75" fovy="44"/>{bodies}
  </worldbody>
  <equality>
    <weld name="ee_weld" body1="ee_target" body2="gripper" solref="0.01 1"/>
  </equality>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="400" ctrlrange="0 {FINGER_MAX_OPENING}"
              forcerange="-20 20"/>
    <position name="finger_right" joint="finger_right" kp="400" ctrlrange="0 {FINGER_MAX_OPENING}"
              forcerange="-20 20"/>
  </actuator>
</mujoco>
"""
