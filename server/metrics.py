"""Prometheus metrics of one server process (its own registry, served at ``GET /metrics``).

t2mem_requests_total{frontend, call, code}     finished calls (code "ok" or an error code)
t2mem_stage_seconds{call, stage}               per-stage latency (the reply's timings; an
                                               Act's write when it lands)
t2mem_queue_depth                              requests waiting for a batch
t2mem_batch_size                               requests per batch run by the worker
t2mem_act_threads{rows}                        torch threads the Act batches of a size class run on
                                               (chosen by measurement, t2mem_server.act_threads)
t2mem_write_path{min_batch, max_batch, path}   1 per batch-size range of the serving write
                                               (max_batch "" for no limit; path fused|torch)
t2mem_write_measured_ms{batch, path}           the start-up timings the write was chosen by
t2mem_sessions_*                               the session store (episodes per tier, moves,
                                               restores, refusals; see t2mem_sessions.metrics)
t2mem_auth_failures_total{frontend, reason}    refused calls (labels from fixed sets, so a scan
                                               of random tokens and paths adds no series)
t2mem_auth_backoff_waiting                     refused calls waiting out their backoff now
"""

from __future__ import annotations

from collections.abc import Mapping

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from t2mem_server.auth import FAILURE_REASONS, FRONTENDS
from t2mem_sessions.metrics import prometheus_collector
from t2mem_sessions.store import SessionStore

LATENCY_BUCKETS_S = (
    0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0,
)  # fmt: skip
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)


class ServerMetrics:
    def __init__(self, store: SessionStore) -> None:
        disable_created_metrics()  # no *_created series: one process, its start time is enough
        self.registry = CollectorRegistry()
        self._requests = Counter(
            "t2mem_requests", "Finished calls", ["frontend", "call", "code"], registry=self.registry
        )
        self._stages = Histogram(
            "t2mem_stage_seconds",
            "Per-stage server latency",
            ["call", "stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self._queue = Gauge("t2mem_queue_depth", "Requests waiting for a batch", registry=self.registry)
        self._batch = Histogram(
            "t2mem_batch_size", "Requests per batch", buckets=BATCH_BUCKETS, registry=self.registry
        )
        self._act_threads = Gauge(
            "t2mem_act_threads", "Torch threads of Act batches", ["rows"], registry=self.registry
        )
        self._auth_failures = Counter(
            "t2mem_auth_failures",
            "Calls refused for a missing, malformed or wrong token",
            ["frontend", "reason"],
            registry=self.registry,
        )
        for frontend in FRONTENDS:  # every series exists from the start, at 0
            for reason in FAILURE_REASONS:
                self._auth_failures.labels(frontend, reason)
        self._auth_waiting = Gauge(
            "t2mem_auth_backoff_waiting", "Refused calls waiting out their backoff", registry=self.registry
        )
        self.registry.register(prometheus_collector(store))
        # Children by label values, looked up once: a prometheus ``labels()`` call is a dozen
        # Python calls, and every Act records one count and up to a dozen stages.
        self._request_children: dict[tuple[str, str, str], Counter] = {}
        self._stage_children: dict[tuple[str, str], Histogram] = {}

    def set_write_plan(self, plan: Mapping[str, object]) -> None:
        """The serving write's plan (``t2mem.kernels.dispatch.WritePlan.as_dict()``): which path
        serves each batch-size range, and the timings it was chosen by (a few series, once)."""
        path = Gauge(
            "t2mem_write_path",
            "Memory write path serving a batch-size range",
            ["min_batch", "max_batch", "path"],
            registry=self.registry,
        )
        for r in plan["ranges"]:  # type: ignore[union-attr]
            path.labels(
                str(r["min_batch"]), "" if r["max_batch"] is None else str(r["max_batch"]), r["path"]
            ).set(1)
        measured = Gauge(
            "t2mem_write_measured_ms",
            "Start-up timing of each write path (ms per write of all layers)",
            ["batch", "path"],
            registry=self.registry,
        )
        for m in plan["measured"]:  # type: ignore[union-attr]
            for name in ("fused", "torch"):
                if m[f"{name}_ms"] is not None:
                    measured.labels(str(m["batch"]), name).set(m[f"{name}_ms"])

    def count(self, frontend: str, call: str, code: str) -> None:
        key = (frontend, call, code)
        child = self._request_children.get(key)
        if child is None:
            child = self._request_children[key] = self._requests.labels(frontend, call, code)
        child.inc()

    def _stage(self, call: str, stage: str) -> Histogram:
        key = (call, stage)
        child = self._stage_children.get(key)
        if child is None:
            child = self._stage_children[key] = self._stages.labels(call, stage)
        return child

    def count_auth_failure(self, frontend: str, reason: str) -> None:
        """One refused call; a front-end or reason outside the fixed sets counts as "other"."""
        self._auth_failures.labels(
            frontend if frontend in FRONTENDS else "other", reason if reason in FAILURE_REASONS else "other"
        ).inc()

    def set_auth_backoff_waiting(self, calls: int) -> None:
        self._auth_waiting.set(calls)

    def observe_timings(self, call: str, timings_ms: Mapping[str, float]) -> None:
        """Record the non-zero stages of a reply's timings (keys ``<stage>_ms``)."""
        for key, ms in timings_ms.items():
            if ms > 0:
                self._stage(call, key.removesuffix("_ms")).observe(ms / 1e3)

    def observe_stage(self, call: str, stage: str, seconds: float) -> None:
        self._stage(call, stage).observe(seconds)

    def set_queue_depth(self, depth: int) -> None:
        self._queue.set(depth)

    def observe_batch(self, size: int) -> None:
        self._batch.observe(size)

    def set_act_threads(self, rows: str, threads: int) -> None:
        self._act_threads.labels(rows=rows).set(threads)

    def render(self) -> tuple[bytes, str]:
        """The exposition text and its content type."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
