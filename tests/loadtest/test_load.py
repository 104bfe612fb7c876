"""``loadtest/load.py``: a quick sweep against a local tiny server, and the loopback guard."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import pytest

from t2mem_loadtest import load
from t2mem_protos.messages import TIMING_FIELDS

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("transport", "control"),
    [("grpc", ["--control-hz", "50", "--replan-lead", "auto"]), ("http", [])],
)
def test_quick_sweep_against_a_local_server(tmp_path, capsys, transport, control):
    out = tmp_path / "load"
    argv = [
        *control,
        "--quick",
        "--transport",
        transport,
        "--timeout-s",
        "60",
        "--server-args",
        "--threads 1",
        "--out",
        str(out),
        "--no-progress",
    ]
    assert load.main(argv) == 0
    printed = capsys.readouterr().out
    assert "| concurrency | calls/s |" in printed and "Server split of an Act" in printed
    assert ("on a 50 Hz clock" if control else "back to back (no clock") in printed

    with open(out / "load.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(load.CSV_COLUMNS)
    assert {int(r["concurrency"]) for r in rows} == {1, 2}
    for level in (1, 2):
        methods = {r["method"] for r in rows if int(r["concurrency"]) == level}
        assert {"Reset", "Observe", "Act"} <= methods, level
    for r in rows:
        for key in ("calls_per_s", "p50_ms", "p90_ms", "p95_ms", "p99_ms", "mean_ms", "server_total_ms"):
            assert math.isfinite(float(r[key])) and float(r[key]) > 0, (r["method"], key)
        assert float(r["p50_ms"]) <= float(r["p90_ms"]) <= float(r["p95_ms"]) <= float(r["p99_ms"])
        assert int(r["level_errors"]) == 0

    data = json.loads((out / "load.json").read_text())
    assert data["server"]["model"] == "tiny" and data["server"]["transport"] == transport
    assert [lv["concurrency"] for lv in data["levels"]] == [1, 2]
    for lv in data["levels"]:
        assert lv["errors"] == {}
        # --quick runs each level until its window holds a whole episode, so every call type is in it.
        assert lv["whole_episodes"] >= 1 and {"Reset", "Observe", "Act", "End"} <= set(lv["methods"])
        ticks = lv["ticks"]
        assert (
            ticks["ticks"] > 0 and ticks["act_ms"]["p50"] <= ticks["act_ms"]["p99"] <= ticks["act_ms"]["max"]
        )
        assert ticks["control_hz"] == (50.0 if control else 0.0) and 0 <= ticks["late"] <= ticks["ticks"]
        if not control:
            assert ticks["late"] == 0  # no clock, no deadlines
        assert lv["calls_per_s"] > 0 and lv["control_steps_per_s"] > 0 and lv["episodes"] >= 1
        act = lv["methods"]["Act"]
        assert set(act["server_ms"]) == set(TIMING_FIELDS)
        assert act["server_ms"]["total_ms"] > 0 and act["server_ms"]["denoise_ms"] > 0
        # Per episode of 40 steps (horizons 64 / 32 / 16): Acts at 0 and 32, Observes at 16 and the
        # demonstration prefix's frames 8 and 24.
        assert lv["methods"]["Observe"]["calls"] >= lv["methods"]["Act"]["calls"] - lv["concurrency"]
    assert data["load_average"]["before"] is not None

    image = matplotlib.image.imread(out / "load.png")
    assert image.ndim == 3 and image.shape[1] > 400


def test_script_entry_point():
    proc = subprocess.run(
        [sys.executable, "loadtest/load.py", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and "--concurrency" in proc.stdout


@pytest.mark.parametrize("address", ["10.1.2.3:50051", "http://example.com:8000", "192.168.0.2:1"])
def test_refuses_non_loopback_servers(address, capsys):
    with pytest.raises(SystemExit) as exc:
        load.main(["--server", address])
    assert exc.value.code == 2
    assert "not a loopback address" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("address", "loopback"),
    [
        ("127.0.0.1:50051", True),
        ("127.8.0.1:1", True),
        ("localhost:8000", True),
        ("[::1]:50051", True),
        ("http://127.0.0.1:8000", True),
        ("https://[::1]:443", True),
        ("0.0.0.0:50051", False),
        ("10.0.0.1:1", False),
        ("myhost:1", False),
    ],
)
def test_loopback_addresses(address, loopback):
    assert load.is_loopback(load.address_host(address)) is loopback
