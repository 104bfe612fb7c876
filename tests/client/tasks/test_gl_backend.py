"""Headless backend choice: keep an explicit MUJOCO_GL, else EGL, else OSMesa."""

from __future__ import annotations

import ctypes.util
import os
import sys

import pytest

from t2mem_client.tasks.gl_backend import select_headless_backend


@pytest.fixture
def fresh_process(monkeypatch):
    """As if mujoco had not been imported yet and MUJOCO_GL were unset."""
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    return monkeypatch


def libraries(*available):
    return lambda name: f"lib{name}.so" if name in available else None


def test_an_explicit_choice_is_kept(fresh_process):
    fresh_process.setenv("MUJOCO_GL", "osmesa")
    fresh_process.setattr(ctypes.util, "find_library", libraries("EGL"))
    assert select_headless_backend() == "osmesa"


@pytest.mark.parametrize(
    ("available", "expected"), [(("EGL", "OSMesa"), "egl"), (("OSMesa",), "osmesa"), ((), None)]
)
def test_egl_is_preferred_and_osmesa_is_the_fallback(available, expected, fresh_process):
    fresh_process.setattr(ctypes.util, "find_library", libraries(*available))
    assert select_headless_backend() == expected
    assert os.environ.get("MUJOCO_GL") == expected


def test_nothing_changes_once_mujoco_is_imported(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(ctypes.util, "find_library", libraries("EGL"))
    assert "mujoco" in sys.modules
    assert select_headless_backend() is None
