"""The write's floor: FLOP and byte counts, the FMA probe, the floor's arithmetic."""

from __future__ import annotations

import pytest

from t2mem.bench_memory import floor_rows
from t2mem.kernels import floor


def test_write_flops_counts_the_closed_form():
    # one head: 7 N d h + 3 N^2 (h + d) multiply-adds, 2 FLOPs each
    assert floor.write_flops(1, 1, 16, 64, 256) == 2 * (7 * 16 * 64 * 256 + 3 * 16 * 16 * 320)
    assert floor.write_flops(18, 16, 16, 64, 256) == 18 * 16 * floor.write_flops(1, 1, 16, 64, 256)


def test_write_bytes_amortise_w0_over_the_batch():
    assert floor.write_bytes(1000, 1) == 3000
    assert floor.write_bytes(1000, 4) == 2250


def test_fma_probe_runs_and_reports_throughput():
    assert floor.fma_gflops(1, iters=20_000, repeats=1) > 0


def test_floor_is_the_larger_of_compute_and_memory():
    f = floor.Floor(flops=2_000_000_000, bytes=3e9, gflops=100.0, gbps=30.0)
    assert f.compute_ms == pytest.approx(20.0) and f.memory_ms == pytest.approx(100.0)
    assert f.ms == pytest.approx(100.0)


def test_floor_rows_state_the_write_as_a_multiple_of_the_floor():
    state = 10**9
    rows = [{"batch": 1, "copy_ms": 100.0, "write_ms": 300.0, "fma_gflops": 1000.0}]  # copy: 20 GB/s
    (row,) = floor_rows(rows, state_bytes=state, flops=10**9)
    assert row["copy_gbps"] == pytest.approx(20.0)
    assert row["memory_ms"] == pytest.approx(150.0)  # 3 GB at 20 GB/s
    assert row["floor_ms"] == pytest.approx(150.0) and row["write_over_floor"] == pytest.approx(2.0)
