"""Memory-dependent manipulation tasks (RoboMME-style) simulated in MuJoCo.

Six tasks — VideoUnmask, ButtonUnmask, SwingXtimes, StopCube, PickHighlight, MoveCube — on a
table with a floating two-finger gripper, each at difficulty easy / medium / hard and each with
a scripted expert that reads privileged simulator state. See ``client/tasks/README.md`` for
layouts, prompts, predicates and step limits.

    env = make("VideoUnmask", image_size=224, render=True)
    obs, info = env.reset(seed=0, difficulty="easy")      # info["demo"]: video prefix frames
    expert = make_expert(env)
    obs, reward, terminated, truncated, info = env.step(expert.act(obs, info))

Action: float32[5] = absolute TCP x, y, z (m, world frame; the table surface is z = 0), yaw
(rad) and gripper (-1 closed ... +1 open), clipped to ``ACTION_LOW``/``ACTION_HIGH``; the TCP
moves towards the commanded pose at most 5 cm (and 0.25 rad) per 20 Hz control step.
Observation: ``{"images": {"front", "wrist": uint8[S,S,3]} (empty with render=False),
"state": float32[5] (TCP xyz, yaw, finger opening in m), "prompt": str}``.

Only numpy, mujoco, pillow and the standard library are used (never torch).
"""

from __future__ import annotations

from collections.abc import Callable

from t2mem_client.tasks.gl_backend import select_headless_backend

select_headless_backend()

# The task modules import mujoco, which reads MUJOCO_GL on import: they come after the backend choice.
from t2mem_client.tasks.button_unmask import ButtonUnmask, ButtonUnmaskExpert  # noqa: E402
from t2mem_client.tasks.env import (  # noqa: E402
    ACTION_FIELDS,
    ACTION_HIGH,
    ACTION_LOW,
    CAMERAS,
    DIFFICULTIES,
    MemoryTaskEnv,
    Observation,
)
from t2mem_client.tasks.expert import ScriptedExpert  # noqa: E402
from t2mem_client.tasks.move_cube import MoveCube, MoveCubeExpert  # noqa: E402
from t2mem_client.tasks.pick_highlight import PickHighlight, PickHighlightExpert  # noqa: E402
from t2mem_client.tasks.stop_cube import StopCube, StopCubeExpert  # noqa: E402
from t2mem_client.tasks.swing_xtimes import SwingXtimes, SwingXtimesExpert  # noqa: E402
from t2mem_client.tasks.video_unmask import VideoUnmask, VideoUnmaskExpert  # noqa: E402

TASKS: dict[str, type[MemoryTaskEnv]] = {
    task.name: task for task in (VideoUnmask, ButtonUnmask, SwingXtimes, StopCube, PickHighlight, MoveCube)
}
EXPERTS: dict[str, Callable[..., ScriptedExpert]] = {
    "VideoUnmask": VideoUnmaskExpert,
    "ButtonUnmask": ButtonUnmaskExpert,
    "SwingXtimes": SwingXtimesExpert,
    "StopCube": StopCubeExpert,
    "PickHighlight": PickHighlightExpert,
    "MoveCube": MoveCubeExpert,
}


def make(name: str, image_size: int = 224, render: bool = True) -> MemoryTaskEnv:
    """A fresh environment of the task called ``name`` (one of ``TASKS``)."""
    if name not in TASKS:
        raise ValueError(f"name: expected one of {sorted(TASKS)}, got {name!r}")
    return TASKS[name](image_size=image_size, render=render)


def make_expert(env: MemoryTaskEnv, **overrides: object) -> ScriptedExpert:
    """The scripted expert of ``env``'s task; ``overrides`` script deliberate mistakes (see README)."""
    return EXPERTS[env.name](env, **overrides)


__all__ = [
    "ACTION_FIELDS",
    "ACTION_HIGH",
    "ACTION_LOW",
    "CAMERAS",
    "DIFFICULTIES",
    "EXPERTS",
    "TASKS",
    "MemoryTaskEnv",
    "Observation",
    "ScriptedExpert",
    "make",
    "make_expert",
]
