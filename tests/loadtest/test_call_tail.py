"""``python -m t2mem_loadtest.call_tail``: the per-call split of round trips, from made-up calls
(which were first after the release, which shared a batch) and from a live ``t2mem-serve``."""

from __future__ import annotations

import pytest

from t2mem_loadtest import call_tail
from t2mem_loadtest.call_tail import Call, batches, report


def _call(block, robot, index, rtt, queue=1.0, compute=90.0):
    return Call(block, robot, index, rtt, queue, compute, queue + compute)


def test_the_report_names_the_first_calls_among_the_slowest_and_groups_batches():
    calls = [
        _call(1, r, i, 100.0 + (60.0 if i == 0 else 0.0), compute=90.0 + i)
        for r in range(4)
        for i in range(25)
    ]
    lines = report(calls, ["t2mem-serve: ... Act batches of 3-4 rows: 2 torch threads (...)", "other"])
    assert lines[0].startswith("100 timed calls: round trip p50 100.0 ms, p99 160.0 ms")
    (slowest,) = [line for line in lines if line.startswith("the slowest")]
    assert slowest.startswith(
        "the slowest 2 (2%): 2 were a robot's first call after the release; indices [0, 0]"
    )
    assert "batches of 4 rows: 25, compute median 102.0 ms (min 90.0, max 114.0)" in lines
    assert "batch sizes (rows: batches): {4: 25}" in lines
    assert lines[-1].endswith("2 torch threads (...)") and "other" not in lines
    assert sorted(batches(calls))[:2] == [(4, 90.0), (4, 91.0)]
    assert report([], []) == ["no timed calls"]


def test_a_live_server_splits_every_round_trip():
    from t2mem_client.local_server import LocalServer

    with LocalServer.start(call_tail.DEFAULT_CKPT, list(call_tail.SERVER_FLAGS), timeout_s=300.0) as server:
        calls = call_tail.run_blocks(server.grpc_address, 2, 3, 1, call_tail.DEFAULT_CKPT)
    assert len(calls) == 6 and {c.block for c in calls} == {1}
    assert sorted((c.robot, c.index) for c in calls) == [(r, i) for r in range(2) for i in range(3)]
    for c in calls:
        assert c.rtt_ms >= c.total_ms > 0 and c.compute_ms > 0 and c.queue_ms >= 0, c
    assert sum(rows for rows, _ in batches(calls)) == 6


def test_arguments_and_server_flags_are_parsed():
    args, extra = call_tail.parse_args(["--robots", "4", "--", "--act-threads", "1"])
    assert (args.robots, args.calls, args.blocks, extra) == (4, 36, 4, ["--act-threads", "1"])
    with pytest.raises(SystemExit):
        call_tail.parse_args(["--calls", "0"])
