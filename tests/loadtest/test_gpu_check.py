"""``loadtest/gpu_check.py``'s options: every output under ``--out``, the device each step is
given, the whole run's ``--budget-s`` (steps cut to what is left, then skipped, summary.md kept
current) and the refusals. No step runs here: a spent budget skips them all."""

from __future__ import annotations

import argparse
import json
import sys
import time

import pytest

from t2mem_loadtest import gpu_check


def args_for(tmp_path, *, smoke=True, device="cpu", only=gpu_check.STEPS) -> argparse.Namespace:
    return argparse.Namespace(
        out=tmp_path / "res", smoke=smoke, device=device, only=list(only), ckpt_root=tmp_path / "ckpt"
    )


def test_every_step_writes_under_out_and_runs_on_the_device(tmp_path):
    args = args_for(tmp_path)
    steps = gpu_check.steps(args)
    assert [s.name for s in steps] == [
        "graphs",
        "pytest",
        "profile",
        "checkpoint",
        "bench_server",
        "load",
        "load",
    ]
    by_name = {s.name: s.command for s in steps}
    graphs = by_name["graphs"]
    assert graphs[graphs.index("--out") + 1] == str(args.out)
    profile = by_name["profile"]
    assert profile[profile.index("--out") + 1] == str(args.out / "profile")
    loads = [s.command for s in steps if s.name == "load"]
    assert [c[c.index("--out") + 1] for c in loads] == [
        str(args.out / "load-batch16"),
        str(args.out / "load-batch1"),
    ]
    for step in steps:
        if "--device" in step.command:
            assert step.command[step.command.index("--device") + 1] == "cpu"
    assert all(s.output is None or "/" not in s.output for s in steps)  # files directly in --out


def test_the_device_pytest_step_holds_the_graph_and_the_tier_move_tests(tmp_path):
    (pytest_step,) = gpu_check.steps(args_for(tmp_path, only=["pytest"]))
    assert "t2mem/graphs_test.py" in pytest_step.command
    assert "tests/sessions/test_transfer.py::test_cuda_move_overlaps_compute" in pytest_step.command


def test_a_smoke_on_cuda_runs_tiny_scale_in_bf16(tmp_path):
    steps = {s.name: s.command for s in gpu_check.steps(args_for(tmp_path, device="cuda"))}
    checkpoint = steps["checkpoint"]
    assert checkpoint[checkpoint.index("--scale") + 1] == "tiny"
    assert checkpoint[checkpoint.index("--device") + 1] == "cuda"
    assert checkpoint[checkpoint.index("--dtype") + 1] == "bfloat16"


def test_step_timeout_is_cut_to_what_is_left_then_skipped():
    assert gpu_check.step_timeout(300.0, None, 5.0) == 300.0
    assert gpu_check.step_timeout(300.0, 1000.0, 100.0) == 300.0
    assert gpu_check.step_timeout(300.0, 1000.0, 900.0) == 100.0
    assert gpu_check.step_timeout(300.0, 1000.0, 1000.0 - gpu_check.MIN_STEP_S + 1) is None


def test_a_spent_budget_skips_every_step_and_still_writes_the_summary_in_out(tmp_path, capsys):
    out = tmp_path / "tables"
    code = gpu_check.main(["--smoke", "--device", "cpu", "--budget-s", "0", "--out", str(out)])
    assert code == 1
    steps = json.loads((out / "steps.json").read_text())
    assert [s["status"] for s in steps] == ["skipped (--budget-s spent)"] * 7
    summary = (out / "summary.md").read_text()
    assert "| graphs | skipped (--budget-s spent) | 0 |" in summary
    assert "--smoke --device cpu" in summary
    assert "failed: graphs, pytest" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--device", "cpu"], "--device cpu: the full run measures reference scale on a GPU"),
        (["--smoke", "--budget-s", "-1"], "--budget-s: expected seconds >= 0, got -1"),
        (["--smoke", "--only", "graphs,nope"], "--only: unknown steps ['nope']"),
    ],
)
def test_bad_options_are_refused(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as err:
        gpu_check.main([*argv, "--out", str(tmp_path / "never")])
    assert err.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


def test_a_step_stopped_at_its_limit_takes_the_processes_it_started_along(tmp_path):
    """A step's servers would hold the device's memory through the next steps: the whole process
    group goes, not only the step's own process."""
    pid_file = tmp_path / "child.pid"
    script = (
        "import subprocess, sys, time; "
        "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)']); "
        f"open({str(pid_file)!r}, 'w').write(str(p.pid)); print('started', flush=True); time.sleep(120)"
    )
    step = gpu_check.Step("server", [sys.executable, "-c", script], timeout_s=3.0)
    result = gpu_check.run_step(step, tmp_path)
    assert result["status"] == "timed out after 3 s"
    assert "started" in result["stdout"]
    child = int(pid_file.read_text())
    deadline = time.monotonic() + 10
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(child)
