"""The on-disk episode format: a manifest, one compressed npz per episode, normalization stats.

    DIR/
      manifest.json        {"format": "t2mem-episodes", "version": 1, "task": "VideoUnmask",
                            "difficulty": "easy", "image_size": 64, "cameras": ["front", "wrist"],
                            "proprio_dim": 5, "action_dim": 5,
                            "episodes": [EpisodeInfo.to_dict(), ...]}       (sorted by seed)
      norm_stats.json      t2mem.normalize format (mean_std over execution states and actions)
      episodes/seed-000000.npz

One episode file holds plain arrays only (``np.load(..., allow_pickle=False)``; S = image size,
Td demonstration-prefix frames, T execution steps):

    demo_front, demo_wrist   uint8 [Td,S,S,3]   the video prefix (frame i: after i prefix steps)
    demo_state               float32 [Td,P]
    front, wrist             uint8 [T,S,S,3]    execution observation t (before action t)
    state                    float32 [T,P]
    actions                  float32 [T,A]      the expert's action at step t
    tail_actions             float32 [K,A]      optional: the expert's plan continued past a
                                                successful end (K = ``tail_steps``; no observations)

The tail exists because a task ends the moment its success predicate first holds: without it the
last chunks' targets stop the step the threshold is first crossed, and a policy that imitates
them lands just short. The tail supervises the rest of the planned motion
(finishing the lift, holding) as chunk targets; frames are still only the T execution steps.

A manifest entry (``EpisodeInfo``) names the file, its size and SHA-256, the seed, prompt,
lengths, the expert's outcome and task metadata (e.g. colours, target cup). ``verify`` checks
every file against its entry (missing, truncated, wrong hash, wrong shapes); ``load`` refuses a
dataset with problems unless told to skip them, and then lists what it skipped.

``load_any`` also takes a LeRobotDataset v3.0 directory (one with ``meta/info.json``; see
``t2mem.train.lerobot``), read into the same ``Dataset``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from t2mem import jsondoc
from t2mem.normalize import MAX_ABS, FieldStats, NormStats, NormStatsError

FORMAT = "t2mem-episodes"
VERSION = 1
MANIFEST = "manifest.json"
NORM_FILE = "norm_stats.json"
EPISODE_DIR = "episodes"
STD_FLOOR = 1e-2  # near-constant dims (e.g. yaw in VideoUnmask) are not blown up by normalization
MAX_JSON_BYTES = 64 * 2**20  # manifest.json (about 500 bytes an episode), norm_stats.json


class DataError(ValueError):
    """A dataset that cannot be used as it is; the message names the file and what is wrong."""


def path_inside(root: Path, rel: str, what: str, error: type[DataError] = DataError) -> Path:
    """``root / rel``, refused (``error``) unless it stays inside ``root``: ``rel`` relative with no
    ".." part, and the file it names (links followed) inside ``root`` (links followed) too."""
    parts = Path(rel).parts
    if Path(rel).is_absolute() or ".." in parts:
        raise error(f"{root}: {what}: expected a path inside the dataset, got {rel!r}")
    path = Path(root) / rel
    real, real_root = os.path.realpath(path), os.path.realpath(root)
    if os.path.commonpath([real, real_root]) != real_root:
        raise error(f"{path}: {what}: expected a file inside the dataset {real_root}, got a link to {real}")
    return path


def finite_rows(x: np.ndarray, what: str, error: type[DataError] = DataError, unit: str = "frame") -> None:
    """Every value of x [N,D] finite and within +-MAX_ABS (``t2mem.normalize``: the norm stats of
    such values stay loadable); else ``error`` naming the first bad row (``unit`` i) and column."""
    bad = ~(np.isfinite(x) & (np.abs(x) <= MAX_ABS))
    if bad.any():
        i, j = (int(v[0]) for v in np.nonzero(bad.reshape(len(x), -1)))
        value = x.reshape(len(x), -1)[i, j].item()
        raise error(
            f"{what}: {unit} {i}: expected finite values within +-{MAX_ABS:g}, got {value:g} at [{j}]"
        )


def read_json(path: Path, error: type[DataError] = DataError) -> Any:
    """The JSON document in ``path`` (``t2mem.jsondoc``'s bounds), failures as ``error``."""
    try:
        return jsondoc.read(path, max_bytes=MAX_JSON_BYTES)
    except jsondoc.DocumentError as err:
        raise error(f"{path}: {err}") from None
    except OSError as err:
        raise error(f"{path}: unreadable ({err})") from None


@dataclass
class Episode:
    """One episode's arrays (see the module docstring for shapes) and its manifest entry."""

    demo_images: dict[str, np.ndarray]  # camera -> uint8 [Td,S,S,3]
    demo_state: np.ndarray  # float32 [Td,P]
    images: dict[str, np.ndarray]  # camera -> uint8 [T,S,S,3]
    state: np.ndarray  # float32 [T,P]
    actions: np.ndarray  # float32 [T,A]
    info: EpisodeInfo
    tail_actions: np.ndarray | None = None  # float32 [K,A]: the plan past the end (chunk targets only)

    @cached_property
    def targets(self) -> np.ndarray:
        """Every supervised action: execution steps then the tail, float32 [T+K,A] (formed once)."""
        if self.tail_actions is None or not len(self.tail_actions):
            return self.actions
        return np.concatenate([self.actions, self.tail_actions])

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def demo_frames(self) -> int:
        return int(self.demo_state.shape[0])


@dataclass(frozen=True)
class EpisodeInfo:
    """A manifest entry."""

    seed: int
    file: str  # relative to the dataset directory
    bytes: int
    sha256: str
    prompt: str
    demo_frames: int
    steps: int
    success: bool
    reason: str
    meta: dict[str, Any] = field(default_factory=dict)
    tail_steps: int = 0  # actions of the expert's plan recorded past the end (``tail_actions``)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeInfo:
        return cls(**d)


@dataclass
class Manifest:
    task: str
    difficulty: str
    image_size: int
    cameras: tuple[str, ...]
    proprio_dim: int
    action_dim: int
    episodes: list[EpisodeInfo] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "task": self.task,
            "difficulty": self.difficulty,
            "image_size": self.image_size,
            "cameras": list(self.cameras),
            "proprio_dim": self.proprio_dim,
            "action_dim": self.action_dim,
            "episodes": [e.to_dict() for e in sorted(self.episodes, key=lambda e: e.seed)],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> Manifest:
        if not isinstance(d, dict):
            raise DataError(f"{where}: expected a JSON object, got {type(d).__name__}")
        if d.get("format") != FORMAT or d.get("version") != VERSION:
            raise DataError(
                f"{where}: format/version: expected {FORMAT!r} v{VERSION}, "
                f"got {d.get('format')!r} v{d.get('version')!r}"
            )
        try:
            return cls(
                task=d["task"],
                difficulty=d["difficulty"],
                image_size=int(d["image_size"]),
                cameras=tuple(d["cameras"]),
                proprio_dim=int(d["proprio_dim"]),
                action_dim=int(d["action_dim"]),
                episodes=[EpisodeInfo.from_dict(e) for e in d["episodes"]],
            )
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"{where}: malformed manifest ({type(err).__name__}: {err})") from None

    def same_kind(self, other: Manifest) -> bool:
        """Whether two manifests describe the same task, difficulty, image size and dims."""
        keys = ("task", "difficulty", "image_size", "cameras", "proprio_dim", "action_dim")
        return all(getattr(self, k) == getattr(other, k) for k in keys)


# ---------------------------------------------------------------------------------------------
# Writing


def _atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def episode_file(seed: int) -> str:
    return f"{EPISODE_DIR}/seed-{seed:06d}.npz"


def write_episode(
    root: Path,
    seed: int,
    demo: Sequence[dict[str, Any]],
    frames: Sequence[dict[str, Any]],
    actions: Sequence[np.ndarray],
    *,
    cameras: Sequence[str],
    success: bool,
    reason: str,
    meta: dict[str, Any] | None = None,
    tail_actions: Sequence[np.ndarray] = (),
) -> EpisodeInfo:
    """Write one episode (observation dicts as the tasks produce them) and return its entry.

    ``frames[t]`` is the observation before ``actions[t]``; both have T entries. The file is
    written under a temporary name and renamed into place. ``tail_actions``: the expert's plan
    past a successful end (chunk targets without observations).
    """
    if len(frames) != len(actions) or not frames:
        raise ValueError(f"frames/actions: expected the same number (>= 1), got {len(frames)}/{len(actions)}")
    arrays: dict[str, np.ndarray] = {}
    for prefix, obs in (("demo_", demo), ("", frames)):
        for cam in cameras:
            if obs:
                arrays[f"{prefix}{cam}"] = np.stack([o["images"][cam] for o in obs]).astype(np.uint8)
            else:
                size = frames[0]["images"][cam].shape
                arrays[f"{prefix}{cam}"] = np.zeros((0, *size), dtype=np.uint8)
        dim = len(frames[0]["state"])
        arrays[f"{prefix}state"] = (
            np.stack([np.asarray(o["state"], np.float32) for o in obs])
            if obs
            else np.zeros((0, dim), np.float32)
        )
    arrays["actions"] = np.stack([np.asarray(a, np.float32) for a in actions])
    if len(tail_actions):
        arrays["tail_actions"] = np.stack([np.asarray(a, np.float32) for a in tail_actions])
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    data = buf.getvalue()
    rel = episode_file(seed)
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_bytes(path, data)
    return EpisodeInfo(
        seed=int(seed),
        file=rel,
        bytes=len(data),
        sha256=hashlib.sha256(data).hexdigest(),
        prompt=str(frames[0]["prompt"]),
        demo_frames=len(demo),
        steps=len(frames),
        success=bool(success),
        reason=str(reason),
        meta=dict(meta or {}),
        tail_steps=len(tail_actions),
    )


def write_manifest(root: Path, manifest: Manifest) -> None:
    _atomic_bytes(root / MANIFEST, (json.dumps(manifest.to_dict(), indent=1) + "\n").encode())


def write_norm_stats(root: Path, stats: NormStats) -> None:
    _atomic_bytes(root / NORM_FILE, (json.dumps(stats.to_dict(), indent=2) + "\n").encode())


# ---------------------------------------------------------------------------------------------
# Reading and verification


def read_manifest(root: Path) -> Manifest:
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DataError(f"{path}: missing (not a dataset written by t2mem-collect)")
    return Manifest.from_dict(read_json(path), str(path))


def read_episode(root: Path, info: EpisodeInfo, manifest: Manifest) -> Episode:
    """Load and check one episode file against its entry; raises ``DataError`` naming the problem."""
    if not isinstance(info.file, str):
        raise DataError(
            f"{Path(root) / MANIFEST}: seed {info.seed}: file: expected a path, got {info.file!r}"
        )
    path = path_inside(Path(root), info.file, f"episode file of seed {info.seed}")
    if not path.is_file():
        raise DataError(f"{path}: missing")
    data = path.read_bytes()
    if len(data) != info.bytes:
        raise DataError(f"{path}: expected {info.bytes} bytes, got {len(data)} (truncated?)")
    if hashlib.sha256(data).hexdigest() != info.sha256:
        raise DataError(f"{path}: SHA-256 does not match the manifest (corrupt or replaced)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise DataError(f"{path}: unreadable npz ({err})") from None
    s, p, a = manifest.image_size, manifest.proprio_dim, manifest.action_dim
    expect = {"demo_state": (info.demo_frames, p), "state": (info.steps, p), "actions": (info.steps, a)}
    if info.tail_steps:
        expect["tail_actions"] = (info.tail_steps, a)
    for cam in manifest.cameras:
        expect[f"demo_{cam}"] = (info.demo_frames, s, s, 3)
        expect[cam] = (info.steps, s, s, 3)
    for key, shape in expect.items():
        if key not in arrays:
            raise DataError(f"{path}: array {key!r} missing")
        if arrays[key].shape != shape:
            got = list(arrays[key].shape)
            raise DataError(f"{path}: array {key!r}: expected shape {list(shape)}, got {got}")
        want = "uint8" if len(shape) == 4 else "float32"
        if arrays[key].dtype != np.dtype(want):
            raise DataError(f"{path}: array {key!r}: expected {want} values, got {arrays[key].dtype}")
    for key in ("demo_state", "state", "actions", "tail_actions"):
        if key in expect:
            finite_rows(
                arrays[key].astype(np.float64),
                f"{path}: array {key!r}",
                unit="row" if key == "tail_actions" else "frame",
            )
    return Episode(
        demo_images={c: arrays[f"demo_{c}"] for c in manifest.cameras},
        demo_state=arrays["demo_state"].astype(np.float32),
        images={c: arrays[c] for c in manifest.cameras},
        state=arrays["state"].astype(np.float32),
        actions=arrays["actions"].astype(np.float32),
        info=info,
        tail_actions=arrays["tail_actions"].astype(np.float32) if info.tail_steps else None,
    )


@dataclass
class Dataset:
    root: Path
    manifest: Manifest
    episodes: list[Episode]
    norm_stats: NormStats
    skipped: list[str]  # problems of the episodes left out (``load(skip_bad=True)``)


def verify(root: Path) -> tuple[Manifest, list[EpisodeInfo], list[str]]:
    """(manifest, entries whose files check out, one message per bad entry)."""
    manifest = read_manifest(root)
    good, problems = [], []
    for info in manifest.episodes:
        try:
            read_episode(root, info, manifest)
        except DataError as err:
            problems.append(str(err))
            continue
        good.append(info)
    return manifest, good, problems


def load(root: str | Path, *, skip_bad: bool = False) -> Dataset:
    """Every episode in memory, plus the dataset's norm stats.

    A bad file raises ``DataError`` listing all problems; ``skip_bad`` leaves those episodes out
    instead (they are listed in ``Dataset.skipped``). Failed expert episodes are never used.
    """
    root = Path(root)
    manifest = read_manifest(root)
    episodes, problems = [], []
    for info in manifest.episodes:
        if not info.success:
            problems.append(f"{root / info.file}: the expert did not succeed ({info.reason})")
            continue
        try:
            episodes.append(read_episode(root, info, manifest))
        except DataError as err:
            problems.append(str(err))
    if problems and not skip_bad:
        raise DataError(f"{root}: {len(problems)} bad episode(s):\n  " + "\n  ".join(problems))
    if not episodes:
        raise DataError(f"{root}: no usable episodes")
    norm_path = root / NORM_FILE
    if not norm_path.is_file():
        raise DataError(f"{norm_path}: missing (run t2mem-collect again to finish the dataset)")
    try:
        stats = NormStats.from_dict(read_json(norm_path), manifest.proprio_dim, manifest.action_dim)
    except NormStatsError as err:
        raise DataError(f"{norm_path}: {err}") from None
    return Dataset(root, manifest, episodes, stats, problems)


def load_any(root: str | Path, *, skip_bad: bool = False, feature_map: Any = None) -> Dataset:
    """``load`` for a native dataset, ``t2mem.train.lerobot.load`` for a LeRobotDataset v3.0
    (detected by ``meta/info.json``) through ``feature_map`` (a ``lerobot.FeatureMap``; None: the
    defaults). A feature map given for a native dataset is an error."""
    root = Path(root)
    if (root / "meta" / "info.json").is_file():
        from t2mem.train import lerobot  # pyarrow and PyAV: imported only for LeRobot datasets

        return lerobot.load(root, feature_map or lerobot.FeatureMap(), skip_bad=skip_bad)
    if feature_map is not None:
        raise DataError(f"{root}: a feature map applies to LeRobot datasets only (this one has {MANIFEST})")
    return load(root, skip_bad=skip_bad)


def compute_norm_stats(states: Sequence[np.ndarray], actions: Sequence[np.ndarray]) -> NormStats:
    """mean_std stats (with q01/q99) of execution states [T,P] and actions [T,A] over episodes.

    Standard deviations are floored at ``STD_FLOOR`` so that a nearly constant dimension maps
    to nearly zero instead of amplifying simulator noise.
    """

    def field_stats(xs: Sequence[np.ndarray]) -> FieldStats:
        x = np.concatenate(xs, 0).astype(np.float64)
        q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
        return FieldStats(
            mean=tuple(x.mean(0).tolist()),
            std=tuple(np.maximum(x.std(0), STD_FLOOR).tolist()),
            q01=tuple(q01.tolist()),
            q99=tuple(q99.tolist()),
        )

    return NormStats(state=field_stats(states), actions=field_stats(actions), mode="mean_std")
