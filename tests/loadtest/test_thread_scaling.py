"""``python -m t2mem_loadtest.thread_scaling`` on the bundled checkpoint, at a small size: rounds
cycle through the eager and traced loops on 1 and 2 threads, the summary's ratios are of their
medians, and the arguments are checked."""

from __future__ import annotations

import pytest
import torch

from t2mem_loadtest import thread_scaling


def test_rounds_cycle_the_loops_and_threads_and_leave_the_process_as_it_was():
    before = torch.get_num_threads()
    rounds = thread_scaling.measure(thread_scaling.DEFAULT_CKPT, rows=2, rounds=5, iters=1)
    assert [(r["loop"], r["threads"]) for r in rounds] == [
        ("eager", 1),
        ("eager", 2),
        ("traced", 1),
        ("traced", 2),
        ("eager", 1),
    ]
    assert all(r["act_ms"] > 0 and r["matmul_ms"] > 0 for r in rounds)
    assert torch.get_num_threads() == before
    s = thread_scaling.summary(rounds)
    assert s["act_ms_eager_2"] == rounds[1]["act_ms"] and s["act_ms_traced_2"] == rounds[3]["act_ms"]
    assert s["act_ms_eager_1"] == pytest.approx((rounds[0]["act_ms"] + rounds[4]["act_ms"]) / 2)
    assert s["act_ratio_eager"] == pytest.approx(s["act_ms_eager_2"] / s["act_ms_eager_1"])
    assert s["act_ratio_traced"] == pytest.approx(s["act_ms_traced_2"] / s["act_ms_traced_1"])
    assert s["traced_over_eager_2"] == pytest.approx(s["act_ms_traced_2"] / s["act_ms_eager_2"])
    assert s["matmul_ratio"] == pytest.approx(s["matmul_ms_2"] / s["matmul_ms_1"])


def test_a_configuration_without_rounds_is_left_out_of_the_summary():
    rounds = [
        {"loop": "eager", "threads": 1, "act_ms": 10.0, "matmul_ms": 1.0},
        {"loop": "eager", "threads": 2, "act_ms": 6.0, "matmul_ms": 0.6},
    ]
    s = thread_scaling.summary(rounds)
    assert s["act_ratio_eager"] == pytest.approx(0.6)
    assert "act_ms_traced_1" not in s and "traced_over_eager_2" not in s


def test_main_prints_every_round_and_the_ratios(capsys):
    assert thread_scaling.main(["--rows", "2", "--rounds", "4", "--iters", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("CPU: ") and "round 1: eager loop, 1 thread(s)" in out
    assert "round 4: traced loop, 2 thread(s)" in out
    assert "traced loop: Act" in out and "on 2 threads traced / eager: " in out


@pytest.mark.parametrize("argv", [["--rows", "0"], ["--rounds", "3"], ["--iters", "0"]])
def test_bad_arguments_are_refused(argv):
    with pytest.raises(SystemExit):
        thread_scaling.parse_args(argv)
