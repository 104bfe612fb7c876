"""``make bench-server``'s side-by-side timing: alternating blocks of each sampler's calls."""

from __future__ import annotations

import pytest

from t2mem_loadtest import bench_server


def test_alternating_blocks_alternate_and_drop_each_blocks_warmup():
    calls: list[str] = []

    def sampler(name: str):
        def sample() -> int:
            calls.append(name)
            return len(calls)

        return sample

    got = bench_server.alternating_blocks(
        {"a": sampler("a"), "b": sampler("b")}, requests=5, warmup=1, gap_s=0.0, blocks=2
    )
    # block 1: a a a a, b b b b (1 warm-up + 3 each); block 2: a a a, b b b (1 + 2)
    assert calls == ["a"] * 4 + ["b"] * 4 + ["a"] * 3 + ["b"] * 3
    assert got == {"a": [2, 3, 4, 10, 11], "b": [6, 7, 8, 13, 14]}


def test_overhead_figures_are_medians_with_the_overheads_percentiles():
    rows = [{"overhead": float(v), "rtt": 10.0 + v} for v in (3, 1, 2, 5, 4)]
    got = bench_server.overhead_figures(rows)
    assert got["overhead"] == 3.0 and got["rtt"] == 13.0
    assert got["p50"] == 3.0 and got["p99"] == 5.0


class _ClockedEpisode:
    """An episode whose parts each advance a fake clock by a known number of ms."""

    ENCODE_MS, SEND_MS, DECODE_MS = 5.0, 2.0, 7.0

    def __init__(self, clock: list[float]) -> None:
        self.clock, self.sent = clock, []

    def encode(self) -> bytes:
        self.clock[0] += self.ENCODE_MS / 1e3
        return b"request"

    def send(self, request: bytes) -> bytes:
        self.sent.append(request)
        self.clock[0] += self.SEND_MS / 1e3
        return b"reply"

    def decode(self, reply: bytes) -> dict[str, float]:
        assert reply == b"reply"
        self.clock[0] += self.DECODE_MS / 1e3
        stages = {k: 0.0 for k in bench_server.MODEL_STAGES}
        return {**stages, "denoise_ms": 0.5, "queue_ms": 0.25, "decode_ms": 0.125, "total_ms": 1.5}


def test_an_acts_round_trip_is_the_encoded_requests_only(monkeypatch):
    """As the echoes' round trips: the client's encode and decode are outside the timed send."""
    clock = [100.0]
    monkeypatch.setattr(bench_server.time, "perf_counter", lambda: clock[0])
    episode = _ClockedEpisode(clock)
    row = bench_server.act_row(episode)
    assert episode.sent == [b"request"]
    assert row["rtt"] == pytest.approx(_ClockedEpisode.SEND_MS)
    assert row["overhead"] == pytest.approx(_ClockedEpisode.SEND_MS - 0.5)
    assert row["in_server"] == pytest.approx(1.5 - 0.5 - 0.25 - 0.125)
    assert row["outside"] == pytest.approx(_ClockedEpisode.SEND_MS - 1.5)
    assert row["server_outside"] == pytest.approx(1.5 - 0.5)


def test_the_servers_time_outside_compute_is_a_share_of_the_acts_round_trip():
    rows = [
        {"overhead": 1.0 + v, "rtt": 100.0 + v, "server_outside": 2.0 + v, "compute": 97.0} for v in (0, 1, 2)
    ]
    share = bench_server.outside_compute_share(bench_server.overhead_figures(rows))
    assert share["server"] == pytest.approx(3.0 / 101.0)
    assert share["overhead"] == pytest.approx(2.0 / 101.0)


def test_the_compute_echoes_compute_comes_from_acts_spaced_as_the_timed_ones(monkeypatch):
    clock, slept = [0.0], []
    monkeypatch.setattr(bench_server.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(bench_server.time, "sleep", slept.append)
    episode = _ClockedEpisode(clock)
    got = bench_server._spaced_compute(episode, acts=3, gap_s=0.02)
    assert got == [0.5, 0.5, 0.5]  # each Act's reported model compute
    assert slept == [0.02] * 3


def test_versus_record_restarts_each_episode_between_timed_acts(monkeypatch):
    """``--versus-record``: the episode is reset every N Acts, before an Act and outside its timing."""
    clock = [0.0]
    monkeypatch.setattr(bench_server.time, "perf_counter", lambda: clock[0])
    episode = _ClockedEpisode(clock)
    events = []
    episode.reset = lambda: events.append("reset")
    real_send = episode.send
    episode.send = lambda request: (events.append("act"), real_send(request))[1]
    sample = bench_server.restarting(episode, 2)
    rows = [sample() for _ in range(5)]
    assert events == ["act", "act", "reset", "act", "act", "reset", "act"]
    assert all(r["rtt"] == pytest.approx(_ClockedEpisode.SEND_MS) for r in rows)


def test_the_recorders_counters_are_read_from_the_metrics_text():
    text = (
        't2mem_record_episodes_total{outcome="written"} 12.0\n'
        't2mem_record_episodes_total{outcome="disk_full"} 0.0\n'
        "t2mem_record_dropped_calls_total 3.0\nt2mem_record_bytes 4096.0\nt2mem_queue_depth 1.0\n"
    )
    got = bench_server._record_counts(text)
    assert got == {
        'episodes_total{outcome="written"}': 12.0,
        'episodes_total{outcome="disk_full"}': 0.0,
        "dropped_calls_total": 3.0,
        "bytes": 4096.0,
    }
