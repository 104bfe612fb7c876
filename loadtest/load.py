"""Concurrent episodes against a running ``t2mem-serve``, in the spirit of Triton's perf_analyzer.

    python loadtest/load.py [--server 127.0.0.1:50051] [--transport grpc|http]
                            [--concurrency 1,2,4,8,16] [--duration-s 20] [--steps 2000]
                            [--control-hz 50] [--replan-lead K|auto] [--out out/load]
                            [--device auto|cpu|cuda] [--scale reference|small|tiny]

At each concurrency level N, N threads each drive their own ``client.T2MemClient`` through
whole episodes of the real protocol: ``reset``, the demonstration prefix (``observe_demo``, at
the write stride), then ``act`` at every control step (an ``Act`` with its scheduled write at
each chunk boundary, an ``Observe`` at the midpoint, the chunk's actions in between; the SDK's
``t2mem_client.schedule``), then ``end``. Observations are synthetic: random uint8 images of the
cameras' sizes and a random state of the proprio dim from the server's Metadata. A level ends
when its measured control steps reach ``--steps`` or after ``--duration-s`` (the first
``--warmup-s`` are not measured), whichever comes first; episodes in flight are ended.
``--min-episodes N``: a level runs past ``--duration-s`` (up to ``--max-wait-s`` more) until N
whole episodes, Reset to End, fell inside its measured window, so every call type is measured.
``--quick``: levels of 1 and 2 episodes, 1.5 s each (and at least one whole episode), 40-step
episodes (for tests).

``--control-hz HZ`` runs every robot on a real-time clock (``t2mem_client.control``: after the first
action, tick k is due at k / HZ and late when its ``act`` returns after (k + 1) / HZ) instead of
back to back; ``--replan-lead`` requests chunks ahead of their boundaries
(``T2MemClient(replan_lead=)``); ``--wait-writes`` waits for each background write inside its
tick, as the SDK did before writes left the control loop. Each level then also reports its late
ticks and by how much, and ``act``'s wall time between chunk boundaries and at them (reported
without a clock too).

Reported per level: throughput (server calls/s and control steps/s over the measured window),
client latency p50/p90/p95/p99 per call type (retries included), the server's per-stage split
(medians of the replies' timings: queue, decode, prepare, prefix, interface, denoise, write,
total) and errors by type. Outputs in ``--out``: load.csv (one row per level and call type),
load.json, load.png (latency and throughput against concurrency).

Without ``--server`` a local ``t2mem-serve`` (``t2mem_client.local_server``; ``--ckpt``, default its
bundled tiny checkpoint) runs on free loopback ports for the sweep and is stopped at the end.
``--device auto|cpu|cuda`` is passed to it (``cuda`` without a CUDA device fails before anything
starts); ``--scale reference|small|tiny`` serves a randomly initialized checkpoint of that config
instead (``t2mem_loadtest.scale``: written once under ``--ckpt-root``, weights in ``--dtype``, BF16
by default, W0 and rho FP32). Addresses other than loopback are refused unless ``--allow-remote``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import ipaddress
import json
import shlex
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from tqdm import tqdm

from t2mem.config import names
from t2mem_client.control import ControlClock, TickLog
from t2mem_client.errors import T2MemError
from t2mem_client.local_server import LocalServer, LocalServerError
from t2mem_client.sdk import CallRecord, T2MemClient
from t2mem_loadtest.stats import format_load, load_average, percentiles
from t2mem_protos.messages import TIMING_FIELDS, Metadata

PERCENTILES = (50, 90, 95, 99)
METHODS = ("Reset", "Observe", "Act", "End")
PROMPT = "put the red cube in the drawer"
ERROR_PAUSE_S = 0.05  # after a failed episode, before the next one


# ---------------------------------------------------------------------------------------------
# Addresses


def address_host(address: str) -> str:
    """The host of ``host:port``, ``[v6]:port`` or ``http(s)://host:port``."""
    parts = urlsplit(address if "://" in address else f"//{address}")
    if parts.hostname is None:
        raise ValueError(f"--server: expected host:port or http://host:port, got {address!r}")
    return parts.hostname


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback IP literal (names are not resolved)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ---------------------------------------------------------------------------------------------
# Workers


@dataclass(frozen=True)
class Completed:
    """A server call with the time it completed (``time.perf_counter``)."""

    done: float
    record: CallRecord


@dataclass
class WorkerLog:
    calls: list[Completed] = field(default_factory=list)
    steps: list[float] = field(default_factory=list)  # completion times of control steps
    # (done, act ms, late ms, boundary, started late by ms) of each tick after the first
    ticks: list[tuple[float, float, float, bool, float | None]] = field(default_factory=list)
    whole: list[tuple[float, float]] = field(default_factory=list)  # (Reset sent, End done): whole episodes
    errors: Counter[str] = field(default_factory=Counter)
    episodes: int = 0  # episodes ended (a worker's last one may be cut short by the level's end)


class StepBudget:
    """Control steps left to the level: measured steps count against ``limit``."""

    def __init__(self, limit: int, measure_from: float):
        self.limit = limit
        self.measure_from = measure_from
        self.taken = 0
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            if self.taken >= self.limit:
                return False
            if time.perf_counter() >= self.measure_from:
                self.taken += 1
            return True


def synthetic_observations(meta: Metadata, count: int, rng: np.random.Generator) -> list[dict[str, Any]]:
    """``count`` observations of the server's cameras and proprio dim (uint8 images, float32 state)."""
    return [
        {
            "images": {
                c.name: rng.integers(0, 256, (c.height, c.width, c.channels), dtype=np.uint8)
                for c in meta.cameras
            },
            "state": rng.normal(size=meta.proprio_dim).astype(np.float32),
            "prompt": PROMPT,
        }
        for _ in range(count)
    ]


@dataclass(frozen=True)
class EpisodeShape:
    demo_frames: int  # frames of the demonstration prefix (observed at the write stride)
    steps: int  # control steps per episode
    step_period_s: float  # pause after each control step (0: back to back)
    control_hz: float | None = None  # a real-time clock instead (late ticks measured)
    wait_writes: bool = False  # wait for each background write inside its tick (the blocking SDK)


def run_worker(
    client: T2MemClient,
    observations: Sequence[dict[str, Any]],
    shape: EpisodeShape,
    budget: StepBudget,
    stop: threading.Event,
    log: WorkerLog,
) -> None:
    """Episodes until ``stop`` or the budget runs out; failed episodes are counted and abandoned."""
    client.on_call = lambda record: log.calls.append(Completed(time.perf_counter(), record))
    demo = [observations[i % len(observations)] for i in range(shape.demo_frames)]
    clock = ControlClock(shape.control_hz) if shape.control_hz else None
    while not stop.is_set():
        try:
            reset_started = time.perf_counter()  # before the Reset's completion: the window test below
            client.reset(prompt=PROMPT)
            client.observe_demo(demo)
            execution = client.horizons.execution
            for t in range(shape.steps):
                if stop.is_set() or not budget.take():
                    break
                wake_ms = clock.wait() if clock is not None and t > 0 else None
                started = time.perf_counter()
                client.act(observations[t % len(observations)])
                if shape.wait_writes:
                    client.wait()
                done = time.perf_counter()
                log.steps.append(done)
                if clock is not None and t == 0:
                    clock.start()  # the first action exists: the robot's clock starts
                elif t > 0:
                    late_ms = clock.finish() if clock is not None else 0.0
                    log.ticks.append((done, (done - started) * 1e3, late_ms, t % execution == 0, wake_ms))
                if shape.step_period_s:
                    time.sleep(shape.step_period_s)
            client.end()
            log.episodes += 1
            log.whole.append((reset_started, time.perf_counter()))
        except Exception as err:  # counted by type, like every failure of the level
            log.errors[type(err).__name__] += 1
            with contextlib.suppress(Exception):
                client.end()
            time.sleep(ERROR_PAUSE_S)
        if budget.taken >= budget.limit:
            stop.set()


# ---------------------------------------------------------------------------------------------
# One level


def whole_episodes(logs: Sequence[WorkerLog], start: float, end: float) -> int:
    """Episodes that ran Reset to End inside ``[start, end]``."""
    return sum(1 for log in logs for reset, ended in log.whole if start <= reset and ended <= end)


def level_stats(
    logs: Sequence[WorkerLog], start: float, end: float, concurrency: int, control_hz: float | None = None
) -> dict[str, Any]:
    """Throughput, latency percentiles and stage medians of the calls completed in [start, end]."""
    window = max(end - start, 1e-9)
    calls = [c.record for log in logs for c in log.calls if start <= c.done <= end]
    steps = sum(1 for log in logs for t in log.steps if start <= t <= end)
    ticks = TickLog(control_hz or 0.0)  # lateness is 0 throughout without a clock
    for log in logs:
        for done, act_ms, late_ms, boundary, wake_ms in log.ticks:
            if start <= done <= end:
                ticks.add(act_ms, late_ms, boundary, wake_ms=wake_ms)
    errors: Counter[str] = Counter()
    for log in logs:
        errors.update(log.errors)
    methods: dict[str, Any] = {}
    for method in METHODS:
        mine = [c for c in calls if c.method == method]
        if not mine:
            continue
        latency = [c.latency_ms for c in mine]
        methods[method] = {
            "calls": len(mine),
            "calls_per_s": len(mine) / window,
            **percentiles(latency, PERCENTILES),
            "mean_ms": float(np.mean(latency)),
            "retried": sum(c.attempts > 1 for c in mine),
            "server_ms": {k: float(np.median([c.timings.get(k, 0.0) for c in mine])) for k in TIMING_FIELDS},
        }
    return {
        "concurrency": concurrency,
        "window_s": window,
        "calls": len(calls),
        "calls_per_s": len(calls) / window,
        "control_steps": steps,
        "control_steps_per_s": steps / window,
        "episodes": sum(log.episodes for log in logs),
        "whole_episodes": whole_episodes(logs, start, end),
        "ticks": ticks.summary(),
        "errors": dict(errors),
        "methods": methods,
    }


def run_level(
    make_client: Callable[[], T2MemClient],
    meta: Metadata,
    concurrency: int,
    shape: EpisodeShape,
    args: argparse.Namespace,
    progress: bool,
) -> dict[str, Any]:
    """One concurrency level: ``concurrency`` workers, bounded by ``args.steps`` and ``args.duration_s``."""
    start = time.perf_counter()
    measure_from = start + args.warmup_s
    deadline = measure_from + args.duration_s
    last_chance = deadline + args.max_wait_s
    budget = StepBudget(args.steps, measure_from)
    stop = threading.Event()
    logs = [WorkerLog() for _ in range(concurrency)]
    clients = [make_client() for _ in range(concurrency)]
    threads = []
    for i, (client, log) in enumerate(zip(clients, logs)):
        obs = synthetic_observations(
            meta, args.distinct_obs, np.random.default_rng([args.seed, concurrency, i])
        )
        th = threading.Thread(target=run_worker, args=(client, obs, shape, budget, stop, log), daemon=True)
        threads.append(th)
    disable = None if progress else True
    with tqdm(
        total=args.steps, desc=f"concurrency {concurrency}", unit="step", disable=disable, file=sys.stderr
    ) as bar:
        for th in threads:
            th.start()
        while not stop.is_set():
            now = time.perf_counter()
            short = whole_episodes(logs, measure_from, now) < args.min_episodes
            if now >= last_chance or (now >= deadline and not short):
                break
            stop.wait(0.05 if now >= deadline else 0.2)
            bar.update(budget.taken - bar.n)
        stop.set()
        end = time.perf_counter()
        for th in threads:
            th.join(args.timeout_s + 10.0)
        bar.update(budget.taken - bar.n)
    for client in clients:
        with contextlib.suppress(T2MemError):
            client.close()
    return level_stats(logs, measure_from, end, concurrency, shape.control_hz)


# ---------------------------------------------------------------------------------------------
# Outputs

CSV_COLUMNS = (
    "concurrency",
    "method",
    "calls",
    "calls_per_s",
    *(f"p{p}_ms" for p in PERCENTILES),
    "mean_ms",
    "retried",
    *(f"server_{k}" for k in TIMING_FIELDS),
    "level_calls_per_s",
    "level_control_steps_per_s",
    "level_errors",
    "level_ticks",
    "level_late_ticks",
    "level_act_p99_ms",
)


def csv_rows(levels: Sequence[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    for lv in levels:
        for method, m in lv["methods"].items():
            yield {
                "concurrency": lv["concurrency"],
                "method": method,
                "calls": m["calls"],
                "calls_per_s": round(m["calls_per_s"], 3),
                **{f"p{p}_ms": round(m[f"p{p}_ms"], 3) for p in PERCENTILES},
                "mean_ms": round(m["mean_ms"], 3),
                "retried": m["retried"],
                **{f"server_{k}": round(v, 3) for k, v in m["server_ms"].items()},
                "level_calls_per_s": round(lv["calls_per_s"], 3),
                "level_control_steps_per_s": round(lv["control_steps_per_s"], 3),
                "level_errors": sum(lv["errors"].values()),
                "level_ticks": lv["ticks"]["ticks"],
                "level_late_ticks": lv["ticks"]["late"],
                "level_act_p99_ms": round(lv["ticks"]["act_ms"]["p99"], 3) if lv["ticks"]["act_ms"] else "",
            }


def table(levels: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| concurrency | calls/s | steps/s | Act ms p50 / p90 / p95 / p99 "
        "| Observe ms p50 / p90 / p95 / p99 | errors |",
        "|---:|---:|---:|---:|---:|---|",
    ]
    for lv in levels:
        cells = []
        for method in ("Act", "Observe"):
            m = lv["methods"].get(method)
            cells.append(" / ".join(f"{m[f'p{p}_ms']:.1f}" for p in PERCENTILES) if m else "–")
        errors = ", ".join(f"{k} {v}" for k, v in sorted(lv["errors"].items())) or "none"
        lines.append(
            f"| {lv['concurrency']} | {lv['calls_per_s']:.1f} | {lv['control_steps_per_s']:.1f} | "
            f"{cells[0]} | {cells[1]} | {errors} |"
        )
    stages = [k for k in TIMING_FIELDS if k != "total_ms"]
    lines += [
        "",
        "Server split of an Act (median ms of the replies' timings; client = client latency p50):",
        "",
        "| concurrency | " + " | ".join(k.removesuffix("_ms") for k in stages) + " | server total | client |",
        "|---:|" + "---:|" * (len(stages) + 2),
    ]
    for lv in levels:
        m = lv["methods"].get("Act")
        if m is None:
            continue
        s = m["server_ms"]
        lines.append(
            f"| {lv['concurrency']} | "
            + " | ".join(f"{s[k]:.2f}" for k in stages)
            + f" | {s['total_ms']:.2f} | {m['p50_ms']:.2f} |"
        )
    hz = levels[0]["ticks"]["control_hz"] if levels else 0.0
    clock = f"on a {hz:g} Hz clock" if hz else "back to back (no clock: lateness not measured)"
    lines += [
        "",
        f"Control ticks after each episode's first action, {clock}; act wall ms p50 / p99 / max:",
        "",
        "| concurrency | ticks | late | late % | late by ms p50 / p99 / max "
        "| act between boundaries | act at boundaries | late with an act over a period "
        "| started late by ms p50 / p99 / max |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for lv in levels:
        t = lv["ticks"]
        cells = [
            " / ".join(f"{t[k][q]:.2f}" for q in ("p50", "p99", "max")) if t[k] else "–"
            for k in ("lateness_ms", "act_ms", "act_boundary_ms")
        ]
        wake = t["wake_ms"]
        cells += [
            str(t["late_act"]),
            " / ".join(f"{wake[q]:.2f}" for q in ("p50", "p99", "max")) if wake else "–",
        ]
        lines.append(
            f"| {lv['concurrency']} | {t['ticks']} | {t['late']} | {100 * t['late_fraction']:.2f} | "
            + " | ".join(cells)
            + " |"
        )
    return lines


def plot(levels: Sequence[dict[str, Any]], title: str, path: Path) -> None:
    """Client latency percentiles of Act and Observe, and throughput, against concurrency."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = [lv["concurrency"] for lv in levels]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4.2))
    for method, style in (("Act", "-"), ("Observe", "--")):
        for p, color in zip((50, 90, 99), ("#2b8cbe", "#fdae6b", "#de2d26")):
            ys = [lv["methods"].get(method, {}).get(f"p{p}_ms", float("nan")) for lv in levels]
            ax.plot(xs, ys, style, marker="o", color=color, label=f"{method} p{p}")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xticks(xs, [str(x) for x in xs])
    ax.set_xlabel("concurrent episodes")
    ax.set_ylabel("client latency, ms")
    ax.set_title("Latency")
    ax.legend(fontsize=7, ncol=2)
    ax2.plot(xs, [lv["calls_per_s"] for lv in levels], marker="o", label="server calls/s")
    ax2.plot(xs, [lv["control_steps_per_s"] for lv in levels], marker="s", label="control steps/s")
    ax2.set_xscale("log", base=2)
    ax2.set_xticks(xs, [str(x) for x in xs])
    ax2.set_xlabel("concurrent episodes")
    ax2.set_title("Throughput")
    ax2.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# CLI


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="loadtest/load.py", description=__doc__.split("\n")[0])
    p.add_argument("--server", help="host:port (gRPC) or http://host:port of a running server")
    p.add_argument("--transport", choices=("grpc", "http"), default="grpc")
    p.add_argument("--token", help="the server's bearer token")
    p.add_argument("--allow-remote", action="store_true", help="allow a --server that is not loopback")
    p.add_argument("--concurrency", default="1,2,4,8,16", help="comma-separated episode counts")
    p.add_argument("--duration-s", type=float, default=20.0, help="measured time per level (bound)")
    p.add_argument("--steps", type=int, default=2000, help="measured control steps per level (bound)")
    p.add_argument("--warmup-s", type=float, default=2.0, help="unmeasured start of each level")
    p.add_argument("--episode-steps", type=int, default=96, help="control steps per episode")
    p.add_argument("--demo-frames", type=int, default=64, help="demonstration prefix frames per episode")
    p.add_argument("--step-period-ms", type=float, default=0.0, help="pause after each control step")
    p.add_argument("--control-hz", type=float, help="each robot on a real-time clock at this rate")
    p.add_argument("--replan-lead", help="request chunks K control steps before the boundary (K or auto)")
    p.add_argument(
        "--wait-writes", action="store_true", help="wait for each write inside its tick (blocking writes)"
    )
    p.add_argument("--min-episodes", type=int, default=0, help="whole episodes a level's window must hold")
    p.add_argument("--max-wait-s", type=float, default=120.0, help="most a level runs on for --min-episodes")
    p.add_argument("--distinct-obs", type=int, default=4, help="synthetic observations per episode thread")
    p.add_argument("--timeout-s", type=float, default=30.0, help="deadline of one call")
    p.add_argument("--retries", type=int, default=0, help="client retries (0: every failure counts)")
    p.add_argument("--ckpt", type=Path, help="checkpoint of the local server (default: its bundled one)")
    p.add_argument("--server-args", default="", help='extra t2mem-serve flags, e.g. "--max-batch 8"')
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="the local server's --device")
    p.add_argument("--scale", choices=names(), help="serve a random checkpoint of this config (local server)")
    p.add_argument(
        "--dtype", choices=("bfloat16", "float32"), default="bfloat16", help="weights of --scale's checkpoint"
    )
    p.add_argument(
        "--ckpt-root", type=Path, default=Path("out/ckpt"), help="where --scale's checkpoint is kept"
    )
    p.add_argument("--out", type=Path, default=Path("out/load"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress bar (shown on a terminal)")
    p.add_argument(
        "--quick", action="store_true", help="short levels at 1 and 2 episodes (tests); sets the above"
    )
    args = p.parse_args(argv)
    if args.quick:
        args.concurrency, args.duration_s, args.warmup_s, args.steps = "1,2", 1.5, 0.3, 400
        args.episode_steps, args.demo_frames = 40, 32
        args.min_episodes = max(args.min_episodes, 1)
    try:
        args.levels = [int(x) for x in args.concurrency.split(",") if x.strip()]
    except ValueError:
        p.error(f"--concurrency: expected comma-separated integers, got {args.concurrency!r}")
    if not args.levels or min(args.levels) < 1:
        p.error("--concurrency: expected episode counts >= 1")
    for name in ("steps", "episode_steps", "distinct_obs"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}: expected >= 1")
    if args.duration_s <= 0 or args.warmup_s < 0 or args.demo_frames < 0 or args.retries < 0:
        p.error("--duration-s > 0, --warmup-s >= 0, --demo-frames >= 0, --retries >= 0 expected")
    if args.min_episodes < 0 or args.max_wait_s < 0:
        p.error("--min-episodes >= 0, --max-wait-s >= 0 expected")
    if args.control_hz is not None and not args.control_hz > 0:
        p.error(f"--control-hz: expected > 0 (Hz), got {args.control_hz}")
    if args.replan_lead is not None and args.replan_lead != "auto":
        try:
            args.replan_lead = int(args.replan_lead)
        except ValueError:
            args.replan_lead = 0
        if args.replan_lead < 1:
            p.error("--replan-lead: expected 'auto' or control steps >= 1")
    if args.server is not None and (args.device or args.scale or args.ckpt):
        p.error("--device, --scale and --ckpt configure the local server: not with --server")
    if args.scale is not None and args.ckpt is not None:
        p.error("--scale and --ckpt: expected one of them, got both")
    if args.device == "cuda":
        from t2mem.runtime import require_device  # torch, only when a device is named

        why = require_device(args.device)
        if why is not None:
            p.error(why)
    if args.server is not None:
        try:
            host = address_host(args.server)
        except ValueError as err:
            p.error(str(err))
        if not is_loopback(host) and not args.allow_remote:
            p.error(
                f"--server {args.server}: {host} is not a loopback address (pass --allow-remote to load it)"
            )
    return args


def sweep(args: argparse.Namespace, address: str) -> dict[str, Any]:
    """Every concurrency level against ``address``; returns the JSON document."""

    def make_client() -> T2MemClient:
        return T2MemClient(
            address,
            args.transport,
            token=args.token,
            timeout_s=args.timeout_s,
            retries=args.retries,
            replan_lead=args.replan_lead,
            control_hz=args.control_hz,
        )

    with make_client() as probe:
        meta = probe.metadata
    shape = EpisodeShape(
        args.demo_frames, args.episode_steps, args.step_period_ms / 1e3, args.control_hz, args.wait_writes
    )
    load_before = load_average()
    levels = [run_level(make_client, meta, n, shape, args, not args.no_progress) for n in args.levels]
    return {
        "server": {
            "address": address,
            "transport": args.transport,
            "model": meta.model_name,
            "fingerprint": meta.model_fingerprint,
            "cameras": [[c.name, c.height, c.width] for c in meta.cameras],
            "proprio_dim": meta.proprio_dim,
            "horizons": [meta.prediction_horizon, meta.execution_horizon, meta.write_stride],
            "max_batch": meta.max_batch,
        },
        "settings": {
            k: getattr(args, k)
            for k in (
                "duration_s",
                "steps",
                "warmup_s",
                "episode_steps",
                "demo_frames",
                "step_period_ms",
                "retries",
                "control_hz",
                "replan_lead",
                "wait_writes",
                "min_episodes",
            )
        },
        "load_average": {"before": load_before, "after": load_average()},
        "levels": levels,
    }


def write_outputs(data: dict[str, Any], out: Path) -> str:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "load.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        writer.writerows(csv_rows(data["levels"]))
    (out / "load.json").write_text(json.dumps(data, indent=2) + "\n")
    s = data["server"]
    title = f"{s['model']} via {s['transport']} at {s['address']}"
    plot(data["levels"], title, out / "load.png")
    la = data["load_average"]
    lines = [
        f"# Load: {title}",
        "",
        f"load average before {format_load(la['before'])}; after {format_load(la['after'])}",
        "",
        *table(data["levels"]),
    ]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.server is not None:
            data = sweep(args, args.server)
        else:
            server_args = [
                "--max-sessions",
                str(max(64, 2 * max(args.levels))),
                *(["--device", args.device] if args.device else []),
                *shlex.split(args.server_args),
            ]
            ckpt = args.ckpt
            if args.scale is not None:
                from t2mem.runtime import resolve_device  # torch
                from t2mem_loadtest.scale import scale_checkpoint

                print(
                    f"load: a random {args.scale} checkpoint ({args.dtype}) ...", file=sys.stderr, flush=True
                )
                device = resolve_device(args.device)
                ckpt = scale_checkpoint(args.scale, args.ckpt_root, device=device, dtype=args.dtype)
            print(
                "load: starting a local t2mem-serve on free loopback ports ...", file=sys.stderr, flush=True
            )
            with LocalServer.start(ckpt, server_args, timeout_s=600.0) as server:
                data = sweep(args, server.address(args.transport))
            print("load: local server stopped", file=sys.stderr, flush=True)
            data["server"]["local"] = {
                "device": args.device or "auto",
                "checkpoint": str(ckpt) if ckpt is not None else "bundled",
                "server_args": server_args,
            }
    except (T2MemError, LocalServerError) as err:
        print(f"load: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    text = write_outputs(data, args.out)
    print(text)
    print(f"wrote {args.out / 'load.csv'}, load.json, load.png", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
