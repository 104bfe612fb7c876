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
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from t2mem.policy import T2MemPolicy
from t2mem.train.batches import Frame, observation_dict
from t2mem.train.data import Episode
from t2mem_evaluation.linear_probe import ProbeError, ridge, run_probe, splits, write_record

PIXEL_CELLS = 16  # the pixel features: the image averaged to PIXEL_CELLS x PIXEL_CELLS
BATCH = 64  # frames per prefix pass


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
        result, dataset = run_probe(args.ckpt, args.data, probe)
    except ProbeError as e:
        print(e, file=sys.stderr)
        return 2
    e = result["episodes"]
    print(
        f"{args.ckpt}: button xy from the step-0 frame of {sum(e.values())} episodes of {args.data} "
        f"(ridge fit on {e['fit']}, strength chosen on {e['choose']}, RMSE on the last {e['test']}, "
        f"seeds {result['test_seeds'][0]}..{result['test_seeds'][1]}; {result['trained_on']}/"
        f"{len(dataset.episodes)} episodes' seeds trained on)"
    )
    for r in result["rows"]:
        print(
            f"  {r['features']:<20} {r['dims']:>5} dims: {r['rmse_cm']:6.2f} cm "
            f"(image-blind {r['blind_cm']:.2f} cm)"
        )
    write_record(args.out, args.ckpt, args.data, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
