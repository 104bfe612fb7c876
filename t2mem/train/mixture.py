"""Several datasets (tasks) trained as one: sampling by weight, union norm stats, the data record.

``t2mem-train --data DIR[:WEIGHT] --data DIR2[:WEIGHT] ...`` loads each directory
(``t2mem.train.data.load_any``: native or LeRobot) and trains one prompt-conditioned policy on
all of them. Each episode keeps its own prompt (the task text the model is conditioned on).

Sampling. Every row of a batch (a frame in Stage 1, a sequence in Stage 2) first draws its
dataset d with probability ``w_d / sum(w)``, then draws within d as a single dataset would:
Stage 1 uniformly over d's execution frames (a demo-view row: a prefix frame of a random episode
of d; in a dataset whose episodes have no prefix, such as ButtonUnmask, the row stays an execution
frame, whose early steps show the cue there anyway), Stage 2 uniformly over d's episodes. Weights
are all given or all left out; left out, ``w_d`` is d's number of usable episodes, so Stage-2
sequences are uniform over all episodes. Weights are relative (``2`` and ``1`` = ``0.5`` and
``0.25``). With one dataset nothing is drawn for the dataset and every batch is bit-identical to a
single-dataset run (a weight given then changes nothing).

Normalization. The server normalizes with the one ``norm_stats.json`` of its checkpoint (there
are no per-task stats), so the policy of several datasets is trained with the stats of their
union: ``data.compute_norm_stats`` (what ``t2mem-collect`` computes per dataset) over the
execution states and actions of every usable episode of every dataset, unweighted. One dataset
keeps its own stats.

Compatibility. All datasets need the same image size, camera set, state dim and action dim (the
model has one of each); ``combine`` raises ``IncompatibleDataError`` naming the dataset, the field
and both values. A directory given twice is refused.

The record. ``summary()`` is what the resume state stores and compares (one dataset: the
single-dataset summary unchanged; several: each dataset's, in order, with its weight and share);
``records()`` lists every dataset for ``training.json`` with its exact seeds (inclusive runs), and
a run started from another checkpoint (``--init``) records that one's datasets too (``init``), so
``trained_seeds`` of the final checkpoint proves, per task, that no evaluation seed was trained on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from t2mem.normalize import NormStats
from t2mem.train import batches
from t2mem.train.batches import Frame
from t2mem.train.data import DataError, Dataset, Episode, compute_norm_stats, load_any


class IncompatibleDataError(DataError):
    """Datasets that cannot be trained together: ``dataset`` differs from ``reference`` in ``field``."""

    def __init__(self, dataset: Path, reference: Path, field: str, got: Any, expected: Any):
        self.dataset, self.reference, self.field = dataset, reference, field
        self.got, self.expected = got, expected
        super().__init__(
            f"{dataset}: {field} {got!r} differs from {reference}'s {expected!r} (datasets trained "
            "together need the same image size, cameras, state and action dims)"
        )


class SourceError(ValueError):
    """A ``--data`` argument that cannot be parsed (the message names it and what is expected)."""


@dataclass(frozen=True)
class Source:
    """One ``--data`` argument: a dataset directory and its sampling weight (None: not given)."""

    root: Path
    weight: float | None = None


def parse_source(text: str) -> Source:
    """``DIR`` or ``DIR:WEIGHT`` (the part after the last ``:`` is a weight when it is a number).

    A weight must be finite and > 0; ``SourceError`` otherwise.
    """
    head, sep, tail = text.rpartition(":")
    if not sep or not head:
        return Source(Path(text))
    try:
        weight = float(tail)
    except ValueError:
        return Source(Path(text))  # a ':' inside the path, not a weight
    if not math.isfinite(weight) or weight <= 0:
        raise SourceError(f"--data {text!r}: weight {tail!r}: expected a finite number > 0")
    return Source(Path(head), weight)


def load_sources(
    texts: Sequence[str], *, skip_bad: bool = False, feature_map: Any = None
) -> tuple[list[Dataset], list[float] | None]:
    """The datasets of ``--data`` arguments (``load_any`` each) and their weights (None: none given).

    ``feature_map`` applies to the LeRobot datasets among them; given for native ones only it is
    ``load_any``'s error. Weights given to some arguments but not all: ``SourceError``.
    """
    sources = [parse_source(text) for text in texts]
    weighted = [s.weight is not None for s in sources]
    if any(weighted) and not all(weighted):
        raise SourceError(
            "--data: give a weight (DIR:WEIGHT) to every dataset or to none; without: "
            + ", ".join(str(s.root) for s, w in zip(sources, weighted) if not w)
        )
    lerobot = [(s.root / "meta" / "info.json").is_file() for s in sources]
    parts = [
        load_any(s.root, skip_bad=skip_bad, feature_map=feature_map if lr or not any(lerobot) else None)
        for s, lr in zip(sources, lerobot)
    ]
    return parts, ([float(s.weight) for s in sources] if all(weighted) else None)


def _fields(ds: Dataset) -> dict[str, Any]:
    m = ds.manifest
    return {
        "image_size": m.image_size,
        "cameras": sorted(m.cameras),
        "proprio_dim": m.proprio_dim,
        "action_dim": m.action_dim,
    }


def seed_runs(seeds: Sequence[int]) -> list[list[int]]:
    """Sorted distinct seeds as inclusive runs: [0, 1, 2, 5] -> [[0, 2], [5, 5]]."""
    runs: list[list[int]] = []
    for s in sorted(set(int(x) for x in seeds)):
        if runs and s == runs[-1][1] + 1:
            runs[-1][1] = s
        else:
            runs.append([s, s])
    return runs


def dataset_summary(ds: Dataset) -> dict[str, Any]:
    """A dataset as the single-dataset resume state has always recorded it."""
    m = ds.manifest
    seeds = [e.info.seed for e in ds.episodes]
    return {
        "root": str(ds.root),
        "task": m.task,
        "difficulty": m.difficulty,
        "image_size": m.image_size,
        "episodes": len(seeds),
        "seeds": [min(seeds), max(seeds)],
        "steps": sum(e.steps for e in ds.episodes),
    }


class Mixture:
    """Datasets concatenated into one episode list, sampled by weight (module docstring).

    ``episodes`` is the concatenation in the given order (frames and plans index into it);
    ``starts[d]`` is the index of dataset d's first episode.
    """

    def __init__(self, parts: Sequence[Dataset], weights: Sequence[float] | None = None):
        if not parts:
            raise DataError("no datasets")
        if weights is not None and len(weights) != len(parts):
            raise ValueError(f"weights: expected {len(parts)}, got {len(weights)}")
        self.parts = list(parts)
        self.weighted = weights is not None
        counts = [len(p.episodes) for p in self.parts]
        self.weights = tuple(float(w) for w in (weights if weights is not None else counts))
        if not all(math.isfinite(w) and w > 0 for w in self.weights):
            raise ValueError(f"weights: expected finite numbers > 0, got {list(self.weights)}")
        self.episodes: list[Episode] = [e for p in self.parts for e in p.episodes]
        self.starts = tuple(int(s) for s in np.concatenate([[0], np.cumsum(counts)[:-1]]))
        self.counts = tuple(counts)
        if len(self.parts) == 1:
            self.norm_stats: NormStats = self.parts[0].norm_stats
        else:
            self.norm_stats = compute_norm_stats(
                [e.state for e in self.episodes], [e.actions for e in self.episodes]
            )

    @property
    def probabilities(self) -> np.ndarray:
        """float64 [D]: the chance that a batch row comes from each dataset."""
        w = np.asarray(self.weights, np.float64)
        return w / w.sum()

    @property
    def skipped(self) -> list[str]:
        return [s for p in self.parts for s in p.skipped]

    # -- sampling (pure functions of the generator's state) -----------------------------------

    def _draw_parts(self, count: int, rng: np.random.Generator) -> np.ndarray:
        return rng.choice(len(self.parts), size=count, p=self.probabilities)  # int64 [count]

    def sample_episodes(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """``count`` episode indices (int64 [count]): the dataset by weight, then uniform in it."""
        if len(self.parts) == 1:
            return rng.integers(len(self.episodes), size=count)
        d = self._draw_parts(count, rng)
        return np.asarray(self.starts)[d] + rng.integers(np.asarray(self.counts)[d])

    def sample_frames(
        self,
        count: int,
        rng: np.random.Generator,
        demo_view: float = 0.0,
        view_frames: int = 0,
        first_without_prefix: bool = False,
    ) -> list[Frame]:
        """Stage-1 frames: the dataset by weight, then as ``batches.sample_frames`` within it."""
        if len(self.parts) == 1:
            return batches.sample_frames(
                self.episodes, count, rng, demo_view, view_frames, first_without_prefix
            )
        d = self._draw_parts(count, rng)
        steps = [np.array([e.steps for e in p.episodes]) for p in self.parts]
        totals = np.array([int(s.sum()) for s in steps])
        flat = rng.integers(totals[d])  # [count]: a frame within the row's dataset
        frames = []
        for k in range(count):
            part = int(d[k])
            ends = np.cumsum(steps[part])
            local = int(np.searchsorted(ends, flat[k], side="right"))
            first = int(ends[local] - steps[part][local])
            frames.append(Frame(self.starts[part] + local, int(flat[k]) - first, False))
        if demo_view > 0:
            view = rng.random(count) < demo_view
            eps = np.asarray(self.starts)[d] + rng.integers(np.asarray(self.counts)[d])
            frames = batches.first_chunk_views(
                self.episodes, frames, view, eps, rng, view_frames, first_without_prefix
            )
        return frames

    def probe_rows(self, limit: int) -> list[int]:
        """Episodes of the fixed probe batch: each dataset's distinct configurations
        (``distinct_episodes``), taken in turn from the datasets, at most ``limit``."""
        per = [[self.starts[i] + e for e in distinct_episodes(p.episodes)] for i, p in enumerate(self.parts)]
        out: list[int] = []
        for k in range(max(len(x) for x in per)):
            out += [x[k] for x in per if k < len(x)]
        return out[:limit]

    # -- the record ---------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """What a resume compares (see the module docstring); JSON-ready."""
        if len(self.parts) == 1:
            return dataset_summary(self.parts[0])
        shares = self.probabilities
        return {
            "datasets": [
                {
                    **dataset_summary(p),
                    "seed_runs": seed_runs([e.info.seed for e in p.episodes]),
                    "weight": w,
                    "share": float(s),
                }
                for p, w, s in zip(self.parts, self.weights, shares)
            ],
            "weights": "given" if self.weighted else "episodes",
            "episodes": len(self.episodes),
            "steps": sum(e.steps for e in self.episodes),
        }

    def records(self) -> list[dict[str, Any]]:
        """Every dataset trained on, for ``training.json``: where it is, what it holds, its exact
        seeds (``seed_runs``, inclusive), prompts, tail lengths and its share of the batches."""
        out = []
        for p, w, s in zip(self.parts, self.weights, self.probabilities):
            infos = [e.info for e in p.episodes]
            out.append(
                {
                    **dataset_summary(p),
                    **{k: v for k, v in _fields(p).items() if k != "image_size"},
                    "seed_runs": seed_runs([i.seed for i in infos]),
                    "prompts": len({i.prompt for i in infos}),
                    "tail_steps": sorted({i.tail_steps for i in infos}),
                    "skipped": len(p.skipped),
                    "weight": w,
                    "share": float(s),
                }
            )
        return out


def distinct_episodes(episodes: list[Episode]) -> list[int]:
    """Indices of the first episode of each distinct task configuration (manifest ``meta``),
    then the rest: a probe covers every configuration before repeating one."""
    seen: dict[str, int] = {}
    for i, ep in enumerate(episodes):
        seen.setdefault(json.dumps(ep.info.meta, sort_keys=True), i)
    first = sorted(seen.values())
    taken = set(first)
    return first + [i for i in range(len(episodes)) if i not in taken]


def trained_seeds(training_info: dict[str, Any]) -> dict[tuple[str, str], set[int]]:
    """The seeds a checkpoint was trained on, per (task, difficulty), from its ``training.json``,
    including those of the checkpoint it started from (``init``, recursively).

    Exact from ``datasets[].seed_runs``; a record written before those existed (one dataset,
    ``data.seeds`` = [min, max]) gives the whole range, a superset: still a proof that seeds
    outside it were never trained on.
    """
    out: dict[tuple[str, str], set[int]] = {}
    record: dict[str, Any] | None = training_info
    while record is not None:
        listed = record.get("datasets")
        if listed is None:
            listed = [record["data"]]
        for d in listed:
            seeds = out.setdefault((d["task"], d["difficulty"]), set())
            for first, last in d["seed_runs"] if "seed_runs" in d else [d["seeds"]]:
                seeds.update(range(first, last + 1))
        record = record.get("init")
    return out


def checkpoint_trained_seeds(checkpoint_dir: Path) -> tuple[list[Path], dict[tuple[str, str], set[int]]]:
    """A checkpoint directory's training records (``training*.json``, sorted: one per training
    step) and the union of their ``trained_seeds``."""
    records = sorted(Path(checkpoint_dir).glob("training*.json"))
    out: dict[tuple[str, str], set[int]] = {}
    for path in records:
        for key, seeds in trained_seeds(json.loads(path.read_text())).items():
            out.setdefault(key, set()).update(seeds)
    return records, out


def init_record(checkpoint_dir: Path, training_file: str = "training.json") -> dict[str, Any]:
    """What a run started with ``--init`` records of that checkpoint: its path and, from its
    ``training.json`` where it has one, its datasets and its own ``init`` (``datasets`` is empty
    for a checkpoint not trained here, e.g. an imported pi0.5)."""
    path = Path(checkpoint_dir) / training_file
    if not path.is_file():
        return {"checkpoint": str(checkpoint_dir), "datasets": [], "init": None}
    prior = json.loads(path.read_text())
    return {
        "checkpoint": str(checkpoint_dir),
        "datasets": prior.get("datasets", [prior["data"]] if "data" in prior else []),
        "init": prior.get("init"),
    }


def combine(parts: Sequence[Dataset], weights: Sequence[float] | None = None) -> Mixture:
    """A ``Mixture`` of datasets that fit together; ``IncompatibleDataError`` names the first
    dataset and field that differ from the first dataset's, ``DataError`` a directory given twice."""
    seen: dict[Path, Path] = {}
    for p in parts:
        key = Path(p.root).resolve()
        if key in seen:
            raise DataError(f"{p.root}: given twice (as {seen[key]})")
        seen[key] = Path(p.root)
    ref = parts[0] if parts else None
    for p in parts[1:]:
        mine, theirs = _fields(p), _fields(ref)
        for name in mine:
            if mine[name] != theirs[name]:
                raise IncompatibleDataError(Path(p.root), Path(ref.root), name, mine[name], theirs[name])
    return Mixture(parts, weights)
