"""Is the button's place in what the action expert reads? ``python -m t2mem_evaluation.button_probe``.

    python -m t2mem_evaluation.button_probe --ckpt CKPT --data DIR [--out FILE.json]

ButtonUnmask's first chunk must go to the button, which is visible in the step-0 frame; the
model card's localization rows find that it mostly goes to the button's average place. This
diagnostic asks where along the way the button's place is still there. For every episode of a
``t2mem-collect`` ButtonUnmask dataset (``DIR``) it takes the step-0 frame, the episode's button
xy (``meta["layout"]["button"]``, metres) and, per camera of the checkpoint, four kinds of
features of that frame:

* ``pixels``: the image averaged over square cells to 16 x 16 x 3 (no model at all);
* ``vit``: the vision encoder's tokens of that camera, [tokens x VLM width] flattened;
* ``keys L`` / ``values L``: the VLM's layer-L keys / values of those tokens (the prefix KV cache
  the action expert attends to at its layer L), [tokens x KV heads x head dim] flattened;
* ``mean values L``: those values averaged over the camera's tokens, [KV heads x head dim]: what
  an attention spread evenly over the camera would read (an attention that reads the place
  must weigh some tokens above the others).

Each feature set gets a ridge regression to the button xy (``ridge``): fitted on the first 70%
of the episodes, its strength chosen on the next 15% and its error reported on the last 15%,
which neither the fit nor the choice saw; beside it the image-blind error of predicting the fit
split's mean. An error well below the image-blind one means the place is linearly readable
there; if it is readable in the keys and values yet the first chunk does not follow it, what is
missing is downstream of the prefix (the action expert's reading of it, its training), not the
images or the vision encoder. Collect the dataset from seeds the checkpoint never trained on to
keep the whole probe on unseen layouts: the output counts the episodes whose seeds the
checkpoint's training records list (``trained_on``).

Cost: one batched prefix pass per 64 frames and a ridge solve per feature set (dual form where
features outnumber episodes); seconds for 600 episodes of ``tiny``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from t2mem import checkpoint
from t2mem.policy import T2MemPolicy
from t2mem.train.batches import Frame, observation_dict
from t2mem.train.data import DataError, Episode, load_any

FIT, CHOOSE = 0.70, 0.15  # the splits' shares, in episode order; the rest is the test split
STRENGTHS = tuple(10.0**e for e in range(-2, 7))  # the ridge strengths tried
PIXEL_CELLS = 16  # the pixel features: the image averaged to PIXEL_CELLS x PIXEL_CELLS
BATCH = 64  # frames per prefix pass


class ProbeError(ValueError):
    """The data cannot be probed (which episode or field, and what was expected)."""


def button_xy(episodes: Sequence[Episode]) -> np.ndarray:
    """Each episode's button xy from its meta: float64 [E, 2] (metres)."""
    out = []
    for ep in episodes:
        layout = ep.info.meta.get("layout")
        button = layout.get("button") if isinstance(layout, dict) else None
        if not (isinstance(button, list) and len(button) == 2):
            raise ProbeError(
                f"episode seed {ep.info.seed}: expected meta.layout.button = [x, y] (a ButtonUnmask "
                f"episode of t2mem-collect), got {button!r}"
            )
        out.append([float(v) for v in button])
    xy = np.asarray(out, np.float64)
    if not np.isfinite(xy).all():
        raise ProbeError("meta.layout.button: expected finite numbers")
    return xy


def splits(n: int) -> tuple[slice, slice, slice]:
    """Fit, choose and test slices over ``n`` episodes in order (each at least one episode)."""
    fit = max(1, int(round(n * FIT)))
    choose = max(1, int(round(n * CHOOSE)))
    if fit + choose >= n:
        raise ProbeError(f"--data: expected at least 3 episodes for the three splits, got {n}")
    return slice(0, fit), slice(fit, fit + choose), slice(fit + choose, n)


def ridge(x: np.ndarray, y: np.ndarray, fit: slice, choose: slice, test: slice) -> dict[str, float]:
    """Ridge regression of ``y`` [E, T] on features ``x`` [E, F].

    Features are standardized and ``y`` centred with the fit split's statistics (a feature
    constant there becomes 0); the strength in ``STRENGTHS`` with the least RMSE on the choose
    split is kept and its RMSE on the test split reported (``rmse``, in y's units: the root mean
    squared Euclidean error), beside ``blind``: the test RMSE of the fit split's mean. Solved in
    the dual form (E_fit x E_fit) when F > E_fit. FP64. Cost: O(E_fit^2 F) per strength.
    """
    x = np.asarray(x, np.float64)
    mu, sd = x[fit].mean(0), x[fit].std(0)
    varies = sd > 1e-12
    z = (x - mu) / np.where(varies, sd, 1.0) * varies  # a constant feature becomes 0
    y_mean = y[fit].mean(0)
    a, b = z[fit], y[fit] - y_mean
    dual = a.shape[1] > a.shape[0]
    gram = a @ a.T if dual else a.T @ a
    best: tuple[float, float, np.ndarray] | None = None
    for lam in STRENGTHS:
        reg = lam * np.eye(gram.shape[0])
        w = a.T @ np.linalg.solve(gram + reg, b) if dual else np.linalg.solve(gram + reg, a.T @ b)  # [F, T]
        err = _rmse(z[choose] @ w + y_mean, y[choose])
        if best is None or err < best[0]:
            best = (err, lam, w)
    assert best is not None
    _, lam, w = best
    rmse = _rmse(z[test] @ w + y_mean, y[test])
    return {"rmse": rmse, "blind": _rmse(np.broadcast_to(y_mean, y[test].shape), y[test]), "strength": lam}


def _rmse(pred: np.ndarray, y: np.ndarray) -> float:
    return float(math.sqrt(((pred - y) ** 2).sum(1).mean()))


def pixel_features(images: np.ndarray) -> np.ndarray:
    """uint8 [E, S, S, 3] -> float64 [E, 16 * 16 * 3]: each of 16 x 16 square cells averaged
    (S a multiple of 16)."""
    e, s = images.shape[:2]
    if s % PIXEL_CELLS:
        raise ProbeError(f"images: expected a side divisible by {PIXEL_CELLS}, got {s}")
    k = s // PIXEL_CELLS
    return images.reshape(e, PIXEL_CELLS, k, PIXEL_CELLS, k, 3).mean((2, 4)).reshape(e, -1)


def model_features(policy: T2MemPolicy, episodes: Sequence[Episode]) -> dict[str, np.ndarray]:
    """Per camera the ``vit``, ``keys L``, ``values L`` and ``mean values L`` features of each
    episode's step-0 frame (the module docstring), named ``"<kind> <camera>"``: float64 [E, F]."""
    cfg = policy.cfg
    n = cfg.vision.tokens_per_image
    parts: dict[str, list[np.ndarray]] = {}
    with torch.inference_mode():
        for i in range(0, len(episodes), BATCH):
            chunk = episodes[i : i + BATCH]
            obs = policy.prepare([observation_dict(ep, Frame(0, 0, False), ep.info.prompt) for ep in chunk])
            b = obs.batch
            tokens = policy.vision(obs.images.flatten(0, 1)).reshape(b, len(cfg.cameras), n, -1)
            prefix = policy.encode_prefix(obs)
            for c, cam in enumerate(cfg.cameras):
                rows = slice(c * n, (c + 1) * n)  # the camera's prefix tokens (cameras first, in order)
                found = {f"vit {cam}": tokens[:, c]}
                for layer, (k, v) in enumerate(zip(prefix.k, prefix.v)):
                    found[f"keys {layer} {cam}"] = k[:, :, rows]
                    found[f"values {layer} {cam}"] = v[:, :, rows]
                    found[f"mean values {layer} {cam}"] = v[:, :, rows].mean(2)
                for name, t in found.items():
                    parts.setdefault(name, []).append(t.reshape(b, -1).double().numpy())
    return {name: np.concatenate(p) for name, p in parts.items()}


def probe(policy: T2MemPolicy, episodes: Sequence[Episode]) -> dict[str, Any]:
    """Every feature set's ridge figures (``ridge``, in cm) on the episodes' button xy."""
    y = button_xy(episodes)
    fit, choose, test = splits(len(episodes))
    features = {
        f"pixels {cam}": pixel_features(np.stack([ep.images[cam][0] for ep in episodes]))
        for cam in policy.cfg.cameras
    }
    features.update(model_features(policy, episodes))
    rows = []
    for name, x in features.items():
        r = ridge(x, y, fit, choose, test)
        rows.append(
            {
                "features": name,
                "dims": int(x.shape[1]),
                "rmse_cm": r["rmse"] * 100,
                "blind_cm": r["blind"] * 100,
                "strength": r["strength"],
            }
        )
    return {
        "episodes": {"fit": fit.stop, "choose": choose.stop - choose.start, "test": test.stop - test.start},
        "test_seeds": [episodes[test.start].info.seed, episodes[-1].info.seed],
        "rows": rows,
    }


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_evaluation.button_probe", description=__doc__.split("\n")[0]
    )
    p.add_argument("--ckpt", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True, help="a t2mem-collect ButtonUnmask dataset")
    p.add_argument("--out", type=Path, help="write the figures as JSON here")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        policy = checkpoint.load(args.ckpt)
    except (OSError, ValueError, checkpoint.CheckpointError) as e:
        print(f"--ckpt {args.ckpt}: {e}", file=sys.stderr)
        return 2
    try:
        dataset = load_any(args.data)
    except (OSError, DataError) as e:
        print(f"--data {args.data}: {e}", file=sys.stderr)
        return 2
    episodes = dataset.episodes
    missing = sorted({c for ep in episodes for c in policy.cfg.cameras if c not in ep.images})
    if missing:
        print(f"--data {args.data}: expected the checkpoint's cameras, missing {missing}", file=sys.stderr)
        return 2
    try:
        result = probe(policy, episodes)
    except ProbeError as e:
        print(f"--data {args.data}: {e}", file=sys.stderr)
        return 2
    from t2mem_evaluation.cli import held_out

    seeds = [ep.info.seed for ep in episodes]
    held = held_out(args.ckpt, dataset.manifest.task, dataset.manifest.difficulty, seeds)
    result["trained_on"] = len(held["trained_on"])  # of the probe's episodes, by the training records
    e = result["episodes"]
    print(
        f"{args.ckpt}: button xy from the step-0 frame of {sum(e.values())} episodes of {args.data} "
        f"(ridge fit on {e['fit']}, strength chosen on {e['choose']}, RMSE on the last {e['test']}, "
        f"seeds {result['test_seeds'][0]}..{result['test_seeds'][1]}; {result['trained_on']}/{len(seeds)} "
        f"episodes' seeds trained on)"
    )
    for r in result["rows"]:
        print(
            f"  {r['features']:<20} {r['dims']:>5} dims: {r['rmse_cm']:6.2f} cm "
            f"(image-blind {r['blind_cm']:.2f} cm)"
        )
    if args.out is not None:
        args.out.write_text(
            json.dumps({"ckpt": str(args.ckpt), "data": str(args.data), **result}, indent=1) + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
