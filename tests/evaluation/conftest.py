"""Fixtures of the evaluation tests: a random ``tiny`` checkpoint and a live ``t2mem-serve`` on it."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

from t2mem_client.local_server import LocalServer  # noqa: E402


@pytest.fixture(scope="session")
def random_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ckpt") / "tiny"
    cmd = [sys.executable, "-m", "t2mem.checkpoint", "--config", "tiny", "--seed", "0", "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True)
    return out


@pytest.fixture(scope="session")
def server(random_ckpt: Path) -> Iterator[LocalServer]:
    s = LocalServer.start(random_ckpt, ["--threads", "1"])
    try:
        yield s
    finally:
        assert s.stop() == 0, "\n".join(s.output)
