"""Fixtures of the evaluation tests: a random ``tiny`` checkpoint, a live ``t2mem-serve`` on it, and
the model cards of the bundled checkpoint and of its predecessor, with their records."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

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


class ModelCard:
    """The bundled checkpoint's model card (``README.md``) and the records beside it (``eval/``)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.text = (root / "README.md").read_text()

    def record(self, *parts: str) -> Any:
        """The JSON at ``eval/<parts...>``."""
        return json.loads(self.root.joinpath("eval", *parts).read_text())

    def section(self, heading: str) -> str:
        """The text after ``heading`` up to the next ``## `` heading."""
        return self.text.split(heading)[1].split("\n## ")[0]

    @staticmethod
    def cells(text: str, label: str) -> list[str]:
        """The cells after the label of the one table row of ``text`` that starts ``| label |``."""
        (row,) = [line for line in text.splitlines() if line.startswith(f"| {label} |")]
        return [c.strip() for c in row.strip("|").split("|")][1:]


@pytest.fixture(scope="session")
def model_card() -> ModelCard:
    """``checkpoints/tiny-unmask``'s card: the predecessor of the bundled checkpoint, with the ablations."""
    return ModelCard(Path(__file__).resolve().parents[2] / "checkpoints" / "tiny-unmask")


@pytest.fixture(scope="session")
def bundled_card() -> ModelCard:
    """The card of the checkpoint ``t2mem-serve`` serves by default."""
    from t2mem_server.cli import DEFAULT_CKPT

    return ModelCard(DEFAULT_CKPT)
