"""``make bench-server``'s side-by-side timing: alternating blocks of each sampler's calls."""

from __future__ import annotations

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
