"""Counters and latency histograms of the session store, and an optional Prometheus collector.

``StoreMetrics`` is updated by the store (under its lock) and read through ``store.stats()``.
``prometheus_collector(store)`` wraps ``store.stats()`` for ``prometheus_client``; the import of
``prometheus_client`` stays inside that function.
"""

from __future__ import annotations

import bisect
import statistics
from collections import Counter, deque
from typing import Any, Protocol

# Upper bounds (seconds) of the restore-latency histogram; the last bucket is +Inf.
LATENCY_BUCKETS_S: tuple[float, ...] = (
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
)  # fmt: skip
RECENT_SAMPLES = 1024


class LatencyHistogram:
    """Fixed-bucket histogram (Prometheus-compatible) plus the most recent samples for quantiles."""

    def __init__(self) -> None:
        self.counts = [0] * (len(LATENCY_BUCKETS_S) + 1)
        self.total_s = 0.0
        self.count = 0
        self.recent: deque[float] = deque(maxlen=RECENT_SAMPLES)

    def observe(self, seconds: float) -> None:
        self.counts[bisect.bisect_left(LATENCY_BUCKETS_S, seconds)] += 1
        self.total_s += seconds
        self.count += 1
        self.recent.append(seconds)

    def snapshot(self) -> dict[str, Any]:
        """count, sum_s, cumulative ``buckets`` [(upper bound, count)], and p50/p99/max of recent samples."""
        cumulative, running = [], 0
        for bound, n in zip((*LATENCY_BUCKETS_S, float("inf")), self.counts):
            running += n
            cumulative.append((bound, running))
        recent = sorted(self.recent)
        return {
            "count": self.count,
            "sum_s": self.total_s,
            "buckets": cumulative,
            "p50_s": statistics.median(recent) if recent else None,
            "p99_s": recent[min(len(recent) - 1, int(0.99 * len(recent)))] if recent else None,
            "max_s": recent[-1] if recent else None,
        }


class StoreMetrics:
    """Move counts per direction, restore latency per source tier, expirations, refusals."""

    def __init__(self) -> None:
        self.moves: Counter[str] = Counter()
        self.move_latency: dict[str, LatencyHistogram] = {}
        self.restore_latency: dict[str, LatencyHistogram] = {
            "host": LatencyHistogram(),
            "disk": LatencyHistogram(),
        }
        self.expirations = 0
        self.exhausted: Counter[str] = Counter()
        self.created = 0
        self.ended = 0

    def record_move(self, source: str, target: str, seconds: float) -> None:
        key = f"{source}->{target}"
        self.moves[key] += 1
        self.move_latency.setdefault(key, LatencyHistogram()).observe(seconds)

    def record_restore(self, source: str, seconds: float) -> None:
        """Time to bring an episode from ``source`` to the device tier, evictions included."""
        self.restore_latency[source].observe(seconds)

    def snapshot(self) -> dict[str, Any]:
        return {
            "moves": dict(self.moves),
            "move_latency": {k: h.snapshot() for k, h in self.move_latency.items()},
            "restore_latency": {k: h.snapshot() for k, h in self.restore_latency.items()},
            "expirations": self.expirations,
            "resource_exhausted": dict(self.exhausted),
            "created": self.created,
            "ended": self.ended,
        }


class _HasStats(Protocol):
    def stats(self) -> dict[str, Any]: ...


def prometheus_collector(store: _HasStats, prefix: str = "t2mem_sessions"):
    """A ``prometheus_client`` collector over ``store.stats()``: ``REGISTRY.register(collector)``."""
    from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
    from prometheus_client.registry import Collector

    class StoreCollector(Collector):
        def collect(self):
            stats = store.stats()
            yield _per_tier(
                GaugeMetricFamily, f"{prefix}_episodes", "Episodes held per tier", stats["episodes"]
            )
            yield _per_tier(GaugeMetricFamily, f"{prefix}_bytes", "State bytes held per tier", stats["bytes"])
            capacity = {tier: c["episodes"] for tier, c in stats["capacity"].items()}
            yield _per_tier(
                GaugeMetricFamily, f"{prefix}_capacity_episodes", "Episodes per tier budget", capacity
            )
            yield GaugeMetricFamily(f"{prefix}_busy", "Episodes held by a request", value=stats["busy"])
            moves = CounterMetricFamily(
                f"{prefix}_moves", "State moves between tiers", labels=["source", "target"]
            )
            for key, n in stats["moves"].items():
                moves.add_metric(key.split("->"), n)
            yield moves
            yield CounterMetricFamily(
                f"{prefix}_expirations", "Episodes expired by TTL", value=stats["expirations"]
            )
            refused = CounterMetricFamily(
                f"{prefix}_resource_exhausted", "Refusals for lack of room", labels=["tier"]
            )
            for tier, n in stats["resource_exhausted"].items():
                refused.add_metric([tier], n)
            yield refused
            restore = HistogramMetricFamily(
                f"{prefix}_restore_seconds", "Time to bring an episode to the device tier", labels=["source"]
            )
            for source, hist in stats["restore_latency"].items():
                buckets = [(_bound(b), n) for b, n in hist["buckets"]]
                restore.add_metric([source], buckets, sum_value=hist["sum_s"])
            yield restore

    return StoreCollector()


def _per_tier(family, name: str, documentation: str, values: dict[str, int]):
    metric = family(name, documentation, labels=["tier"])
    for tier in ("device", "host", "disk"):
        metric.add_metric([tier], values[tier])
    return metric


def _bound(bound: float) -> str:
    return "+Inf" if bound == float("inf") else repr(bound)
