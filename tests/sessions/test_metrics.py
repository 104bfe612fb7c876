"""stats(): episodes and bytes per tier, moves per direction, restore latency; the Prometheus collector."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, generate_latest

from t2mem_sessions.metrics import LATENCY_BUCKETS_S, LatencyHistogram, prometheus_collector


def test_stats_count_episodes_bytes_and_moves(make_store, fill):
    store = make_store(device=1, host=1, disk=4)
    for i in range(3):
        fill(store, f"e{i}", float(i))  # e0 -> host -> disk, e1 -> host
    with store.use("e0"):  # disk -> host -> device; e2 -> host; e1 -> disk
        pass
    stats = store.stats()
    nbytes = store.spec.nbytes
    assert stats["episodes"] == {"device": 1, "host": 1, "disk": 1, "total": 3, "expired_markers": 0}
    assert stats["bytes"] == {"device": nbytes, "host": nbytes, "disk": nbytes}
    assert stats["capacity"]["host"] == {"episodes": 1, "bytes": nbytes}
    assert stats["moves"] == {"device->host": 3, "host->disk": 2, "disk->host": 1, "host->device": 1}
    assert stats["restore_latency"]["disk"]["count"] == 1 and stats["restore_latency"]["host"]["count"] == 0
    assert stats["created"] == 3 and stats["busy"] == 0
    assert stats["allocated_bytes"]["host_pool"] == 2 * nbytes  # the tier plus the transfer reserve


def test_histogram_buckets_are_cumulative():
    hist = LatencyHistogram()
    for seconds in (0.0001, 0.003, 0.003, 7.0):
        hist.observe(seconds)
    snap = hist.snapshot()
    bounds = dict(snap["buckets"])
    assert bounds[0.0005] == 1 and bounds[0.005] == 3 and bounds[LATENCY_BUCKETS_S[-1]] == 3
    assert bounds[float("inf")] == 4 and snap["count"] == 4
    assert snap["p50_s"] == 0.003 and snap["max_s"] == 7.0


def test_prometheus_collector_exports_the_stats(make_store, fill):
    store = make_store(device=1, host=1)
    fill(store, "a", 1.0)
    fill(store, "b", 2.0)
    with store.use("a"):
        pass
    registry = CollectorRegistry()
    registry.register(prometheus_collector(store))
    text = generate_latest(registry).decode()
    assert 't2mem_sessions_episodes{tier="device"} 1.0' in text
    assert 't2mem_sessions_episodes{tier="host"} 1.0' in text
    assert 't2mem_sessions_moves_total{source="device",target="host"} 2.0' in text
    assert 't2mem_sessions_restore_seconds_count{source="host"} 1.0' in text
    assert 't2mem_sessions_restore_seconds_bucket{le="+Inf",source="host"} 1.0' in text
