"""Is the cue in the fast state, and in what the action expert reads? ``t2mem_evaluation.cue_probe``.

    python -m t2mem_evaluation.cue_probe --ckpt CKPT --data DIR [--at 0 --at 32 --at 64] [--out FILE.json]

A cup task is solved when the chunk planned after the cups have covered the cubes goes to the
prompted colour's cup, which only the memory can tell. ``t2mem_evaluation.cup_choice`` says which
cup a policy lifted; this diagnostic asks where the cue is lost: in the writes (the fast state
does not hold which colour stands where) or in the read-out (it holds it, but what the action
expert reads at the decision does not carry it).

For every episode of a ``t2mem-collect`` dataset of a cup task (``DIR``: the expert's frames, as
training sees them), the fast state goes from W0 through the SDK's default write schedule (the
prefix frames ``8, 24, 40, ...`` of a demonstration, then execution frames ``t % 16 == 0``, each a
read-then-write of that frame). At each query step ``t`` (``--at``; an episode shorter than
``t`` is left out of that query), before that step's write, four kinds of features:

* ``pixels``: step ``t``'s front image averaged to 16 x 16 cells (no model: what the frame alone
  shows; once the cups cover the cubes, nothing of the cue);
* ``state L``: layer L's fast weights minus W0 (w1, b1, w2, b2 flattened): what the writes put
  there;
* ``readout L``: the values of the interface tokens at expert layer L that the action tokens
  attend to, [KV heads x interface tokens x head dim], computed from step ``t``'s frame with the
  written state;
* ``readout L at W0``: the same with the state reset to W0 (what the read-out carries without
  the memory).

Two labels per episode from its layout (``meta.layout``; places along x once the cups settled,
``t2mem_evaluation.cup_choice.settled_places``): ``target place``, the place of the prompted
cup (3 classes), and ``colour at place``, which colour stands at each place (3 groups of 3). Each
feature set gets a linear classifier (``t2mem_evaluation.linear_probe.classify``: fit on the first
70% of the episodes, strength on the next 15%, accuracy on the last 15%) beside the accuracy of the
fit split's most frequent class (``blind``, about 1/3).

Reading: ``state`` well above blind means the writes keep the binding; ``readout`` above its
``at W0`` row means the memory's read carries the target to the action expert; a ``readout`` near
blind with a ``state`` far above it puts the loss between the two (the read query, the
read-out); a ``state`` near blind puts it in the writes. Collect ``DIR`` from seeds the checkpoint
never trained on to keep the probe on unseen layouts (``trained_on`` counts the others).

Cost: one prefix and interface pass per written or queried frame (batched over episodes, 64 at a
time; the writes are replayed for each query step) and a ridge solve per feature set in the dual
form (E_fit x E_fit): 600 ButtonUnmask episodes at three query steps took 5 min 4 s (2 min 18 s
of CPU) on a 2-core machine beside a training job.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from t2mem.memory import FastState
from t2mem.policy import T2MemPolicy
from t2mem.train.batches import Frame, observation_dict
from t2mem.train.data import Episode
from t2mem_client.schedule import Horizons, demo_frames
from t2mem_client.tasks.cups import CUP_COLORS
from t2mem_evaluation.button_probe import pixel_features
from t2mem_evaluation.cup_choice import settled_places
from t2mem_evaluation.linear_probe import ProbeError, classify, run_probe, splits, write_record

BATCH = 64  # episodes per pass
DEFAULT_AT = (0, 32, 64)


def labels(episodes: Sequence[Episode]) -> tuple[np.ndarray, np.ndarray]:
    """Per episode the prompted cup's settled place [E, 1] and the colour index (``CUP_COLORS``)
    at each place [E, cups], from ``meta.layout``: int64."""
    target, colours = [], []
    for ep in episodes:
        layout = ep.info.meta.get("layout")
        try:
            slots, swaps = layout["slots"], layout["swaps"]
            names, cup = layout["colors"], int(layout["target_cup"])
            places = settled_places(slots, swaps)
            at_place = [0] * len(places)
            for c, p in enumerate(places):
                at_place[p] = CUP_COLORS.index(names[c])
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise ProbeError(
                f"episode seed {ep.info.seed}: expected meta.layout with slots, swaps, colors and "
                f"target_cup (a cup task's episode of t2mem-collect), got {layout!r} ({e})"
            ) from None
        target.append([places[cup]])
        colours.append(at_place)
    if len({len(c) for c in colours}) != 1:
        raise ProbeError("meta.layout.slots: expected the same number of cups in every episode")
    return np.asarray(target, np.int64), np.asarray(colours, np.int64)


def state_features(states: Sequence[FastState], w0: Sequence[FastState]) -> list[torch.Tensor]:
    """Per layer, each row's fast weights minus W0, flattened: FP32 [B, H * (2 d h + h + d)]."""
    out = []
    for s, z in zip(states, w0):
        parts = [(a - b).flatten(1) for a, b in zip(s, z)]  # w1, b1, w2, b2 (W0 broadcasts its 1)
        out.append(torch.cat(parts, 1))
    return out


def written_states(
    policy: T2MemPolicy, chunk: Sequence[Episode], until: int, horizons: Horizons
) -> list[FastState]:
    """The fast states of ``chunk``'s episodes after the prefix writes and the execution writes of
    steps ``t < until`` (``t % write_stride == 0``); an episode without a frame writes nothing."""
    b = len(chunk)
    states = policy.new_state(b)
    stride = horizons.write_stride
    frames: list[list[Frame | None]] = []
    prefix = [demo_frames(ep.info.demo_frames, stride) for ep in chunk]
    for i in range(max((len(p) for p in prefix), default=0)):
        frames.append([Frame(0, p[i], True) if i < len(p) else None for p in prefix])
    for t in range(0, until, stride):
        frames.append([Frame(0, t, False) if t < ep.info.steps else None for ep in chunk])
    for row in frames:
        mask = torch.tensor([f is not None for f in row])
        obs = [observation_dict(ep, f or Frame(0, 0, False), ep.info.prompt) for ep, f in zip(chunk, row)]
        states = policy.observe(policy.prepare(obs), states, mask=mask).states
    return states


def query_features(policy: T2MemPolicy, episodes: Sequence[Episode], t: int) -> dict[str, np.ndarray]:
    """The module docstring's features at query step ``t``: name -> float64 [E, F]."""
    horizons = Horizons()
    parts: dict[str, list[np.ndarray]] = {}
    with torch.inference_mode():
        w0 = policy.init_states()
        for i in range(0, len(episodes), BATCH):
            chunk = episodes[i : i + BATCH]
            states = written_states(policy, chunk, t, horizons)
            obs = policy.prepare([observation_dict(ep, Frame(0, t, False), ep.info.prompt) for ep in chunk])
            prefix = policy.encode_prefix(obs)
            found = {}
            for layer, x in enumerate(state_features(states, w0)):
                found[f"state {layer}"] = x
            for name, s in (("", states), (" at W0", policy.new_state(len(chunk)))):
                iface = policy.run_interface(prefix, s)
                for layer, v in enumerate(iface.v):
                    found[f"readout {layer}{name}"] = v.flatten(1)
            for name, x in found.items():
                parts.setdefault(name, []).append(x.double().numpy())
    features = {"pixels": pixel_features(np.stack([ep.images["front"][t] for ep in episodes]))}
    features.update({name: np.concatenate(p) for name, p in parts.items()})
    return features


def probe(policy: T2MemPolicy, episodes: Sequence[Episode], at: Sequence[int]) -> dict[str, Any]:
    """Every query step's feature sets, each classified on both labels (accuracy on the test split)."""
    labels(episodes)  # every episode's layout, before any pass
    rows, queries = [], []
    for t in at:
        kept = [ep for ep in episodes if ep.info.steps > t]
        fit, choose, test = splits(len(kept))
        target, colours = labels(kept)
        cups = colours.shape[1]
        queries.append(
            {
                "at": t,
                "episodes": len(kept),
                "test": test.stop - test.start,
                "test_seeds": [kept[test.start].info.seed, kept[-1].info.seed],
            }
        )
        for name, x in query_features(policy, kept, t).items():
            for label, y in (("target place", target), ("colour at place", colours)):
                r = classify(x, y, cups, fit, choose, test)
                rows.append({"at": t, "features": name, "label": label, "dims": int(x.shape[1]), **r})
    return {"queries": queries, "rows": rows}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_evaluation.cue_probe", description=__doc__.split("\n")[0]
    )
    p.add_argument("--ckpt", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True, help="a t2mem-collect dataset of a cup task")
    p.add_argument(
        "--at",
        type=int,
        action="append",
        help=f"query step (execution step, before its write), repeatable; default {list(DEFAULT_AT)}",
    )
    p.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = p.parse_args(argv)
    args.at = args.at or list(DEFAULT_AT)
    if any(t < 0 for t in args.at):
        p.error(f"--at: expected execution steps >= 0, got {args.at}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)

    def check(policy: T2MemPolicy) -> None:
        if not policy.memory_on:
            raise ProbeError(
                f"--ckpt {args.ckpt}: expected a checkpoint with its memory on (nothing is written)"
            )
        if "front" not in policy.cfg.cameras:
            raise ProbeError(f"--ckpt {args.ckpt}: expected a front camera, got {list(policy.cfg.cameras)}")

    try:
        result, dataset = run_probe(args.ckpt, args.data, lambda p, eps: probe(p, eps, args.at), check)
    except ProbeError as e:
        print(e, file=sys.stderr)
        return 2
    m = dataset.manifest
    print(
        f"{args.ckpt}: the cue in {len(dataset.episodes)} episodes of {args.data} ({m.task} {m.difficulty}; "
        f"{result['trained_on']}/{len(dataset.episodes)} episodes' seeds trained on); "
        "test accuracy (blind: the fit split's most frequent class)"
    )
    for q in result["queries"]:
        print(f"step {q['at']}: {q['episodes']} episodes, tested on {q['test']}")
        for r in (r for r in result["rows"] if r["at"] == q["at"]):
            print(
                f"  {r['features']:<16} {r['label']:<16} {r['dims']:>6} dims: "
                f"{100 * r['accuracy']:5.1f}% (blind {100 * r['blind']:.1f}%)"
            )
    write_record(args.out, args.ckpt, args.data, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
