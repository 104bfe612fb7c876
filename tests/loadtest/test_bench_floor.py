"""The bare gRPC echo floor of ``make bench-server``: a real ``grpc.aio`` echo process."""

from __future__ import annotations

import struct
import subprocess
import sys

import grpc
import pytest

from t2mem_loadtest import bench_floor


def test_echo_floor_times_round_trips_of_the_request():
    figures = bench_floor.echo_floor(b"\x01" * 200_000, reply_bytes=1_500, requests=12, warmup=2, gap_s=0.0)
    assert set(figures) == {"p50", "p99"}
    assert 0.0 < figures["p50"] <= figures["p99"] < 5_000.0


def test_http_echo_floor_times_round_trips_of_the_body():
    figures = bench_floor.http_echo_floor(
        b"\x01" * 200_000, reply_bytes=1_234, requests=8, warmup=2, gap_s=0.0
    )
    assert 0.0 < figures["p50"] <= figures["p99"] < 5_000.0  # each reply was checked for its size


def _record_replies(monkeypatch) -> list[bytes]:
    """The echo's replies as the client receives them (the real channel, its calls wrapped)."""
    replies: list[bytes] = []
    real = grpc.insecure_channel

    def spy(target, options=None):
        channel = real(target, options=options)
        method = channel.unary_unary

        def recording(name, *a, **kw):
            fn = method(name, *a, **kw)

            def call(req):
                replies.append(fn(req))
                return replies[-1]

            return call

        channel.unary_unary = recording
        return channel

    monkeypatch.setattr(bench_floor.grpc, "insecure_channel", spy)
    return replies


def test_echo_server_answers_the_fixed_reply_size(monkeypatch):
    replies = _record_replies(monkeypatch)
    bench_floor.echo_floor(b"\x02" * 1_000, reply_bytes=777, requests=3, warmup=1, gap_s=0.0)
    assert [len(r) for r in replies] == [777] * 4


def test_echo_server_that_cannot_start_is_reported(monkeypatch):
    monkeypatch.setattr(bench_floor.sys, "executable", "/bin/false")
    with pytest.raises(RuntimeError, match="echo server did not start"):
        bench_floor.echo_floor(b"", reply_bytes=1, requests=1, warmup=0, gap_s=0.0)


def test_compute_echo_computes_first_and_reports_how_long(monkeypatch):
    replies = _record_replies(monkeypatch)
    figures = bench_floor.echo_floor(
        b"\x03" * 1_000, reply_bytes=64, requests=3, warmup=1, gap_s=0.0, compute_ms=25
    )
    took = [struct.unpack_from("<d", r)[0] for r in replies]
    assert len(took) == 4 and all(t >= 25.0 for t in took)  # the worker computed at least that long
    assert set(figures) == {"p50", "p99"}


def test_round_trips_leave_out_the_compute_the_server_reports():
    figures = bench_floor._percentiles(lambda: 1_000.0, requests=5, warmup=1, gap_s=0.0)
    assert figures["p99"] < -990.0  # each round trip (well under 10 ms here) less the reported 1000 ms


def test_http_compute_echo_computes_first_and_reports_how_long():
    with bench_floor.http_echo(b"\x06" * 1_000, reply_bytes=64, compute_ms=25) as send:
        took = [send() for _ in range(3)]  # each reply's size is checked by the sender
        figures = bench_floor._percentiles(send, requests=3, warmup=1, gap_s=0.0)
    assert all(t >= 25.0 for t in took)  # the worker computed at least that long
    assert figures["p99"] < 25.0  # the round trips leave the compute out


def test_echo_senders_stay_up_for_alternating_requests():
    with bench_floor.grpc_echo(b"\x04" * 10_000, reply_bytes=300) as grpc_send:
        with bench_floor.http_echo(b"\x05" * 10_000, reply_bytes=321) as http_send:
            times = [bench_floor.round_trip(s) for _ in range(3) for s in (grpc_send, http_send)]
    assert len(times) == 6 and all(0.0 < t < 5_000.0 for t in times)


def test_percentiles_are_the_median_and_the_nearest_rank():
    got = bench_floor.percentiles([float(v) for v in range(101, 0, -1)])  # 1..101, unordered
    assert got == {"p50": 51.0, "p99": 100.0}


def test_compute_echo_computes_on_the_threads_it_is_given():
    command = [sys.executable, "-m", "t2mem_loadtest.bench_floor", "--reply-bytes", "64"]
    for threads in (1, 2):
        proc = subprocess.Popen(
            [*command, "--compute-ms", "5", "--threads", str(threads)], stdout=subprocess.PIPE, text=True
        )
        try:
            line = proc.stdout.readline().split()
        finally:
            proc.terminate()
            proc.wait(10)
        assert line[0] == "port" and line[2:] == ["threads", str(threads)]  # torch's own count


def test_compute_echo_refuses_no_threads():
    with pytest.raises(SystemExit):
        bench_floor.main(["--compute-ms", "5", "--threads", "0"])
