"""``python -m t2mem_loadtest.thread_scaling`` on the bundled checkpoint, at a small size: rounds
alternate 1 and 2 threads, the summary's ratios are of their medians, and the arguments are checked."""

from __future__ import annotations

import pytest
import torch

from t2mem_loadtest import thread_scaling


def test_rounds_alternate_the_threads_and_leave_the_process_count_as_it_was():
    before = torch.get_num_threads()
    rounds = thread_scaling.measure(thread_scaling.DEFAULT_CKPT, rows=2, rounds=3, iters=1)
    assert [r["threads"] for r in rounds] == [1, 2, 1]
    assert all(r["act_ms"] > 0 and r["matmul_ms"] > 0 for r in rounds)
    assert torch.get_num_threads() == before
    s = thread_scaling.summary(rounds)
    assert s["act_ms_2"] == rounds[1]["act_ms"]
    assert s["act_ms_1"] == pytest.approx((rounds[0]["act_ms"] + rounds[2]["act_ms"]) / 2)
    assert s["act_ratio"] == pytest.approx(s["act_ms_2"] / s["act_ms_1"])
    assert s["matmul_ratio"] == pytest.approx(s["matmul_ms_2"] / s["matmul_ms_1"])


def test_main_prints_every_round_and_the_ratios(capsys):
    assert thread_scaling.main(["--rows", "1", "--rounds", "2", "--iters", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("CPU: ") and "round 1: 1 thread(s)" in out and "round 2: 2 thread(s)" in out
    assert "(2 / 1: " in out


@pytest.mark.parametrize("argv", [["--rows", "0"], ["--rounds", "1"], ["--iters", "0"]])
def test_bad_arguments_are_refused(argv):
    with pytest.raises(SystemExit):
        thread_scaling.parse_args(argv)
