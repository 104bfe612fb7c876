"""``t2mem-serve --ckpt BAD`` exits 2 with one line naming the file, the field, what was expected
and what was found (no traceback), before it listens on anything. The cases a loader refuses are
swept in ``t2mem/checkpoint_check_test.py``; these run the real command on three of them."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from t2mem_server.cli import DEFAULT_CKPT


def _config(doc: dict) -> None:
    doc["config"]["vision"]["patch_size"] = 0


def _norm(doc: dict) -> None:
    for part in ("state", "actions"):
        doc[part] = {k: [math.nan] * len(v) for k, v in doc[part].items()}


@pytest.mark.slow
@pytest.mark.parametrize(
    ("file", "damage", "message"),
    [
        (
            "config.json",
            _config,
            "config.json: config.vision.patch_size: expected an integer in [1, 2048], got 0",
        ),
        ("norm_stats.json", _norm, "norm_stats.json: norm stats: expected fields matching the config, got "),
        ("model.safetensors", None, "model.safetensors: header length: expected 2 to "),
    ],
    ids=["patch-size-0", "nan-norm-stats", "garbage-weights"],
)
def test_serve_exits_2_naming_the_problem(tmp_path: Path, file: str, damage, message: str):
    bad = tmp_path / "bad"
    shutil.copytree(DEFAULT_CKPT, bad)
    if damage is None:
        (bad / file).write_bytes(b"\xff" * 64)
    else:
        doc = json.loads((bad / file).read_text())
        damage(doc)
        (bad / file).write_text(json.dumps(doc))
    run = subprocess.run(
        [sys.executable, "-m", "t2mem_server.cli", "--ckpt", str(bad), "--threads", "1",
         "--grpc-port", "0", "--http-port", "0"],
        capture_output=True, text=True, timeout=180, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert run.returncode == 2, run.stderr[-3000:]
    assert f"t2mem-serve: {bad / message}" in run.stderr, run.stderr[-3000:]
    assert "Traceback" not in run.stderr and "t2mem-serve: model" not in run.stdout + run.stderr
