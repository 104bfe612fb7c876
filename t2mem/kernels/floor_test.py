"""The write's floor: FLOP and byte counts, the FMA probe, the floor's arithmetic."""

from __future__ import annotations

import pytest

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
