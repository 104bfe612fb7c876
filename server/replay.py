"""``t2mem-replay``: re-serve recorded episodes to a checkpoint and report where its actions differ.

    t2mem-replay --ckpt DIR --data RECORDED [--episodes 0,2-5] [--tolerance 0] [--json OUT]

A recording (``t2mem-serve --record``, ``t2mem_server.recorded``) holds every call of each
episode as it was served. Replay builds an engine of ``--ckpt`` in this process (the server's
own engine, session store and request validation; no network) and sends each recorded episode's
calls in their recorded order: the Reset that started it (its ``disable_writes``), every Observe
and Act with the same observation, step, ``write`` and noise seed, and the SetWrites and Reset
``keep_step`` interventions where they happened, so the memory sees the same writes. Each Act's
actions are compared with the recorded ones:

* per episode: the Acts, how many are identical bit for bit, the largest and mean absolute
  difference, the first Act that differs by more than ``--tolerance`` (its frame and step: where
  the episode diverges), and the steps whose write flag came out otherwise;
* exit status 0 when no Act differs by more than the tolerance, 1 when one does, 2 for a
  checkpoint or recording that cannot be used (the message names the file and the field).

An episode that cannot be replayed is listed with why and compared no further: one with calls
missing (the recording queue was full), one that starts without a Reset (restored from a
snapshot), and from a Restore on (a snapshot's bytes are not recorded, only their digest).

Bit for bit: with the recorded checkpoint, the write path (``--fused-write recorded``: the one the
server used for a batch of 1) and the torch thread count (``--threads``, default the recorded
one) a replay repeats every action exactly when the server ran the episode's calls alone; calls
the server batched with other episodes' ran through other matrix shapes, which may round
differently.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from t2mem.checkpoint import CheckpointError, load
from t2mem.policy import T2MemPolicy
from t2mem.runtime import resolve_device
from t2mem.train.data import DataError
from t2mem_protos.calls import CALLS, ActRequest, ObserveRequest, ResetRequest, SetWritesRequest
from t2mem_protos.errors import T2MemError
from t2mem_protos.messages import TIMING_FIELDS
from t2mem_server.engine import Engine, EngineConfig
from t2mem_server.observations import ObservationRules
from t2mem_server.recorded import Frame, RecordedEpisode, RecordingError, RecordSpec, read_episodes
from t2mem_server.recording import checkpoint_digest
from t2mem_server.replies import ReplyCache
from t2mem_sessions import SessionStore, StoreConfig


class ReplayError(ValueError):
    """A checkpoint and a recording that do not fit each other; names both and the field."""


@dataclass
class EpisodeReport:
    """One episode's comparison (the module docstring's figures)."""

    index: int
    episode_id: str
    frames: int = 0
    acts: int = 0
    identical: int = 0
    max_abs_diff: float = 0.0
    mean_abs_diff: float = 0.0
    first_divergence: dict[str, Any] | None = None  # {"frame", "step", "max_abs_diff"}
    wrote_differs: list[int] = field(default_factory=list)  # steps
    not_replayed: str | None = None  # why the rest of the episode was not compared
    diffs: list[float] = field(default_factory=list)  # max |diff| per Act, in order

    def compare(self, frame_index: int, frame: Frame, actions: np.ndarray, tolerance: float) -> None:
        """One Act's recorded vs replayed actions [horizon, action_dim] (the common horizon)."""
        recorded = np.asarray(frame.actions, np.float32)
        h = min(len(recorded), len(actions))
        a, b = recorded[:h], np.asarray(actions, np.float32)[:h]
        diff = float(np.abs(a.astype(np.float64) - b).max()) if h else 0.0
        self.acts += 1
        self.identical += int(a.tobytes() == b.tobytes() and len(recorded) == len(actions))
        self.diffs.append(diff)
        self.max_abs_diff = max(self.max_abs_diff, diff)
        self.mean_abs_diff = float(np.mean(self.diffs))
        if diff > tolerance and self.first_divergence is None:
            self.first_divergence = {"frame": frame_index, "step": frame.step, "max_abs_diff": diff}


# ---------------------------------------------------------------------------------------------
# Replaying


class Replayer:
    """An engine of one policy in this process, re-serving recorded episodes one at a time."""

    def __init__(self, policy: T2MemPolicy, tolerance: float = 0.0) -> None:
        self.policy, self.tolerance = policy, tolerance
        replies = ReplyCache.for_model(policy.cfg)
        spec = Engine.state_spec(policy)
        self.store = SessionStore(
            spec, policy.init_states(), StoreConfig(max_sessions=2), reply_check=replies.check
        )
        self.engine = Engine(policy, self.store, EngineConfig(max_batch=1), replies=replies)
        self.rules = ObservationRules.for_policy(policy)

    async def episode(self, ep: RecordedEpisode) -> EpisodeReport:
        report = EpisodeReport(ep.index, ep.episode_id, frames=len(ep.frames))
        why = unreplayable(ep)
        if why is not None:
            report.not_replayed = why
            return report
        name = f"replay-{ep.index}"
        pending = sorted(ep.interventions, key=lambda iv: iv["at_frame"])
        for i, frame in enumerate(ep.frames):
            while pending and pending[0]["at_frame"] <= i:
                iv = pending.pop(0)
                if iv["call"] == "restore":
                    report.not_replayed = (
                        f"a Restore before frame {i} (step {frame.step}): snapshots are not recorded"
                    )
                    await self._end(name)
                    return report
                await self._control(name, iv)
            await self._step(name, i, frame, report)
        await self._end(name)
        return report

    async def _control(self, name: str, iv: dict[str, Any]) -> None:
        """A recorded Reset (keep_step or not) or SetWrites, sent again; End waits for the end."""
        if iv["call"] == "reset":
            req = ResetRequest(name, bool(iv.get("disable_writes")), bool(iv.get("keep_step")))
            await self.engine.submit(CALLS["Reset"], req, _timings())
        elif iv["call"] == "set_writes":
            await self.engine.submit(
                CALLS["SetWrites"], SetWritesRequest(name, bool(iv["enabled"])), _timings()
            )

    async def _step(self, name: str, i: int, frame: Frame, report: EpisodeReport) -> None:
        obs = {"images": dict(frame.images), "state": frame.state, "prompt": frame.prompt}
        if frame.image_mask is not None:
            obs["image_mask"] = dict(frame.image_mask)
        checked = self.rules.check(obs, f"frame {i}.observation")
        if frame.act:
            req = ActRequest(name, frame.step, checked, frame.write, frame.noise_seed)
            reply = await self.engine.submit(CALLS["Act"], req, _timings())
            report.compare(i, frame, reply.actions, self.tolerance)
        else:
            reply = await self.engine.submit(
                CALLS["Observe"], ObserveRequest(name, frame.step, checked), _timings()
            )
        if bool(reply.wrote) != frame.wrote:
            report.wrote_differs.append(frame.step)

    async def _end(self, name: str) -> None:
        try:
            await self.engine.submit(CALLS["End"], CALLS["End"].request(name), _timings())
        except T2MemError:
            pass  # never started (not replayed from its first call)


def _timings() -> dict[str, float]:
    return dict.fromkeys(TIMING_FIELDS, 0.0)


def unreplayable(ep: RecordedEpisode) -> str | None:
    """Why an episode cannot be replayed from its start, or None."""
    if ep.dropped_calls:
        return f"{ep.dropped_calls} of its calls were not recorded (the recording queue was full)"
    first = ep.interventions[0] if ep.interventions else None
    if first is None or first["call"] != "reset" or first.get("keep_step") or first["at_frame"] != 0:
        return "it does not start with a Reset (restored from a snapshot, or recorded from its middle)"
    return None


def check_fits(policy: T2MemPolicy, spec: RecordSpec, root: Path) -> None:
    """The checkpoint must take the recording's observations and return its action width."""
    cfg = policy.cfg
    if tuple(cfg.cameras) != spec.cameras:
        raise ReplayError(f"{root}: cameras {list(spec.cameras)}; the checkpoint's are {list(cfg.cameras)}")
    for name, ours, theirs in (
        ("proprio_dim", cfg.proprio_dim, spec.proprio_dim),
        ("action_dim", cfg.action_dim, spec.action_dim),
    ):
        if ours != theirs:
            raise ReplayError(f"{root}: {name} {theirs}; the checkpoint's is {ours}")


def plan_like(policy: T2MemPolicy, serving: dict[str, Any], mode: str) -> str:
    """Set the policy's write path: ``recorded`` (the path the server's plan gave a batch of 1),
    else the mode (auto | on | off); returns the mode used."""
    if mode == "recorded":
        ranges = serving.get("write_plan", {}).get("ranges", [])
        path = next((r["path"] for r in ranges if r["min_batch"] <= 1), "torch")
        mode = "on" if path == "fused" else "off"
    policy.plan_writes(mode, max_batch=1)
    return mode


# ---------------------------------------------------------------------------------------------
# The command


async def replay(args: argparse.Namespace, policy: T2MemPolicy) -> list[EpisodeReport]:
    from t2mem.train import lerobot

    info = lerobot.read_info(args.data)
    check_fits(policy, RecordSpec.from_features(info["features"]), args.data)
    replayer = Replayer(policy, args.tolerance)
    if args.fused_write != "recorded":
        plan_like(policy, {}, args.fused_write)
    replayer.engine.start()
    reports = []
    try:
        for ep in read_episodes(args.data, args.episodes):
            if args.fused_write == "recorded":  # the engine is idle between episodes
                plan_like(policy, ep.serving, "recorded")
            if args.threads is None:
                torch.set_num_threads(int(ep.serving.get("threads", 1)))
            reports.append(await replayer.episode(ep))
    finally:
        await replayer.engine.drain()
        replayer.store.close()
    return reports


def episode_list(text: str) -> list[int]:
    """``0,2-5`` -> [0, 2, 3, 4, 5]."""
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            out += list(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected episode indices like 0,2-5, got {text!r}") from None
    return out


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="t2mem-replay", description="Re-serve recorded episodes to a checkpoint."
    )
    p.add_argument("--ckpt", type=Path, required=True, help="the checkpoint to replay to")
    p.add_argument("--data", type=Path, required=True, help="a recording (t2mem-serve --record DIR)")
    p.add_argument("--episodes", type=episode_list, help="episode indices (default: every one)")
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.0,
        help="largest |difference| of an action that is not a divergence",
    )
    p.add_argument("--json", type=Path, help="write the report here as JSON")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="cpu")
    p.add_argument("--memory", choices=("on", "off"), default="on")
    p.add_argument("--threads", type=int, help="torch threads (default: the recorded server's)")
    p.add_argument(
        "--fused-write", choices=("recorded", "auto", "on", "off"), default="recorded",
        help="the memory write: recorded (the server's path for a batch of 1), auto (measured), on, off",
    )  # fmt: skip
    args = p.parse_args(argv)
    if args.tolerance < 0:
        p.error(f"--tolerance: expected a number >= 0, got {args.tolerance:g}")
    return args


def summary_lines(reports: Sequence[EpisodeReport], tolerance: float) -> list[str]:
    """The report's table: one line per episode, then the totals."""
    header = (
        f"{'episode':>7}  {'id':<20}{'acts':>5}{'identical':>10}{'max |diff|':>12}{'mean':>10}  divergence"
    )
    lines = [header, "-" * len(header)]
    for r in reports:
        d = r.first_divergence
        where = "-" if d is None else f"from frame {d['frame']} (step {d['step']})"
        if r.not_replayed is not None:
            where += f"; not replayed further: {r.not_replayed}"
        if r.wrote_differs:
            where += f"; write flag differs at steps {r.wrote_differs}"
        figures = f"{r.acts:>5}{r.identical:>10}{r.max_abs_diff:>12.3g}{r.mean_abs_diff:>10.3g}"
        lines.append(f"{r.index:>7}  {r.episode_id[:19]:<20}{figures}  {where}")
    acts, same = sum(r.acts for r in reports), sum(r.identical for r in reports)
    diverged = sum(r.first_divergence is not None for r in reports)
    lines.append(
        f"{same} of {acts} Acts identical bit for bit; {diverged} of {len(reports)} episodes diverge "
        f"(tolerance {tolerance:g})"
    )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        policy = load(args.ckpt, device=resolve_device(args.device), memory=args.memory)
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        digest = checkpoint_digest(args.ckpt)
        reports = asyncio.run(replay(args, policy))
    except (CheckpointError, DataError, RecordingError, ReplayError, OSError) as err:
        print(f"t2mem-replay: {err}", file=sys.stderr)
        return 2
    print(f"t2mem-replay: {len(reports)} episodes of {args.data} against {args.ckpt} ({digest[:19]})")
    for line in summary_lines(reports, args.tolerance):
        print(line)
    if args.json is not None:
        doc = {
            "checkpoint": digest,
            "data": str(args.data),
            "tolerance": args.tolerance,
            "episodes": [asdict(r) for r in reports],
        }
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 1 if any(r.first_divergence is not None for r in reports) else 0


if __name__ == "__main__":
    sys.exit(main())
