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
* ``reason``: the episode's outcome, as ``t2mem-eval`` reports it.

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
from t2mem_client.tasks.expert import BUTTON_PRESS_HEIGHT
from t2mem_evaluation.localization import seed_range

TASK = "ButtonUnmask"
NEAR_M = 0.03  # within this xy distance of the cap's centre the descent counts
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
    while True:
        obs, _, terminated, truncated, info = env.step(act(obs, info))
        steps += 1
        if pressed is None:
            tcp = env.gripper_state()
            distance = float(np.linalg.norm(tcp[:2] - button))
            nearest = min(nearest, distance)
            if distance <= NEAR_M and tcp[2] < lowest:
                lowest, opening = float(tcp[2]), float(tcp[4])
            if env.button_press_started():
                pressed = steps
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
    p.add_argument("--out", type=Path, help="write every episode's figures and the summary as JSON")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    server = None if args.server else LocalServer.start(args.ckpt, ["--threads", "1"])
    try:
        with T2MemClient(args.server or server.address("grpc"), "grpc") as client:
            rows = measure(client, args.difficulty, list(args.seeds), args.noise_seed)
    finally:
        if server is not None:
            server.stop()
    s = summary(rows)
    print(
        f"{TASK} {args.difficulty} seeds {args.seeds.start}..{args.seeds.stop - 1}: pressed "
        f"{s['pressed']}/{s['episodes']} (steps {s['press_steps']}); after a press {s['after_press']}; "
        f"without {s['without_press']}, nearest approach median {s['missed_nearest_cm_median']} cm "
        f"({s['missed_within_cap']} within the cap's {CAP_RADIUS_CM:g} cm); expert press height "
        f"{BUTTON_PRESS_HEIGHT * 100:.1f} cm; successes {s['successes']}"
    )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"ckpt": str(args.ckpt), "summary": s, "episodes": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
