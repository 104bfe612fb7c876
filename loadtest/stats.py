"""Summaries of latency samples and the machine's load, shared by ``profile`` and ``load``."""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np


def summary(samples_ms: Sequence[float]) -> dict[str, float]:
    """n, median, p10 / p90, quartiles, mean, min, max of latency samples (ms); NaN when empty."""
    a = np.asarray(samples_ms, dtype=np.float64)
    if a.size == 0:
        nan = math.nan
        return dict(
            n=0,
            median_ms=nan,
            p10_ms=nan,
            p90_ms=nan,
            q1_ms=nan,
            q3_ms=nan,
            mean_ms=nan,
            min_ms=nan,
            max_ms=nan,
        )
    p10, q1, med, q3, p90 = np.percentile(a, [10, 25, 50, 75, 90])
    return dict(
        n=int(a.size),
        median_ms=float(med),
        p10_ms=float(p10),
        p90_ms=float(p90),
        q1_ms=float(q1),
        q3_ms=float(q3),
        mean_ms=float(a.mean()),
        min_ms=float(a.min()),
        max_ms=float(a.max()),
    )


def percentiles(samples_ms: Sequence[float], ps: Sequence[float]) -> dict[str, float]:
    """{"p50_ms": ..., ...} of the samples (NaN when empty)."""
    a = np.asarray(samples_ms, dtype=np.float64)
    values = np.percentile(a, list(ps)) if a.size else [math.nan] * len(ps)
    return {f"p{p:g}_ms": float(v) for p, v in zip(ps, values)}


def pairwise_sums(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """Every a_i + b_j: the distribution of a sum of two independently measured parts."""
    return (
        (np.asarray(a, dtype=np.float64)[:, None] + np.asarray(b, dtype=np.float64)[None, :]).ravel().tolist()
    )


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (None where the OS does not report them)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def format_load(load: list[float] | None) -> str:
    if load is None:
        return "n/a"
    return f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min, {os.cpu_count()} CPUs)"


def median_ms(call: Callable[[], object], repeats: int) -> float:
    """The median wall time of ``repeats`` calls of ``call`` after one untimed call, in ms."""
    call()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        call()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)
