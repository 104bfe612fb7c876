"""Tables, figures and the adaptive-writing diagnostic."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from t2mem.testing import tiny_policy, torch_threads
from t2mem_client.tasks import make
from t2mem_evaluation import report
from t2mem_evaluation.conditions import Outcome
from t2mem_evaluation.retention import retention


def outcome(cond: str, seed: int, k: int, success: bool, reason: str = "") -> Outcome:
    return Outcome(
        cond, seed, k, success, not success, reason or ("ok" if success else "lifted wrong cup (red)"), 30
    )


def test_summary_pools_seeds_and_counts_outcome_kinds(tmp_path: Path):
    rows = [outcome("normal", s, k, s % 2 == 0) for s in range(4) for k in range(2)]
    rows += [outcome("no_writes", s, 0, False, "step limit reached") for s in range(4)]
    summary = report.summarize(rows)
    assert list(summary) == ["normal", "no_writes"]
    n = summary["normal"]
    assert (n["successes"], n["episodes"], n["per_seed"]) == (4, 8, [0.5, 0.5])
    assert n["outcomes"] == {"success": 4, "wrong cup": 4}
    lo, hi = n["ci95"]
    assert lo < 0.5 < hi
    assert summary["no_writes"]["outcomes"] == {"step limit": 4}
    md = report.markdown(
        summary,
        None,
        {
            "task": "T",
            "difficulty": "easy",
            "ckpt": "c",
            "episodes": 4,
            "seeds": [0, 3],
            "sample_seeds": 2,
            "transport": "grpc",
            "write_stride": 16,
        },
    )
    assert "| normal (demo memory) | 4/8 | 50.0% |" in md
    report.figure(summary, None, tmp_path / "f.png", "t")
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_figure_of_conditions_that_never_or_always_succeed(tmp_path: Path):
    """0/450 and 450/450: the interval's end equals the rate up to rounding (it once came out
    below it, and matplotlib refused the negative error bar after the whole evaluation ran)."""
    rows = [outcome("normal", s, k, False, "step limit reached") for s in range(150) for k in range(3)]
    rows += [outcome("no_writes", s, k, True) for s in range(150) for k in range(3)]
    summary = report.summarize(rows)
    assert summary["normal"]["rate"] == 0.0 and summary["no_writes"]["rate"] == 1.0
    report.figure(summary, None, tmp_path / "f.png", "t")
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_wilson_interval():
    assert report.wilson(0, 10)[0] == 0.0 and report.wilson(10, 10)[1] == 1.0
    lo, hi = report.wilson(35, 50)
    assert lo == pytest.approx(0.5617, abs=1e-3) and hi == pytest.approx(0.8092, abs=1e-3)


def test_retention_starts_from_one_state_and_only_beta_differs():
    with torch_threads(1):
        policy = tiny_policy(0)
        env = make("VideoUnmask", image_size=64)
        try:
            r = retention(policy, env, [100_000], every=5, max_writes=10)
        finally:
            env.close()
    assert r.writes == [0, 5, 10] and r.offsets == [0, 20, 40]
    assert r.adaptive.shape == r.beta_one.shape == (1, 3)
    assert r.adaptive[0, 0] == r.beta_one[0, 0]  # the common state
    assert not np.allclose(r.adaptive[0, 1:], r.beta_one[0, 1:])  # beta matters
    doc = r.to_dict()
    json.dumps(doc)
    assert doc["episodes"] == 1 and len(doc["adaptive_wins"]) == 3


def _metrics_rows(updates: int, layers: int = 2) -> list[dict]:
    """``metrics.jsonl`` rows as the trainer writes them: loss and gates on every row, the probe
    and the write's beta and eta where they were logged."""
    rows = []
    for u in range(1, updates + 1):
        phase = "stage1" if u <= 2 else "memory"
        row = {"update": u, "phase": phase, "loss": 1.0 / u, "gate": [0.01] * layers}
        if u > 2:
            row |= {"beta": [0.5] * layers, "eta": [4.0] * layers}
        if u % 2 == 0:
            row |= {"probe_memory": 0.1, "probe_no_writes": 0.3, "probe_view": 0.2}
        rows.append(row)
    return rows


def test_training_curves_say_when_no_success_was_evaluated():
    fig = report.training_curves(_metrics_rows(4), [])
    panel = fig.axes[2]  # the success panel (top right)
    assert panel.get_title() == "success during training"
    assert [t.get_text() for t in panel.texts] == [report.NO_SUCCESS_NOTE] and not panel.lines

    srows = [
        {"update": 2, "normal": 0.5, "no_writes": 0.25},
        {"update": 4, "normal": 0.75, "no_writes": 0.25},
    ]
    fig = report.training_curves(_metrics_rows(4), srows)
    panel = fig.axes[2]
    assert not panel.texts
    curves = [line for line in panel.lines if line.get_label() in report.LABELS.values()]
    assert [list(c.get_ydata()) for c in curves] == [[50.0, 75.0], [25.0, 25.0]]


def test_report_cli_draws_a_runs_training_figure_and_names_a_wrong_run(tmp_path: Path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in _metrics_rows(6)))
    assert report.main(["--run", str(run)]) == 0
    assert (run / "training.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit) as err:
        report.main(["--run", str(tmp_path / "missing")])
    assert err.value.code == 2
    assert "--run: expected a t2mem-train output directory with metrics.jsonl" in capsys.readouterr().err
