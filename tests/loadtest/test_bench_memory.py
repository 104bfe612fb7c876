"""``make bench-memory``'s floor table: the served write as a multiple of the measured floor."""

from __future__ import annotations

import pytest

from t2mem_loadtest.bench_memory import floor_rows


def test_floor_rows_state_the_write_as_a_multiple_of_the_floor():
    state = 10**9
    rows = [{"batch": 1, "copy_ms": 100.0, "write_ms": 300.0, "fma_gflops": 1000.0}]  # copy: 20 GB/s
    (row,) = floor_rows(rows, state_bytes=state, flops=10**9)
    assert row["copy_gbps"] == pytest.approx(20.0)
    assert row["memory_ms"] == pytest.approx(150.0)  # 3 GB at 20 GB/s
    assert row["floor_ms"] == pytest.approx(150.0) and row["write_over_floor"] == pytest.approx(2.0)
