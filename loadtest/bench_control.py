"""The robot loop at a control rate, three ways side by side on one server: how long ``act``
takes between chunk boundaries and how many ticks are late.

    python loadtest/bench_control.py [--robots 1,8] [--control-hz 50] [--duration-s 15]
                                     [--rounds 1] [--server ADDR] [--ckpt DIR]

Modes, each run for every robot count in every round (modes interleaved, so a change of the
machine's load shows in all of them):

- ``no-policy``: the same threads on the same clock with no policy at all (the host's floor:
  ticks woken late by a busy machine);
- ``blocking``: every write waited for inside its tick (``act`` then ``wait()``: the SDK before
  writes left the control loop); chunks replanned at the boundary;
- ``background``: writes in the background lane, chunks replanned at the boundary (the default);
- ``lead-auto``: writes in the background, chunks requested ``replan_lead="auto"`` ticks early.

Each robot is a thread with its own client running ``t2mem_loadtest.load`` episodes (prefix at the
write stride, 96 control steps) on a ``t2mem_client.control`` clock; ticks are counted after each
episode's first action. Prints, per mode and robot count: ticks, late ticks (% and by how much;
how many of them had an ``act`` longer than a period, the others started late: behind the clock
or woken late by a busy host), ms p50 / p99 / max of the ticks' start delay and of ``act``
between boundaries and at boundaries, the p99 ratio of blocking to each mode, and the load
average around each run (the machine is shared: rerun when it is high).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from t2mem_client.control import ControlClock, TickLog
from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_loadtest import load
from t2mem_loadtest.stats import format_load, load_average

MODES: dict[str, dict[str, Any]] = {
    "no-policy": {},
    "blocking": {"replan_lead": None, "wait_writes": True},
    "background": {"replan_lead": None, "wait_writes": False},
    "lead-auto": {"replan_lead": "auto", "wait_writes": False},
}


def idle_ticks(robots: int, args: argparse.Namespace) -> dict[str, Any]:
    """``robots`` threads ticking on their clocks for ``--duration-s`` with nothing to do."""
    logs = [TickLog(args.control_hz) for _ in range(robots)]

    def tick(log: TickLog) -> None:
        clock = ControlClock(args.control_hz)
        clock.start()
        end = time.perf_counter() + args.duration_s
        while time.perf_counter() < end:
            wake_ms = clock.wait()
            log.add(0.0, clock.finish(), False, wake_ms=wake_ms)

    threads = [threading.Thread(target=tick, args=(log,), daemon=True) for log in logs]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return {"concurrency": robots, "ticks": TickLog.merge(logs).summary(), "errors": {}}


def run_mode(address: str, meta: Any, robots: int, mode: str, args: argparse.Namespace) -> dict[str, Any]:
    """One level of ``robots`` episodes in ``mode``; returns ``load.level_stats`` plus the load."""
    if mode == "no-policy":
        before = load_average()
        return {**idle_ticks(robots, args), "mode": mode, "load_before": before, "load_after": load_average()}
    settings = MODES[mode]

    def make_client() -> T2MemClient:
        return T2MemClient(
            address,
            args.transport,
            timeout_s=args.timeout_s,
            retries=0,
            replan_lead=settings["replan_lead"],
            control_hz=args.control_hz,
        )

    shape = load.EpisodeShape(
        args.demo_frames, args.episode_steps, 0.0, args.control_hz, settings["wait_writes"]
    )
    level_args = argparse.Namespace(
        warmup_s=args.warmup_s,
        duration_s=args.duration_s,
        steps=10**9,
        distinct_obs=4,
        seed=args.seed,
        timeout_s=args.timeout_s,
        min_episodes=robots,
        max_wait_s=120.0,
    )
    before = load_average()
    stats = load.run_level(make_client, meta, robots, shape, level_args, progress=False)
    return {**stats, "mode": mode, "load_before": before, "load_after": load_average()}


def spread(s: dict[str, float] | None) -> str:
    return "–" if s is None else f"{s['p50']:.2f} / {s['p99']:.2f} / {s['max']:.2f}"


def row(lv: dict[str, Any], blocking_p99: float | None) -> str:
    t = lv["ticks"]
    p99 = t["act_ms"]["p99"] if t["act_ms"] else None
    ratio = f"{blocking_p99 / p99:.1f}" if blocking_p99 and p99 else "–"
    late_by = (
        "–" if t["lateness_ms"] is None else f"{t['lateness_ms']['p99']:.1f} / {t['lateness_ms']['max']:.1f}"
    )
    late = f"{t['late']} ({100 * t['late_fraction']:.2f}%)"
    return (
        f"| {lv['concurrency']} | {lv['mode']} | {t['ticks']} | {late} | "
        f"{late_by} | {t['late_act']} | {spread(t['wake_ms'])} | {spread(t['act_ms'])} | {ratio} | "
        f"{spread(t['act_boundary_ms'])} | "
        f"{sum(lv['errors'].values())} | {format_load(lv['load_before']).split(' (')[0]} -> "
        f"{format_load(lv['load_after']).split(' (')[0]} |"
    )


def bench(args: argparse.Namespace, address: str) -> list[str]:
    with T2MemClient(address, args.transport, timeout_s=args.timeout_s) as probe:
        meta = probe.metadata
    lines = [
        f"# Robot loop at {args.control_hz:g} Hz: {meta.model_name} via {args.transport} at {address}",
        "",
        "act ms p50 / p99 / max; ratio = blocking p99 / this mode's p99 (between boundaries); "
        "load average 1 / 5 / 15 min before -> after",
        "",
        "| robots | mode | ticks | late | late by ms p99 / max | late with an act over a period "
        "| started late by | act between boundaries | p99 ratio | act at boundaries | errors | load |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    print("\n".join(lines), flush=True)
    for _ in range(args.rounds):
        for robots in args.levels:
            blocking_p99 = None
            for mode in MODES:
                lv = run_mode(address, meta, robots, mode, args)
                if mode == "blocking" and lv["ticks"]["act_ms"]:
                    blocking_p99 = lv["ticks"]["act_ms"]["p99"]
                line = row(lv, blocking_p99)
                lines.append(line)
                print(line, flush=True)
    return lines


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="loadtest/bench_control.py", description=__doc__.split("\n")[0])
    p.add_argument("--server", help="host:port of a running server (default: start a local one)")
    p.add_argument("--transport", choices=("grpc", "http"), default="grpc")
    p.add_argument("--ckpt", type=Path, help="checkpoint of the local server (default: its bundled one)")
    p.add_argument("--server-args", default="", help="extra t2mem-serve flags")
    p.add_argument("--robots", default="1,8", help="comma-separated robot counts")
    p.add_argument("--control-hz", type=float, default=50.0)
    p.add_argument("--duration-s", type=float, default=15.0, help="measured time per mode and robot count")
    p.add_argument("--warmup-s", type=float, default=2.0)
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--episode-steps", type=int, default=96)
    p.add_argument("--demo-frames", type=int, default=64)
    p.add_argument("--timeout-s", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        args.levels = [int(x) for x in args.robots.split(",") if x.strip()]
    except ValueError:
        p.error(f"--robots: expected comma-separated integers, got {args.robots!r}")
    if not args.levels or min(args.levels) < 1 or args.rounds < 1 or not args.control_hz > 0:
        p.error("--robots >= 1, --rounds >= 1, --control-hz > 0 expected")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.server is not None:
        bench(args, args.server)
        return 0
    server_args = ["--max-sessions", str(max(64, 2 * max(args.levels))), *shlex.split(args.server_args)]
    with LocalServer.start(args.ckpt, server_args) as server:
        bench(args, server.address(args.transport))
    return 0


if __name__ == "__main__":
    sys.exit(main())
