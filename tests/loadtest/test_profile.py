"""``python loadtest/profile.py`` end to end in its quick mode at tiny scale, and its figures' definitions."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import pytest

from t2mem_loadtest.latency import Timed, ratios, results

ROOT = Path(__file__).resolve().parents[2]


def _positive(value: object) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def test_quick_profile_writes_table_json_and_figure(tmp_path):
    out = tmp_path / "profile"
    proc = subprocess.run(
        [
            sys.executable,
            "loadtest/profile.py",
            "--scale",
            "tiny",
            "--quick",
            "--out",
            str(out),
            "--no-progress",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    text = (out / "profile.md").read_text()
    assert text in proc.stdout
    for row in ("| T²Mem |", "| FrameSamp+Modul |", "| MemER |", "| vs MemER |", "reference scale, BF16"):
        assert row in text

    data = json.loads((out / "profile.json").read_text())
    assert data["scale"] == "tiny" and data["quick"] is True
    assert data["protocol"]["memer_low"] == [1, 3]
    assert len(data["environment"]["load_before"]) == 3
    for name in ("t2mem", "framesamp_modul", "memer"):
        entry = data["measured"][name]
        assert set(entry["definition"]) == {"memory_only", "end_to_end"}
        for kind in ("memory_only", "end_to_end"):
            # FrameSamp+Modul's memory-only figure is a difference of two noisy timings: it may
            # come out negative on a loaded machine, so it is only required to be finite
            check = _finite if (name, kind) == ("framesamp_modul", "memory_only") else _positive
            for key in ("median_ms", "p10_ms", "p90_ms", "q1_ms", "q3_ms"):
                assert check(entry[kind][key]), (name, kind, key)
            assert entry[kind]["p10_ms"] <= entry[kind]["median_ms"] <= entry[kind]["p90_ms"]
    assert set(data["measured"]["t2mem"]["stages"]) == {"prefix", "interface", "denoise", "write"}
    assert (
        data["measured"]["memer"]["end_to_end"]["n"] == 9
    )  # every pair of 3 high-level and 3 low-level calls
    assert all(_positive(v) for v in data["ratios"]["end_to_end"].values())
    assert all(_finite(v) for v in data["ratios"]["memory_only"].values())
    assert _positive(data["ratios"]["memory_only"]["memer"])
    for kind in ("memory_only", "end_to_end"):
        for scale in ("reference", "tiny"):
            for name in ("t2mem", "framesamp_modul", "memer"):
                assert all(_positive(v) for v in data["analytic"][scale][name][kind].values())
    assert data["analytic"]["reference"]["framesamp_modul"]["phases"][-1]["name"] == "modulation"

    image = matplotlib.image.imread(out / "profile.png")
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 400


def _task(name: str, wall: list[float], stages: list[dict[str, float]] | None = None) -> Timed:
    return Timed(name, 0, len(wall), lambda: None, wall, stages or [])


def test_memory_only_definitions():
    stages = [{"prefix": 5.0, "interface": 2.0, "denoise": 20.0, "write": 1.0}] * 3
    tasks = {
        "t2mem": _task("t2mem", [30.0, 31.0, 29.0], stages),
        "framesamp": _task("framesamp", [40.0, 50.0, 45.0]),
        "backbone": _task("backbone", [30.0, 35.0, 36.0]),
        "memer_high": _task("memer_high", [300.0, 310.0]),
        "memer_low": _task("memer_low", [30.0, 40.0, 50.0]),
    }
    m = results(tasks)
    assert m["t2mem"]["memory_only"]["median_ms"] == 3.0  # interface + write
    assert m["t2mem"]["end_to_end"]["median_ms"] == 30.0
    assert m["framesamp_modul"]["memory_only"]["median_ms"] == 10.0  # paired: 10, 15, 9
    assert m["memer"]["memory_only"]["median_ms"] == 305.0
    assert m["memer"]["end_to_end"]["n"] == 6
    assert m["memer"]["end_to_end"]["median_ms"] == pytest.approx(345.0)  # 305 + 40
    r = ratios(m)
    assert r["memory_only"]["framesamp_modul"] == pytest.approx(10.0 / 3.0)
    assert r["end_to_end"]["memer"] == pytest.approx(345.0 / 30.0)
