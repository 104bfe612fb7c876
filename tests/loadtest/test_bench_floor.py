"""The bare gRPC echo floor of ``make bench-server``: a real ``grpc.aio`` echo process."""

from __future__ import annotations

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


def test_echo_server_answers_the_fixed_reply_size(monkeypatch):
    calls = []
    real = grpc.insecure_channel

    def spy(target, options=None):
        channel = real(target, options=options)
        method = channel.unary_unary

        def recording(name, *a, **kw):
            fn = method(name, *a, **kw)
            return lambda req: calls.append(len(fn(req))) or b""

        channel.unary_unary = recording
        return channel

    monkeypatch.setattr(bench_floor.grpc, "insecure_channel", spy)
    bench_floor.echo_floor(b"\x02" * 1_000, reply_bytes=777, requests=3, warmup=1, gap_s=0.0)
    assert calls == [777] * 4


def test_echo_server_that_cannot_start_is_reported(monkeypatch):
    monkeypatch.setattr(bench_floor.sys, "executable", "/bin/false")
    with pytest.raises(RuntimeError, match="echo server did not start"):
        bench_floor.echo_floor(b"", reply_bytes=1, requests=1, warmup=0, gap_s=0.0)
