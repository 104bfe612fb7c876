"""The reference-size fleet benchmark's figures and the capacity model built on them: the
checkpoint's state is the reference one, the per-step figures and targets follow from the
replicas' metrics, and the capacity arithmetic follows from the measured costs; the store's
ingest is measured on the embedded servers."""

from __future__ import annotations

import json

import pytest

from t2mem.memory import state_nbytes
from t2mem_loadtest import bench_fleet, capacity
from t2mem_loadtest.scale import reference_state_config
from t2mem_server.shared_store import SERVERS

MIB = 1 << 20


def test_the_reference_state_checkpoint_carries_the_reference_memory():
    cfg = reference_state_config()
    mem = cfg.memory
    assert (cfg.expert.depth, mem.heads, mem.head_dim, mem.hidden) == (18, 16, 64, 256)
    assert state_nbytes(mem.heads, mem.head_dim, mem.hidden, cfg.expert.depth) == 38_117_376  # 36.35 MiB
    assert cfg.expert.width == mem.width == 1024


def sums(store_bytes: float, steps: float, wait_s: float, export_s: float, write_s: float, acts: float):
    return {
        "t2mem_fleet_store_bytes_total": store_bytes,
        "t2mem_fleet_stored_steps_total": steps,
        "t2mem_fleet_store_wait_seconds_sum": wait_s,
        "t2mem_fleet_store_wait_seconds_count": steps,
        "t2mem_fleet_snapshot_export_seconds_sum": export_s,
        't2mem_stage_seconds_sum{call="act",stage="write"}': write_s,
        't2mem_stage_seconds_count{call="act",stage="write"}': acts,
    }


def test_reference_figures_follow_from_the_metrics_and_judge_each_target():
    cfg = reference_state_config()
    state = 38_117_376
    # 64 steps: 64 records of 2.25 MiB and two snapshots; waits 4 ms each; 20 ms staging; 30 ms writes
    f = bench_fleet.reference_figures(
        cfg, sums(64 * 2.25 * MIB + 2 * state, 64, 0.256, 0.020, 64 * 0.03, 64), 1.5, 32
    )
    assert f["state_bytes"] == state and f["stored_steps"] == 64
    assert f["store_bytes_per_step"] == pytest.approx(2.25 * MIB + state / 32)
    assert f["steady_store_bytes_per_step"] == pytest.approx(2.25 * MIB + state / 32)
    assert f["critical_ms_per_step"] == pytest.approx(4.0 + 20.0 / 64)
    assert f["write_ms"] == pytest.approx(30.0)
    assert f["met"] == {"store_share": True, "critical_over_write": True, "failover_s": True}
    assert set(f) >= {"state_bytes", "store_bytes_per_step", "critical_ms_per_step", "write_ms", "failover_s"}
    # a full snapshot per step, a critical path longer than the write, a slow failover: each fails
    f = bench_fleet.reference_figures(cfg, sums(64 * state, 64, 64 * 0.05, 0.0, 64 * 0.03, 64), 2.5, 32)
    assert f["store_share"] == pytest.approx(1.0)
    assert f["met"] == {"store_share": False, "critical_over_write": False, "failover_s": False}
    json.dumps(f)  # the --json document


def test_capacity_follows_from_the_measured_costs():
    loop = capacity.RobotLoop(control_hz=50, chunk=32, writes_per_chunk=2)
    assert loop.steps_per_s == pytest.approx(3.125)
    bench = {"state_bytes": 100.0 * MIB, "store_bytes_per_step": 5.0 * MIB, "acts_per_s": 8.0, "replicas": 2}
    ingest = {"record_bytes_per_s": 500.0 * MIB, "snapshot_bytes_per_s": 1000.0 * MIB}
    out = capacity.model(bench, ingest, loop, act_ms=None)
    assert out["replica_steps_per_s"] == pytest.approx(4.0)
    assert out["robots_per_replica"] == pytest.approx(4.0 / 3.125)
    assert out["robots_per_store"] == pytest.approx(500.0 / (5.0 * 3.125))
    assert out["robots_per_store_full_snapshots"] == pytest.approx(1000.0 / (100.0 * 3.125))
    assert out["bytes_per_s"]["100"]["write_log"] == pytest.approx(100 * 3.125 * 5.0 * MIB)
    assert out["bytes_per_s"]["100"]["full_snapshots"] == pytest.approx(100 * 3.125 * 100.0 * MIB)
    assert capacity.model(bench, ingest, loop, act_ms=80.0)["robots_per_replica"] == pytest.approx(
        12.5 / 3.125
    )


def test_a_robot_loop_out_of_range_names_its_fields():
    with pytest.raises(ValueError, match="robot loop: expected control_hz > 0, chunk >= 1"):
        capacity.RobotLoop(control_hz=50, chunk=0)


@pytest.mark.parametrize("kind", SERVERS)
def test_the_store_ingest_is_measured_on_each_embedded_server(kind):
    ingest = capacity.measure_ingest(kind, record_bytes=256 << 10, state_bytes=4 << 20, repeats=3)
    assert set(ingest) == {"record_bytes_per_s", "snapshot_bytes_per_s"}
    assert all(v > 0 for v in ingest.values())
