"""``t2mem-train`` under torchrun: 2 CPU processes (gloo) compute the single-process run.

Every update's global batch, noise and flow times are drawn the same way whatever the world
size, each rank takes half of the rows, and DistributedDataParallel averages the gradients:
the two-process run must match the single-process one up to float summation order.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from safetensors.torch import load_file

RECIPE = ["--recipe", "test", "--set", "stage1_batch=4", "--set", "demo_offset=2"]


def train(data: Path | list[str], out: Path, procs: int) -> list[dict]:
    sources = [str(data)] if isinstance(data, Path) else data
    cli = ["-m", "t2mem.train.cli", "--config", "tiny", "--out", str(out)]
    cli += [arg for source in sources for arg in ("--data", source)]
    cli += [*RECIPE, "--threads", "1", "--no-progress", "--log-every", "1"]
    if procs > 1:
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            f"--nproc_per_node={procs}",
            *cli,
        ]
    else:
        cmd = [sys.executable, *cli]
    env = {
        k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_PORT")
    }
    run = subprocess.run(
        cmd, capture_output=True, text=True, timeout=240, env={**env, "OMP_NUM_THREADS": "1"}
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_two_gloo_processes_match_one(synthetic_data: Path, tmp_path: Path):
    compare(synthetic_data, tmp_path)


def test_two_gloo_processes_match_one_on_two_datasets(
    synthetic_data: Path, synthetic_button_data: Path, tmp_path: Path
):
    """The rows' datasets are drawn for the global batch too (``t2mem.train.mixture``)."""
    compare([f"{synthetic_data}:1", f"{synthetic_button_data}:1"], tmp_path)


def compare(data: Path | list[str], tmp_path: Path) -> None:
    single = train(data, tmp_path / "one", 1)
    double = train(data, tmp_path / "two", 2)
    assert [r["phase"] for r in double] == ["stage1", "stage1", "memory", "policy"]
    for a, b in zip(single, double):
        assert abs(a["loss"] - b["loss"]) <= 1e-5 * max(1.0, abs(a["loss"])), (
            a["update"],
            a["loss"],
            b["loss"],
        )
    w1 = load_file(str(tmp_path / "one" / "model.safetensors"))
    w2 = load_file(str(tmp_path / "two" / "model.safetensors"))
    worst = max(float((w1[k] - w2[k]).abs().max()) for k in w1)
    assert worst < 1e-4, f"largest parameter difference {worst}"
