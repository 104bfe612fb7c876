"""Picks a headless OpenGL backend for MuJoCo before it is imported: EGL, else OSMesa."""

from __future__ import annotations

import ctypes.util
import os
import sys


def select_headless_backend() -> str | None:
    """Sets ``MUJOCO_GL`` (unless already set) to ``egl`` or, without libEGL, ``osmesa``.

    MuJoCo reads the variable when it is first imported, so this only has an effect before
    that. Returns the backend in effect, or None when none was chosen.
    """
    if "MUJOCO_GL" in os.environ or "mujoco" in sys.modules:
        return os.environ.get("MUJOCO_GL")
    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(library):
            os.environ["MUJOCO_GL"] = backend
            return backend
    return None
