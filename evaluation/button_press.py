"""Where ButtonUnmask episodes end: ``python -m t2mem_evaluation.button_press``.

    python -m t2mem_evaluation.button_press --ckpt CKPT --seeds 100000:30 [--out FILE.json]

ButtonUnmask asks for two things in turn: press the button (the cubes are visible until then),
then, once the cups have settled over the cubes and the cap lights up, lift the cup hiding the
prompted colour. ``t2mem-eval`` reports the episode's outcome; an episode that ends by the step
limit may have failed either. This diagnostic runs whole episodes with the served policy (the
SDK's ``act`` loop and write schedule, as ``t2mem-eval``'s ``normal``) and records, per seed:

* ``pressed_step``: the control step at which the cap first went down past the press depth
  (None: never pressed);
* ``nearest_cm``: the closest the gripper's TCP came to the cap's centre in xy before the press
  (or over the whole episode when it never pressed): the cap's radius is 2.2 cm;
* ``lowest_z_cm``: the lowest the TCP went while within 3 cm of the cap's centre before the
  press (None: it never came that close), against the expert's press height, and
  ``opening_cm``, the fingers' opening there (the expert presses with them closed; open, they
  pass on either side of the cap);
* ``reason``: the episode's outcome, as ``t2mem-eval`` reports it;

and, for what follows a press (None where the cups never settled):

* ``ready_step``: the step at which the cups had settled and the cap lit up;
* ``waiting_nearest_cup_cm``: the closest the TCP came in xy to any cup between the press and
  then (the expert waits above the button: near a cup is a grasp tried while the cups are held);
* ``target_nearest_cm`` / ``other_nearest_cm``: the closest in xy to the prompted cup / to any
  other cup, from then on (the knob is 2.4 cm wide);
* ``target_lowest_z_cm`` and ``target_opening_cm``: the lowest TCP height within 2 cm of the
  prompted cup's centre from then on, and the fingers' opening there (the expert grasps the knob
  at ``KNOB_GRASP_HEIGHT``, closed on it);
* ``target_raised_cm``: how far the prompted cup rose above where it settled (success needs
  15 cm, grasped).

The summary gives the fraction pressed, the outcome after a press, and ``nearest_cm`` of the
episodes that never pressed: near the radius means the gripper went to the button but not onto
it; far from it means it went elsewhere. The sampling noise is fixed (``--noise-seed``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_client.tasks import TASKS, make, scene
from t2mem_client.tasks.expert import BUTTON_PRESS_HEIGHT, KNOB_GRASP_HEIGHT
from t2mem_evaluation.localization import seed_range

TASK = "ButtonUnmask"
NEAR_M = 0.03  # within this xy distance of the cap's centre the descent counts
NEAR_CUP_M = 0.02  # within this xy distance of a cup's centre its grasp counts
CAP_RADIUS_CM = round(scene.BUTTON_CAP_RADIUS * 100, 2)  # 2.2, as the records round distances
Act = Callable[[dict[str, Any], dict[str, Any]], np.ndarray]  # (observation, info) -> action
Start = Callable[[dict[str, Any], dict[str, Any]], Act]  # the reset's (observation, info) -> act


def press_attempt(env: Any, start: Start, seed: int, difficulty: str) -> dict[str, Any]:
    """One whole episode of ``env`` (a ButtonUnmask env) from ``reset(seed)``, driven by the
    ``act`` that ``start`` returns for the reset's observation and info. The figures are of the
    TCP's measured position (``env.gripper_state()``), not of the commanded one."""
    obs, info = env.reset(seed=seed, difficulty=difficulty)
    act = start(obs, info)
    button = np.asarray(env.button_xy(), dtype=np.float64)
    pressed, nearest, lowest, opening, steps = None, float("inf"), float("inf"), None, 0
    after = _AfterPress(env)
    while True:
        obs, _, terminated, truncated, info = env.step(act(obs, info))
        steps += 1
        tcp = env.gripper_state()
        if pressed is None:
            distance = float(np.linalg.norm(tcp[:2] - button))
            nearest = min(nearest, distance)
            if distance <= NEAR_M and tcp[2] < lowest:
                lowest, opening = float(tcp[2]), float(tcp[4])
            if env.button_press_started():
                pressed = steps
        else:
            after.see(tcp, steps)
        if terminated or truncated:
            break
    return {
        "seed": seed,
        "pressed_step": pressed,
        "nearest_cm": round(nearest * 100, 2),
        "lowest_z_cm": None if lowest == float("inf") else round(lowest * 100, 2),
        "opening_cm": None if opening is None else round(opening * 100, 2),
        "reason": str(info["reason"]),
        "success": bool(info["success"]),
        "steps": steps,
        **after.figures(),
    }


class _AfterPress:
    """The TCP and the prompted cup from the press on: the wait for the cups, then the lift."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.ready_step: int | None = None
        self.waiting = self.target = self.other = self.low = float("inf")
        self.opening: float | None = None
        self.settled_z = self.raised = 0.0

    def see(self, tcp: np.ndarray, step: int) -> None:
        env, cups = self.env, range(len(self.env.colors))
        distances = [float(np.linalg.norm(tcp[:2] - env.cup_xy(c))) for c in cups]
        if not env.cups_settled:
            self.waiting = min(self.waiting, *distances)
            return
        target = env.target_cup
        if self.ready_step is None:
            self.ready_step, self.settled_z = step, env.cup_lift(target)
        self.target = min(self.target, distances[target])
        self.other = min([self.other, *(d for c, d in enumerate(distances) if c != target)])
        if distances[target] <= NEAR_CUP_M and tcp[2] < self.low:
            self.low, self.opening = float(tcp[2]), float(tcp[4])
        self.raised = max(self.raised, env.cup_lift(target) - self.settled_z)

    def figures(self) -> dict[str, Any]:
        def cm(metres: float) -> float | None:
            return None if metres == float("inf") else round(metres * 100, 2)

        ready = self.ready_step is not None
        return {
            "ready_step": self.ready_step,
            "waiting_nearest_cup_cm": cm(self.waiting),
            "target_nearest_cm": cm(self.target),
            "other_nearest_cm": cm(self.other),
            "target_lowest_z_cm": cm(self.low),
            "target_opening_cm": cm(self.opening) if self.opening is not None else None,
            "target_raised_cm": round(self.raised * 100, 2) if ready else None,
        }


def lift_summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """What the episodes whose cups settled did next: how many came within 2 cm of the prompted
    cup (and how many only of another), went down to the knob there (within 2 cm above the grasp
    height), and raised the cup by 1 cm or more; medians of the nearest approaches, and of the
    lowest point and the fingers' opening there of those that came within 2 cm."""
    ready = [r for r in rows if r.get("ready_step") is not None]
    near = [r for r in ready if r["target_lowest_z_cm"] is not None]  # came within NEAR_CUP_M
    low = [r for r in near if r["target_lowest_z_cm"] <= (KNOB_GRASP_HEIGHT + 0.02) * 100]

    def median(key: str, of: Sequence[dict[str, Any]]) -> float | None:
        return float(np.median([r[key] for r in of])) if of else None

    return {
        "settled": len(ready),
        "ready_steps": sorted(r["ready_step"] for r in ready),
        "near_target": len(near),
        "near_other_only": sum(
            r["target_lowest_z_cm"] is None and r["other_nearest_cm"] <= NEAR_CUP_M * 100 for r in ready
        ),
        "down_at_target": len(low),
        "raised_target": sum(r["target_raised_cm"] >= 1.0 for r in ready),
        "target_nearest_cm_median": median("target_nearest_cm", ready),
        "near_lowest_z_cm_median": median("target_lowest_z_cm", near),
        "near_opening_cm_median": median("target_opening_cm", near),
        "waiting_nearest_cup_cm_median": median("waiting_nearest_cup_cm", ready),
        "knob_grasp_height_cm": round(KNOB_GRASP_HEIGHT * 100, 2),
    }


def summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The fraction pressed, the outcomes after a press and without one, and the nearest approach
    (median, cm) of the episodes that never pressed."""
    pressed = [r for r in rows if r["pressed_step"] is not None]
    missed = [r for r in rows if r["pressed_step"] is None]
    return {
        "episodes": len(rows),
        "pressed": len(pressed),
        "press_steps": sorted(r["pressed_step"] for r in pressed),
        "after_press": dict(Counter(r["reason"] for r in pressed)),
        "without_press": dict(Counter(r["reason"] for r in missed)),
        "missed_nearest_cm_median": float(np.median([r["nearest_cm"] for r in missed])) if missed else None,
        "missed_within_cap": sum(r["nearest_cm"] <= CAP_RADIUS_CM for r in missed),
        "successes": sum(r["success"] for r in rows),
    }


def served_policy(client: T2MemClient, noise_seed: int) -> Start:
    """``start`` of an episode on ``client``: Reset, the prefix observed, then the SDK's ``act``."""

    def start(obs: dict[str, Any], info: dict[str, Any]) -> Act:
        client.reset(prompt=obs["prompt"], noise_seed=noise_seed)
        if info["demo"]:
            client.observe_demo(info["demo"])
        return lambda o, _info: client.act(o)

    return start


def measure(
    client: T2MemClient, difficulty: str, seeds: Sequence[int], noise_seed: int
) -> list[dict[str, Any]]:
    """Every seed's ``press_attempt`` with the served policy, a line printed per episode."""
    env = make(TASK, image_size=client.metadata.cameras[0].height)
    start = served_policy(client, noise_seed)
    rows = []
    try:
        for i, seed in enumerate(seeds):
            try:
                rows.append(press_attempt(env, start, seed, difficulty))
            finally:
                client.end()
            r = rows[-1]
            print(
                f"[{i + 1}/{len(seeds)}] seed {seed}: pressed at step {r['pressed_step']}, nearest "
                f"{r['nearest_cm']} cm, {r['reason']}",
                flush=True,
            )
    finally:
        env.close()
    return rows


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_evaluation.button_press", description=__doc__.split("\n")[0]
    )
    p.add_argument("--ckpt", type=Path, required=True)
    p.add_argument("--difficulty", default="easy-continuous", choices=TASKS[TASK].difficulties)
    p.add_argument("--seeds", type=seed_range, required=True, help="FIRST:COUNT")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--server", help="host:port of a running server with this checkpoint")
    p.add_argument(
        "--execution-horizon",
        type=int,
        help="actions the SDK executes per chunk (default: the server's); the write stride stays its own",
    )
    p.add_argument("--out", type=Path, help="write every episode's figures and the summary as JSON")
    args = p.parse_args(argv)
    if args.execution_horizon is not None and args.execution_horizon < 1:
        p.error(f"--execution-horizon: expected >= 1, got {args.execution_horizon}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    server = None if args.server else LocalServer.start(args.ckpt, ["--threads", "1"])
    try:
        address = args.server or server.address("grpc")
        with T2MemClient(address, "grpc", execution_horizon=args.execution_horizon) as client:
            rows = measure(client, args.difficulty, list(args.seeds), args.noise_seed)
    finally:
        if server is not None:
            server.stop()
    s, lift = summary(rows), lift_summary(rows)
    print(
        f"{TASK} {args.difficulty} seeds {args.seeds.start}..{args.seeds.stop - 1}: pressed "
        f"{s['pressed']}/{s['episodes']} (steps {s['press_steps']}); after a press {s['after_press']}; "
        f"without {s['without_press']}, nearest approach median {s['missed_nearest_cm_median']} cm "
        f"({s['missed_within_cap']} within the cap's {CAP_RADIUS_CM:g} cm); expert press height "
        f"{BUTTON_PRESS_HEIGHT * 100:.1f} cm; successes {s['successes']}"
    )
    print(
        f"after the press: the cups settled in {lift['settled']} (steps {lift['ready_steps']}); of "
        f"those, {lift['near_target']} came within {NEAR_CUP_M * 100:g} cm of the prompted cup "
        f"(median nearest {lift['target_nearest_cm_median']} cm), {lift['near_other_only']} only of "
        f"another, {lift['down_at_target']} went down to its knob, {lift['raised_target']} raised it "
        f"1 cm or more; while the cups were held the TCP came within a median "
        f"{lift['waiting_nearest_cup_cm_median']} cm of a cup"
    )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        record = {"ckpt": str(args.ckpt), "summary": s, "after_press": lift, "episodes": rows}
        if args.execution_horizon is not None:
            record["execution_horizon"] = args.execution_horizon
        args.out.write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
