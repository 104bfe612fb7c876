"""Linear probes of a model's features: ridge regression and classification on ordered splits.

The probes of ``t2mem_evaluation.button_probe`` (the button's place in the prefix) and
``t2mem_evaluation.cue_probe`` (the cue in the fast state) share this: the rows are episodes in
order, fitted on the first 70%, the ridge strength chosen on the next 15% and the figure reported
on the last 15%, which neither the fit nor the choice saw; and the inputs they read (a
checkpoint, a dataset of episodes with its cameras) and the record they write.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from t2mem import checkpoint
from t2mem.policy import T2MemPolicy
from t2mem.train.data import DataError, Dataset, Episode, load_any

FIT, CHOOSE = 0.70, 0.15  # the splits' shares, in episode order; the rest is the test split
STRENGTHS = tuple(10.0**e for e in range(-2, 7))  # the ridge strengths tried


class ProbeError(ValueError):
    """The data cannot be probed (which episode or field, and what was expected)."""


def splits(n: int) -> tuple[slice, slice, slice]:
    """Fit, choose and test slices over ``n`` episodes in order (each at least one episode)."""
    fit = max(1, int(round(n * FIT)))
    choose = max(1, int(round(n * CHOOSE)))
    if fit + choose >= n:
        raise ProbeError(f"--data: expected at least 3 episodes for the three splits, got {n}")
    return slice(0, fit), slice(fit, fit + choose), slice(fit + choose, n)


def ridge_predict(
    x: np.ndarray, y: np.ndarray, fit: slice, choose: slice, error: Callable[[np.ndarray, np.ndarray], float]
) -> tuple[np.ndarray, float]:
    """Ridge predictions of ``y`` [E, T] from features ``x`` [E, F] for every row, and the strength.

    Features are standardized and ``y`` centred with the fit split's statistics (a feature
    constant there becomes 0); of ``STRENGTHS`` the one whose predictions have the least
    ``error(pred, y)`` on the choose split is kept. Solved in the dual form (E_fit x E_fit) when
    F > E_fit. FP64. Cost: O(E_fit^2 F) per strength.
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
        pred = z @ w + y_mean
        err = error(pred[choose], y[choose])
        if best is None or err < best[0]:
            best = (err, lam, pred)
    assert best is not None
    return best[2], best[1]


def rmse(pred: np.ndarray, y: np.ndarray) -> float:
    """Root mean squared Euclidean error over rows."""
    return float(math.sqrt(((pred - y) ** 2).sum(1).mean()))


def ridge(x: np.ndarray, y: np.ndarray, fit: slice, choose: slice, test: slice) -> dict[str, float]:
    """Ridge regression (``ridge_predict``, strength by RMSE): ``rmse`` on the test split (in y's
    units), beside ``blind``, the test RMSE of the fit split's mean, and the ``strength``."""
    pred, lam = ridge_predict(x, y, fit, choose, rmse)
    blind = rmse(np.broadcast_to(y[fit].mean(0), y[test].shape), y[test])
    return {"rmse": rmse(pred[test], y[test]), "blind": blind, "strength": lam}


def classify(
    x: np.ndarray, labels: np.ndarray, classes: int, fit: slice, choose: slice, test: slice
) -> dict[str, float]:
    """Linear classification of int ``labels`` [E, G] (G groups of ``classes`` classes each) by
    ridge regression to their one-hot codes and the argmax per group, strength by accuracy.

    ``accuracy``: the test split's mean over rows and groups; ``blind``: that of the fit split's
    most frequent class per group (what a probe that ignores the features gets)."""
    labels = np.asarray(labels, np.int64)
    e, g = labels.shape
    onehot = np.zeros((e, g * classes))
    onehot[np.arange(e)[:, None], np.arange(g) * classes + labels] = 1.0

    def argmax(pred: np.ndarray) -> np.ndarray:
        return pred.reshape(len(pred), g, classes).argmax(2)

    def error(pred: np.ndarray, y: np.ndarray) -> float:
        return float((argmax(pred) != argmax(y)).mean())

    pred, lam = ridge_predict(x, onehot, fit, choose, error)
    modal = np.array([np.bincount(labels[fit, j], minlength=classes).argmax() for j in range(g)])
    return {
        "accuracy": float((argmax(pred[test]) == labels[test]).mean()),
        "blind": float((labels[test] == modal).mean()),
        "strength": lam,
    }


def load_inputs(ckpt: Path, data: Path) -> tuple[T2MemPolicy, Dataset]:
    """The checkpoint and the dataset a probe reads; ``ProbeError`` naming the flag when either
    cannot be read or the dataset lacks one of the checkpoint's cameras."""
    try:
        policy = checkpoint.load(ckpt)
    except (OSError, ValueError, checkpoint.CheckpointError) as e:
        raise ProbeError(f"--ckpt {ckpt}: {e}") from None
    try:
        dataset = load_any(data)
    except (OSError, DataError) as e:
        raise ProbeError(f"--data {data}: {e}") from None
    missing = sorted({c for ep in dataset.episodes for c in policy.cfg.cameras if c not in ep.images})
    if missing:
        raise ProbeError(f"--data {data}: expected the checkpoint's cameras, missing {missing}")
    return policy, dataset


def run_probe(
    ckpt: Path,
    data: Path,
    measure: Callable[[T2MemPolicy, Sequence[Episode]], dict[str, Any]],
    check_policy: Callable[[T2MemPolicy], None] | None = None,
) -> tuple[dict[str, Any], Dataset]:
    """``measure`` on the checkpoint and the dataset's episodes, with ``trained_on`` added.

    ``ProbeError`` names the flag: the inputs' (``load_inputs``), ``check_policy``'s (it raises
    ``ProbeError`` naming ``--ckpt``), and ``measure``'s, prefixed with ``--data``."""
    policy, dataset = load_inputs(ckpt, data)
    if check_policy is not None:
        check_policy(policy)
    try:
        result = measure(policy, dataset.episodes)
    except ProbeError as e:
        raise ProbeError(f"--data {data}: {e}") from None
    result["trained_on"] = trained_on(ckpt, dataset)  # of the probe's episodes, by the training records
    return result, dataset


def trained_on(ckpt: Path, dataset: Dataset) -> int:
    """How many of the dataset's episodes have seeds the checkpoint's training records list."""
    from t2mem_evaluation.cli import held_out

    seeds = [ep.info.seed for ep in dataset.episodes]
    return len(held_out(ckpt, dataset.manifest.task, dataset.manifest.difficulty, seeds)["trained_on"])


def write_record(out: Path | None, ckpt: Path, data: Path, result: dict[str, Any]) -> None:
    """The probe's figures as JSON at ``out`` (nothing when None), with the paths it read."""
    if out is not None:
        out.write_text(json.dumps({"ckpt": str(ckpt), "data": str(data), **result}, indent=1) + "\n")
