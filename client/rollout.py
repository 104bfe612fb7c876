"""Episodes of a MuJoCo memory task driven by a T2Mem server, and the ``t2mem-rollout`` CLI.

    result = run_episode(env, client, seed=0)    # prefix via observe_demo, then act until done
    result.success, result.reason, result.steps, result.latencies_ms("Act")

    t2mem-rollout --task VideoUnmask --difficulty easy --episodes 3 [--server ADDR]
                  [--transport grpc|http] [--video out.gif] [--disable-writes] [--seed S]
                  [--control-hz 50] [--replan-lead K|auto]

Without ``--server`` a local ``t2mem-serve`` (``--ckpt``, default: its bundled checkpoint) runs
for the duration of the rollout. Images are rendered at the server's camera size unless
``--image-size`` says otherwise. Prints one progress line per episode, the success rate and
per-call latency percentiles; ``--video`` writes the first episode as a GIF.

``--control-hz HZ`` runs the env on a real-time clock (``t2mem_client.control``): after the first
action, tick ``k`` (``act``, then ``env.step``) is due at ``k / HZ`` seconds and late when its
action comes after ``(k + 1) / HZ``; each episode's line and the summary then give the late ticks
and by how much, ``act``'s latency between and at chunk boundaries, and the env step's time.
Without it the env steps back to back. ``--replan-lead`` requests chunks ahead of their
boundaries (``T2MemClient(replan_lead=)``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from t2mem_client.control import ControlClock, TickLog, format_ticks
from t2mem_client.errors import T2MemError
from t2mem_client.local_server import LocalServer, LocalServerError
from t2mem_client.schedule import WriteSchedule
from t2mem_client.sdk import CallRecord, T2MemClient

PERCENTILES = (50, 90, 99)


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success: bool
    failure: bool  # an irrecoverable mistake (False when the step limit was reached)
    reason: str  # the env's reason: "lifted wrong cup (red)", "step limit reached", ...
    steps: int  # control steps executed
    prefix_frames: int  # frames of the env's demonstration prefix
    prefix_observed: int  # of which observe_demo sent (read-then-write)
    wall_s: float
    calls: tuple[CallRecord, ...]  # every server call of the episode, Reset and End included
    frames: tuple[Any, ...] = field(default=(), repr=False)  # prefix + executed observations (record=True)
    ticks: TickLog | None = None  # with a control rate: every tick after the first action
    startup_ms: float | None = None  # with a control rate: reset to the first action applied

    def latencies_ms(self, method: str) -> list[float]:
        """Client-side wall time of each call of ``method`` ("Act", "Observe", ...)."""
        return [c.latency_ms for c in self.calls if c.method == method]


def run_episode(
    env: Any,
    client: T2MemClient,
    seed: int = 0,
    difficulty: str = "easy",
    *,
    disable_writes: bool = False,
    schedule: WriteSchedule | None = None,
    noise_seed: int | None = None,
    record: bool = False,
    control_hz: float | None = None,
) -> EpisodeResult:
    """One episode of ``env`` (a ``t2mem_client.tasks`` env): reset, prefix, act loop, end.

    The env's ``info["demo"]`` prefix goes through ``client.observe_demo``; then
    ``client.act(obs)`` drives ``env.step`` until it terminates or truncates. ``record`` keeps the
    observations (for ``t2mem_client.video.write_gif``). ``control_hz``: every step after the first
    runs on a ``t2mem_client.control.ControlClock`` of that rate and goes into ``result.ticks``.
    """
    calls: list[CallRecord] = []
    chained = client.on_call

    def on_call(call: CallRecord) -> None:
        calls.append(call)
        if chained is not None:
            chained(call)

    started = time.perf_counter()
    client.on_call = on_call
    try:
        obs, info = env.reset(seed=seed, difficulty=difficulty)
        demo = info["demo"]
        client.reset(
            prompt=obs["prompt"], disable_writes=disable_writes, schedule=schedule, noise_seed=noise_seed
        )
        sent = client.observe_demo(demo)
        frames = [*demo, obs] if record else []
        steps = 0
        clock = ControlClock(control_hz) if control_hz else None
        ticks = TickLog(control_hz) if control_hz else None
        execution = client.horizons.execution
        startup_ms = None
        while True:
            wake_ms = clock.wait() if clock is not None and steps > 0 else None
            boundary = client.t % execution == 0
            act_started = time.perf_counter()
            action = client.act(obs)
            act_done = time.perf_counter()
            late_ms = clock.lateness_ms(act_done) if clock is not None and steps > 0 else 0.0
            obs, _, terminated, truncated, info = env.step(action)
            if clock is not None:
                if steps == 0:
                    startup_ms = (time.perf_counter() - started) * 1e3
                    clock.start()
                else:
                    assert ticks is not None
                    step_ms = (time.perf_counter() - act_done) * 1e3
                    ticks.add((act_done - act_started) * 1e3, late_ms, boundary, step_ms, wake_ms)
                    clock.finish()
            steps += 1
            if record:
                frames.append(obs)
            if terminated or truncated:
                break
        client.end()
    finally:
        client.on_call = chained
    return EpisodeResult(
        seed=seed,
        success=bool(info["success"]),
        failure=bool(info["failure"]),
        reason=str(info["reason"]),
        steps=steps,
        prefix_frames=len(demo),
        prefix_observed=len(sent),
        wall_s=time.perf_counter() - started,
        calls=tuple(calls),
        frames=tuple(frames),
        ticks=ticks,
        startup_ms=startup_ms,
    )


def latency_table(results: Sequence[EpisodeResult], methods: Sequence[str] = ("Act", "Observe")) -> list[str]:
    """Percentile lines of each method's client latency and server time (ms) over ``results``;
    calls of the background lane (the control loop did not wait for them) on lines of their own."""
    lines = []
    for method in methods:
        for background in (False, True):
            calls = [c for r in results for c in r.calls if c.method == method and c.background == background]
            if not calls:
                continue
            wall = np.percentile([c.latency_ms for c in calls], PERCENTILES)
            server = np.percentile([c.timings.get("total_ms", 0.0) for c in calls], PERCENTILES)
            cells = "  ".join(f"p{p} {w:7.1f} ({s:6.1f})" for p, w, s in zip(PERCENTILES, wall, server))
            label = f"{method}{' (bg)' if background else ''}"
            lines.append(f"  {label:<13} n={len(calls):<5} {cells}")
    return lines


def progress_line(done: int, total: int, result: EpisodeResult, successes: int, width: int = 20) -> str:
    filled = round(width * done / total)
    outcome = "success" if result.success else ("failure" if result.failure else "no success")
    return (
        f"[{'#' * filled}{'-' * (width - filled)}] {done}/{total}  seed {result.seed}: {outcome}"
        f"{f' ({result.reason})' if result.reason else ''}, {result.steps} steps, {result.wall_s:.1f} s"
        f"  | successes {successes}/{done}"
        + (f"\n    {format_ticks(result.ticks.summary())}" if result.ticks is not None else "")
    )


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="t2mem-rollout", description="Run MuJoCo memory-task episodes against a T2Mem server."
    )
    p.add_argument("--task", default="VideoUnmask", help="a t2mem_client.tasks task (default VideoUnmask)")
    p.add_argument(
        "--difficulty",
        default="easy",
        choices=("easy", "medium", "hard", "easy-continuous", "medium-continuous"),
        help="the task must have it (the continuous layouts: VideoUnmask, ButtonUnmask)",
    )
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed S + i")
    p.add_argument("--server", help="host:port of a running server (default: start a local one)")
    p.add_argument("--transport", choices=("grpc", "http"), default="grpc")
    p.add_argument("--token", help="the server's bearer token")
    p.add_argument("--ckpt", type=Path, help="checkpoint of the local server (default: its bundled one)")
    p.add_argument("--image-size", type=int, help="rendered image size (default: the server's camera size)")
    p.add_argument("--video", type=Path, help="write the first episode as a GIF (front + wrist)")
    p.add_argument("--disable-writes", action="store_true", help="skip every memory write (intervention)")
    p.add_argument("--noise-seed", type=int, help="fixed initial noise (seed + control step) per chunk")
    p.add_argument("--timeout-s", type=float, default=30.0, help="deadline of one call")
    p.add_argument("--control-hz", type=float, help="run the env on a real-time clock at this rate")
    p.add_argument("--execution-horizon", type=int, help="actions executed per chunk (default: the server's)")
    p.add_argument(
        "--replan-lead", help="request each chunk K control steps before its boundary (K or 'auto')"
    )
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes: expected >= 1")
    if args.control_hz is not None and not args.control_hz > 0:
        p.error(f"--control-hz: expected > 0 (Hz), got {args.control_hz}")
    args.replan_lead = parse_lead(p, args.replan_lead)
    return args


def parse_lead(p: argparse.ArgumentParser, text: str | None) -> int | str | None:
    """``--replan-lead``: None, ``"auto"`` or a tick count >= 1 (checked against the horizons later)."""
    if text is None or text == "auto":
        return text
    try:
        lead = int(text)
    except ValueError:
        lead = 0
    if lead < 1:
        p.error(f"--replan-lead: expected 'auto' or control steps >= 1, got {text!r}")
    return lead


def rollout(args: argparse.Namespace, address: str) -> list[EpisodeResult]:
    """The episodes of ``args`` against the server at ``address``; prints progress and the summary."""
    from t2mem_client.tasks import make  # mujoco: imported only for rollouts
    from t2mem_client.video import write_gif

    results: list[EpisodeResult] = []
    client = T2MemClient(
        address,
        args.transport,
        token=args.token,
        timeout_s=args.timeout_s,
        replan_lead=args.replan_lead,
        control_hz=args.control_hz,
        execution_horizon=args.execution_horizon,
    )
    with client:
        meta = client.metadata
        size = args.image_size or meta.cameras[0].height
        print(
            f"t2mem-rollout: {args.task} {args.difficulty}, {args.episodes} episodes from seed {args.seed}; "
            f"model {meta.model_name!r} via {args.transport} at {address}; "
            f"images {size}x{size}{'; writes disabled' if args.disable_writes else ''}"
            + (f"; real-time at {args.control_hz:g} Hz" if args.control_hz else "")
            + (f"; replan lead {args.replan_lead}" if args.replan_lead is not None else "")
            + (f"; execution horizon {args.execution_horizon}" if args.execution_horizon else ""),
            flush=True,
        )
        env = make(args.task, image_size=size)
        try:
            for i in range(args.episodes):
                record = args.video is not None and i == 0
                result = run_episode(
                    env,
                    client,
                    seed=args.seed + i,
                    difficulty=args.difficulty,
                    disable_writes=args.disable_writes,
                    noise_seed=args.noise_seed,
                    record=record,
                    control_hz=args.control_hz,
                )
                results.append(result)
                if record:
                    write_gif(args.video, result.frames, demo_frames=result.prefix_frames)
                    results[-1] = result = replace(result, frames=())
                successes = sum(r.success for r in results)
                print(progress_line(i + 1, args.episodes, result, successes), flush=True)
        finally:
            env.close()
    successes = sum(r.success for r in results)
    print(f"success rate: {successes}/{len(results)} = {100 * successes / len(results):.1f}%")
    print("latency ms, client wall (server total), " + ", ".join(f"p{p}" for p in PERCENTILES) + ":")
    print("\n".join(latency_table(results)))
    if args.control_hz:
        overall = TickLog.merge(r.ticks for r in results if r.ticks is not None).summary()
        startup = np.percentile([r.startup_ms for r in results if r.startup_ms is not None], PERCENTILES)
        print(f"control at {args.control_hz:g} Hz, all episodes: {format_ticks(overall)}")
        print(
            "start-up (reset to the first action) ms "
            + "  ".join(f"p{p} {v:.1f}" for p, v in zip(PERCENTILES, startup))
        )
    if args.video is not None:
        first = results[0]
        frames = f"{first.prefix_frames} prefix frames, {first.steps} steps"
        print(f"video: {args.video} (seed {first.seed}: {frames})")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.server is not None:
            rollout(args, args.server)
            return 0
        ckpt = args.ckpt or "its bundled checkpoint"
        print(f"t2mem-rollout: starting a local t2mem-serve on free ports ({ckpt}) ...", flush=True)
        with LocalServer.start(args.ckpt) as server:
            rollout(args, server.address(args.transport))
        print("t2mem-rollout: local server stopped", flush=True)
        return 0
    except (T2MemError, LocalServerError) as err:
        print(f"t2mem-rollout: {type(err).__name__}: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
