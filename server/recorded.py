"""Recorded episodes: what a server served, as a LeRobotDataset v3.0 that grows one episode at a time.

The layout is LeRobot's v3.0 (``t2mem.train.lerobot``), with the cameras as LeRobot "image"
features (PNG bytes in the rows: lossless, so a replay sees the observations bit for bit) and one
data file per episode. One frame is one served step call (an Observe or an Act), in step order;
``timestamp`` counts calls (``fps`` 1), the wall clock is ``t2mem.time_us``::

    observation.images.<camera>   image  [H,W,3]   as received (PNG; H, W fixed per dataset)
    observation.state             float32 [P]      as received (not normalized)
    action                        float32 [A]      an Act: the first action returned; an Observe: 0
    demonstration                 bool             the Observes before the episode's first Act
    t2mem.actions                 float32 [Hz,A]   an Act: every action returned; an Observe: 0
    t2mem.act                     bool             Act (true) or Observe-only (false)
    t2mem.step                    int64            the protocol's step
    t2mem.write                   bool             an Act's write asked for (an Observe: true)
    t2mem.wrote                   bool             the step wrote to the memory
    t2mem.writes_enabled          bool             the episode's write flag at the step
    t2mem.noise_seed              int64            an Act's noise seed (the uint64 as two's
                                                   complement: ``seed_from_column``); Observe: 0
    t2mem.image_shown             bool [C]         per camera: shown (false: masked out)
    t2mem.image_mask              bool             the observation carried an image_mask
    t2mem.timings_ms              float32 [T]      the reply's timings (``TIMING_FIELDS``)
    t2mem.time_us                 int64            wall clock (Unix, microseconds) at the reply
                                                   (integral: LeRobot's items hold floats as
                                                   float32, 2 min apart at today's clock)
    timestamp frame_index episode_index index task_index    (LeRobot's; the task is the prompt)

The episode row (meta/episodes) adds ``t2mem/episode_id``, ``t2mem/principal`` (who started it:
a fingerprint, never a token) and ``t2mem/principals`` (JSON list of every one seen),
``t2mem/checkpoint`` (the checkpoint's digest), ``t2mem/model_fingerprint``, ``t2mem/serving``
(JSON: the write plan, threads, device, memory mode, server version), ``t2mem/interventions``
(JSON list: the Reset that started it, SetWrites, Restore, Reset keep_step, End; each with its
``at_frame``, the episode's ``next_step`` where the reply says it, its fields, its principal,
timings and time), ``t2mem/finish`` (end | reset | idle | drain), ``t2mem/complete`` (ended by
End with every call recorded), ``t2mem/dropped_calls`` and ``t2mem/retries``.

Crash safety (a SIGKILL at any point): an open episode lives in ``.t2mem-partial/`` (not part of
the dataset; removed at the next open: dropped). Finishing one writes, each by a rename, in this
order: tasks, its data file, the episode rows, stats, info.json. A kill before the data file
leaves the dataset as it was; after it, the episode is complete on disk and only the totals lag
(LeRobot reads ``total_frames`` rows, t2mem's reader every episode row); the next open rewrites
the totals from the episode rows and removes data files no row names.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from t2mem.train import data, lerobot
from t2mem.train.data import path_inside
from t2mem_protos.messages import TIMING_FIELDS

FORMAT = "t2mem-recording"
VERSION = 1
FPS = 1  # one frame per call
PARTIAL_DIR = ".t2mem-partial"
EPISODES_PER_META_FILE = 1000
META_SLACK = 64 << 10  # the metadata's growth by one episode, at most (a first episode's meta/: ~25 KiB)
PNG_LEVEL = 1  # zlib level of the cameras' PNGs: fast, lossless
CHUNK_KEY = "t2mem.actions"
SCALARS = {  # shape-[1] frame features: (arrow alias, LeRobot dtype)
    "t2mem.act": "bool",
    "t2mem.step": "int64",
    "t2mem.write": "bool",
    "t2mem.wrote": "bool",
    "t2mem.writes_enabled": "bool",
    "t2mem.noise_seed": "int64",
    "t2mem.image_mask": "bool",
    "t2mem.time_us": "int64",
}
STAT_COLUMNS = (lerobot.STATE_KEY, lerobot.ACTION_KEY, lerobot.DEMO_KEY, *lerobot.STANDARD_FEATURES)
EPISODE_TEXT = ("t2mem/episode_id", "t2mem/principal", "t2mem/checkpoint", "t2mem/model_fingerprint")
EPISODE_JSON = ("t2mem/principals", "t2mem/serving", "t2mem/interventions")
FINISHES = ("end", "reset", "idle", "drain")


class RecordingError(lerobot.LeRobotError):
    """A recording that cannot be opened, appended to or read; names the file and the key."""


def seed_to_column(seed: int) -> int:
    """A uint64 noise seed as the int64 column stores it (two's complement)."""
    return seed - (1 << 64) if seed >= 1 << 63 else seed


def seed_from_column(value: int) -> int:
    """Inverse of ``seed_to_column``."""
    return value % (1 << 64)


@dataclass(frozen=True)
class Frame:
    """One served step call, as the recorder saw it."""

    step: int
    act: bool
    images: Mapping[str, np.ndarray]  # camera -> uint8 [H,W,3], as received
    image_mask: Mapping[str, bool] | None
    state: np.ndarray  # float32 [P], as received
    prompt: str
    write: bool
    wrote: bool
    writes_enabled: bool
    noise_seed: int  # uint64; an Observe: 0
    actions: np.ndarray | None  # float32 [horizon, action_dim] (an Act)
    timings: Mapping[str, float]
    time_s: float


@dataclass(frozen=True)
class RecordSpec:
    """The shapes a recording holds, fixed when it is created: the served model's cameras (their
    image size as first received), state and action sizes, prediction horizon."""

    cameras: tuple[str, ...]
    image_shapes: tuple[tuple[int, int], ...]  # (H, W) per camera
    proprio_dim: int
    action_dim: int
    horizon: int

    def fits(self, frame: Frame) -> str | None:
        """None, or why ``frame`` cannot go into this recording."""
        for cam, shape in zip(self.cameras, self.image_shapes):
            got = frame.images[cam].shape
            if got[:2] != shape:
                return f"camera {cam!r}: images of {list(got)}, the recording holds {[*shape, 3]}"
        return None

    def features(self) -> dict[str, dict[str, Any]]:
        """info.json's features."""
        out: dict[str, dict[str, Any]] = {
            lerobot.CAMERA_PREFIX + c: {
                "dtype": "image",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
            }
            for c, (h, w) in zip(self.cameras, self.image_shapes)
        }
        out[lerobot.STATE_KEY] = {"dtype": "float32", "shape": [self.proprio_dim], "names": None}
        out[lerobot.ACTION_KEY] = {"dtype": "float32", "shape": [self.action_dim], "names": None}
        out[lerobot.DEMO_KEY] = {"dtype": "bool", "shape": [1], "names": None}
        out[CHUNK_KEY] = {"dtype": "float32", "shape": [self.horizon, self.action_dim], "names": None}
        for key, dtype in SCALARS.items():
            out[key] = {"dtype": dtype, "shape": [1], "names": None}
        out["t2mem.image_shown"] = {
            "dtype": "bool",
            "shape": [len(self.cameras)],
            "names": list(self.cameras),
        }
        out["t2mem.timings_ms"] = {
            "dtype": "float32",
            "shape": [len(TIMING_FIELDS)],
            "names": list(TIMING_FIELDS),
        }
        out.update({k: dict(v) for k, v in lerobot.STANDARD_FEATURES.items()})
        return out

    @classmethod
    def from_features(cls, features: Mapping[str, Any], horizon_key: str = CHUNK_KEY) -> RecordSpec:
        cams = [k for k, f in features.items() if f.get("dtype") == "image"]
        return cls(
            tuple(k[len(lerobot.CAMERA_PREFIX) :] for k in cams),
            tuple((int(features[k]["shape"][0]), int(features[k]["shape"][1])) for k in cams),
            int(features[lerobot.STATE_KEY]["shape"][0]),
            int(features[lerobot.ACTION_KEY]["shape"][0]),
            int(features[horizon_key]["shape"][0]),
        )


def _pa() -> Any:
    import pyarrow as pa

    return pa


def frame_schema(spec: RecordSpec, *, staged: bool = False) -> Any:
    """The data file's Arrow schema; ``staged``: an open episode's (``prompt`` instead of the
    index columns, which are known when it is finished)."""
    pa = _pa()
    image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    a, c, t = spec.action_dim, len(spec.cameras), len(TIMING_FIELDS)
    fields = [(lerobot.CAMERA_PREFIX + cam, image) for cam in spec.cameras]
    fields += [
        (lerobot.STATE_KEY, pa.list_(pa.float32(), spec.proprio_dim)),
        (lerobot.ACTION_KEY, pa.list_(pa.float32(), a)),
        (lerobot.DEMO_KEY, pa.bool_()),
        (CHUNK_KEY, pa.list_(pa.list_(pa.float32(), a), spec.horizon)),
        *((k, pa.type_for_alias(v)) for k, v in SCALARS.items()),
        ("t2mem.image_shown", pa.list_(pa.bool_(), c)),
        ("t2mem.timings_ms", pa.list_(pa.float32(), t)),
    ]
    if staged:
        return pa.schema([*fields, ("prompt", pa.string())])
    index = ("timestamp", "frame_index", "episode_index", "index", "task_index")
    return pa.schema([*fields, ("timestamp", pa.float32()), *((k, pa.int64()) for k in index[1:])])


def encode_png(image: np.ndarray) -> bytes:
    """uint8 [H,W,3] as PNG bytes (lossless; zlib level ``PNG_LEVEL``)."""
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image), "RGB").save(out, format="PNG", compress_level=PNG_LEVEL)
    return out.getvalue()


def frame_row(spec: RecordSpec, frame: Frame, demo: bool) -> dict[str, Any]:
    """One staged row of ``frame`` (``demo``: an Observe before the episode's first Act)."""
    a = spec.action_dim
    chunk = frame.actions if frame.actions is not None else np.zeros((spec.horizon, a), np.float32)
    shown = frame.image_mask or {}
    row: dict[str, Any] = {
        lerobot.CAMERA_PREFIX + c: {"bytes": encode_png(frame.images[c]), "path": None} for c in spec.cameras
    }
    row.update({
        lerobot.STATE_KEY: np.asarray(frame.state, np.float32).tolist(),
        lerobot.ACTION_KEY: (chunk[0] if frame.act else np.zeros(a, np.float32)).tolist(),
        lerobot.DEMO_KEY: demo,
        CHUNK_KEY: np.asarray(chunk, np.float32).tolist(),
        "t2mem.act": frame.act,
        "t2mem.step": frame.step,
        "t2mem.write": frame.write,
        "t2mem.wrote": frame.wrote,
        "t2mem.writes_enabled": frame.writes_enabled,
        "t2mem.noise_seed": seed_to_column(frame.noise_seed),
        "t2mem.image_mask": frame.image_mask is not None,
        "t2mem.time_us": round(frame.time_s * 1e6),
        "t2mem.image_shown": [bool(shown.get(c, True)) for c in spec.cameras],
        "t2mem.timings_ms": [float(frame.timings.get(k, 0.0)) for k in TIMING_FIELDS],
        "prompt": frame.prompt,
    })  # fmt: skip
    return row


# ---------------------------------------------------------------------------------------------
# An open episode


class StagedEpisode:
    """An open episode's frames, appended to its own file under ``.t2mem-partial/`` as they come
    (one row group a frame: memory holds one frame), with per-camera pixel histograms for the
    stats. ``path`` is removed by ``discard`` or taken by ``RecordedDataset.commit``."""

    def __init__(self, path: Path, spec: RecordSpec) -> None:
        import pyarrow.parquet as pq

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.spec = path, spec
        self.schema = frame_schema(spec, staged=True)
        self._writer = pq.ParquetWriter(str(path), self.schema, compression="NONE")
        self.frames = 0
        self.acts = 0
        self.hist = {c: np.zeros((3, 256), np.int64) for c in spec.cameras}

    def add(self, frame: Frame) -> int:
        """Append ``frame``; the file's size in bytes after it."""
        row = frame_row(self.spec, frame, demo=not frame.act and self.acts == 0)
        for cam in self.spec.cameras:
            self.hist[cam] += lerobot.channel_histogram(np.asarray(frame.images[cam])[None])
        self._writer.write_table(_pa().Table.from_pylist([row], schema=self.schema))
        self.frames += 1
        self.acts += int(frame.act)
        return self.path.stat().st_size

    def close(self) -> Any:
        """Close the file; its table, every row, ordered by step."""
        import pyarrow.parquet as pq

        self._writer.close()
        return pq.read_table(str(self.path)).sort_by("t2mem.step")

    def discard(self) -> None:
        try:
            self._writer.close()
        finally:
            self.path.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------
# The dataset


@dataclass
class _Totals:
    episodes: int = 0
    frames: int = 0
    tasks: dict[str, int] = field(default_factory=dict)
    stats: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)  # the current episode-metadata file's


def merge_stats(a: Mapping[str, np.ndarray] | None, b: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Stats of two groups of frames (LeRobot's keys): min, max, count exact; mean and std pooled;
    quantiles the count-weighted mean of the groups' (as LeRobot aggregates episodes)."""
    if a is None:
        return {k: np.asarray(v, np.float64) for k, v in b.items()}
    na, nb = float(np.asarray(a["count"]).sum()), float(np.asarray(b["count"]).sum())
    wa, wb = na / (na + nb), nb / (na + nb)
    mean = wa * a["mean"] + wb * b["mean"]
    var = wa * (a["std"] ** 2 + (a["mean"] - mean) ** 2) + wb * (b["std"] ** 2 + (b["mean"] - mean) ** 2)
    out = {
        "min": np.minimum(a["min"], b["min"]),
        "max": np.maximum(a["max"], b["max"]),
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
        "count": np.asarray(a["count"]) + np.asarray(b["count"]),
    }
    for k in lerobot.STAT_KEYS:
        if k not in out:
            out[k] = wa * np.asarray(a[k], np.float64) + wb * np.asarray(b[k], np.float64)
    return out


def table_stats(
    table: Any, spec: RecordSpec, hist: Mapping[str, np.ndarray]
) -> dict[str, dict[str, np.ndarray]]:
    """One episode's stats: per camera from its histograms, for each of ``STAT_COLUMNS`` over its
    frames (the ``t2mem.*`` features have none: LeRobot needs none, and the action chunk's would
    cost more than the frames of a short episode)."""
    n = table.num_rows
    stats = {lerobot.CAMERA_PREFIX + c: lerobot.image_stats(hist[c], n) for c in spec.cameras}
    for name in STAT_COLUMNS:
        values = np.asarray(table.column(name).to_pylist(), np.float64)  # [N] or [N,D] or [N,H,A]
        shape = values.shape[1:]
        s = lerobot.vector_stats(values.reshape(n, -1))
        stats[name] = {k: (v if k == "count" else v.reshape(shape or (1,))) for k, v in s.items()}
    return stats


class RecordedDataset:
    """A recording directory opened for appending: ``commit`` adds a finished episode (module
    docstring's order), ``stage`` opens a new one. ``spec`` is None until the first episode
    fixes it (a new directory)."""

    def __init__(self, root: Path, source: Mapping[str, Any]) -> None:
        self.root = Path(root)
        self.source = dict(source)
        self.spec: RecordSpec | None = None
        self.totals = _Totals()
        self._staged = 0
        self.dropped_partial = self._open()
        self.committed_bytes = self.disk_bytes()

    # -- opening ------------------------------------------------------------------------------

    def _open(self) -> int:
        """Read an existing recording (or accept an empty / new directory); partial episodes of
        an earlier process removed (how many), files no episode row names removed, totals
        rewritten from the rows."""
        if self.root.exists() and not self.root.is_dir():
            raise RecordingError(f"{self.root}: expected a directory for the recording, got a file")
        partial = self.root / PARTIAL_DIR
        dropped = len(list(partial.glob("*.parquet"))) if partial.is_dir() else 0
        shutil.rmtree(partial, ignore_errors=True)
        if not lerobot.is_lerobot(self.root):
            if self.root.exists() and any(p.name != PARTIAL_DIR for p in self.root.iterdir()):
                raise RecordingError(f"{self.root}: exists and is not a recording (no meta/info.json)")
            return dropped
        info = lerobot.read_info(self.root)
        self._check_source(info)
        self.spec = RecordSpec.from_features(info["features"])
        rows = _episode_rows(self.root)
        self.totals = _totals_from(self.root, rows)
        self._remove_unnamed(rows)
        self._write_meta(info["features"])
        return dropped

    def _check_source(self, info: Mapping[str, Any]) -> None:
        doc = (
            data.read_json(self.root / lerobot.T2MEM_PATH, RecordingError)
            if (self.root / lerobot.T2MEM_PATH).is_file()
            else {}
        )
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise RecordingError(
                f"{self.root / lerobot.T2MEM_PATH}: format: expected {FORMAT!r} (a recording t2mem-serve "
                f"made), got {doc.get('format') if isinstance(doc, dict) else doc!r}"
            )
        for key in (lerobot.STATE_KEY, lerobot.ACTION_KEY, CHUNK_KEY):
            if key not in info["features"]:
                raise RecordingError(f"{self.root / lerobot.INFO_PATH}: features: {key!r} missing")

    def _remove_unnamed(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Data files no episode row names (an episode whose totals a kill interrupted is named)."""
        named = {lerobot.data_file(r["data/chunk_index"], r["data/file_index"]) for r in rows}
        for path in sorted((self.root / "data").glob("*/*")):
            rel = path.relative_to(self.root).as_posix()
            if rel not in named:
                path.unlink()

    def check_model(self, spec: RecordSpec) -> None:
        """An existing recording must hold what this model serves: cameras, sizes, horizon."""
        if self.spec is None:
            return
        mine = (self.spec.cameras, self.spec.proprio_dim, self.spec.action_dim, self.spec.horizon)
        theirs = (spec.cameras, spec.proprio_dim, spec.action_dim, spec.horizon)
        if mine != theirs:
            names = "(cameras, proprio_dim, action_dim, horizon)"
            raise RecordingError(
                f"{self.root / lerobot.INFO_PATH}: features: expected the served model's {names} "
                f"{theirs}, the recording holds {mine}"
            )

    # -- appending ----------------------------------------------------------------------------

    def stage(self, spec: RecordSpec) -> StagedEpisode:
        """A new open episode (``spec`` becomes the recording's if it has none yet)."""
        self.spec = self.spec or spec
        self._staged += 1
        return StagedEpisode(self.root / PARTIAL_DIR / f"open-{self._staged:09d}.parquet", self.spec)

    def commit(self, staged: StagedEpisode, row: Mapping[str, Any]) -> int:
        """Add a finished episode: its frames and ``row`` (the t2mem/ episode columns); returns its
        episode_index."""
        table = staged.close()
        e, n = self.totals.episodes, table.num_rows
        meta_before = _dir_bytes(self.root / "meta")
        task_index = self._tasks(table.column("prompt").to_pylist())
        final = _final_table(table.drop_columns(["prompt"]), task_index, e, self.totals.frames, self.spec)
        stats = table_stats(final, self.spec, staged.hist)
        chunk, file = divmod(e, lerobot.CHUNKS_SIZE)
        data_path = self.root / lerobot.data_file(chunk, file)
        _write_parquet(final, data_path)
        staged.path.unlink(missing_ok=True)
        episode = _episode_row(e, n, self.totals.frames, chunk, file, table, stats, row)
        self._episode_meta(episode)
        self.totals.episodes, self.totals.frames = e + 1, self.totals.frames + n
        for key, s in stats.items():
            self.totals.stats[key] = merge_stats(self.totals.stats.get(key), s)
        self._write_meta(self.spec.features())
        self.committed_bytes += data_path.stat().st_size + _dir_bytes(self.root / "meta") - meta_before
        return e

    def _tasks(self, prompts: Sequence[str]) -> list[int]:
        """Each prompt's task_index; new tasks written to tasks.parquet before any row names them."""
        new = [p for p in dict.fromkeys(prompts) if p not in self.totals.tasks]
        for p in new:
            self.totals.tasks[p] = len(self.totals.tasks)
        if new or not (self.root / lerobot.TASKS_PATH).is_file():
            tmp = self.root / "meta" / ".tasks.parquet.partial"
            lerobot.write_tasks(tmp, self.totals.tasks)
            os.replace(tmp, self.root / lerobot.TASKS_PATH)
        return [self.totals.tasks[p] for p in prompts]

    def _episode_meta(self, episode: dict[str, Any]) -> None:
        """Rewrite the episode-metadata file this episode goes into (a new one every
        ``EPISODES_PER_META_FILE`` episodes)."""
        pa = _pa()
        k = episode["episode_index"] // EPISODES_PER_META_FILE
        rows = [] if episode["episode_index"] % EPISODES_PER_META_FILE == 0 else list(self.totals.rows)
        chunk, file = divmod(k, lerobot.CHUNKS_SIZE)
        episode["meta/episodes/chunk_index"], episode["meta/episodes/file_index"] = chunk, file
        rows.append(episode)
        table = pa.Table.from_pylist(rows)
        table = table.cast(_episode_schema(table.schema))
        _write_parquet(table, self.root / lerobot.EPISODES_PATH.format(chunk_index=chunk, file_index=file))
        self.totals.rows = rows

    def _write_meta(self, features: Mapping[str, Any]) -> None:
        t = self.totals
        lerobot._write_json(self.root / lerobot.STATS_PATH, lerobot._stats_json(t.stats))
        info = {
            "codebase_version": lerobot.CODEBASE_VERSION,
            "robot_type": None,
            "total_episodes": t.episodes,
            "total_frames": t.frames,
            "total_tasks": len(t.tasks),
            "chunks_size": lerobot.CHUNKS_SIZE,
            "data_files_size_in_mb": lerobot.DATA_FILE_MB,
            "video_files_size_in_mb": lerobot.VIDEO_FILE_MB,
            "fps": FPS,
            "splits": {"train": f"0:{t.episodes}"},
            "data_path": lerobot.DATA_PATH,
            "video_path": None,
            "features": dict(features),
        }
        lerobot._write_json(
            self.root / lerobot.T2MEM_PATH, {"format": FORMAT, "version": VERSION, **self.source}
        )
        lerobot._write_json(self.root / lerobot.INFO_PATH, info)

    def commit_bytes(self, staged_bytes: int) -> int:
        """At most how many bytes a commit of an open episode of ``staged_bytes`` adds while it
        runs: its data file beside its partial one, the metadata files beside their new copies
        (each is rewritten by a rename), a new row's growth."""
        return staged_bytes + 2 * _dir_bytes(self.root / "meta") + META_SLACK

    def disk_bytes(self) -> int:
        """Bytes of every file under the recording."""
        return _dir_bytes(self.root)


def _dir_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) if root.is_dir() else 0


def _write_parquet(table: Any, path: Path) -> None:
    """``table`` at ``path``, whole or not at all (a rename); images stored as they are (PNG)."""
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    compression = {
        name: ("NONE" if name.startswith(lerobot.CAMERA_PREFIX) else "SNAPPY") for name in table.column_names
    }
    pq.write_table(table, str(tmp), compression=compression)
    os.replace(tmp, path)


def _final_table(table: Any, task_index: Sequence[int], e: int, start: int, spec: RecordSpec) -> Any:
    """A staged episode's rows with LeRobot's index columns, in the data file's column order."""
    pa = _pa()
    n = table.num_rows
    frame_index = np.arange(n, dtype=np.int64)
    extra = {
        "timestamp": pa.array((frame_index / FPS).astype(np.float32)),
        "frame_index": pa.array(frame_index),
        "episode_index": pa.array(np.full(n, e, np.int64)),
        "index": pa.array(start + frame_index),
        "task_index": pa.array(np.asarray(task_index, np.int64)),
    }
    schema = frame_schema(spec)
    columns = [table.column(f.name) if f.name in table.column_names else extra[f.name] for f in schema]
    return pa.Table.from_arrays(columns, schema=schema)


def _episode_row(
    e: int,
    n: int,
    start: int,
    chunk: int,
    file: int,
    table: Any,
    stats: Mapping[str, Any],
    row: Mapping[str, Any],
) -> dict[str, Any]:
    episode: dict[str, Any] = {
        "episode_index": e,
        "tasks": list(dict.fromkeys(table.column("prompt").to_pylist())),
        "length": n,
        "data/chunk_index": chunk,
        "data/file_index": file,
        "dataset_from_index": start,
        "dataset_to_index": start + n,
    }
    for key, s in stats.items():
        for stat, value in s.items():
            episode[f"stats/{key}/{stat}"] = np.asarray(value).tolist()
    for key in EPISODE_TEXT:
        episode[key] = str(row[key])
    for key in EPISODE_JSON:
        episode[key] = json.dumps(row[key], sort_keys=True)
    episode.update({
        "t2mem/finish": str(row["t2mem/finish"]),
        "t2mem/complete": bool(row["t2mem/complete"]),
        "t2mem/dropped_calls": int(row["t2mem/dropped_calls"]),
        "t2mem/retries": int(row["t2mem/retries"]),
    })  # fmt: skip
    return episode


def _episode_schema(schema: Any) -> Any:
    """Index columns int64, stats float64 lists (the same schema in every file)."""
    pa = _pa()
    fields = []
    for f in schema:
        t = f.type
        if pa.types.is_integer(t):
            t = pa.int64()
        elif f.name.startswith("stats/") and not f.name.endswith("/count"):
            depth = 0
            while pa.types.is_list(t):
                t, depth = t.value_type, depth + 1
            t = pa.float64()
            for _ in range(depth):
                t = pa.list_(t)
        fields.append(pa.field(f.name, t))
    return pa.schema(fields)


def _episode_rows(root: Path) -> list[dict[str, Any]]:
    """Every episode row (stats included), by episode_index; they must be 0..N-1."""
    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    rows = []
    for path in paths:
        path = path_inside(root, path.relative_to(root).as_posix(), "episode metadata", RecordingError)
        rows += lerobot._read_parquet(path, "episode metadata").to_pylist()
    rows.sort(key=lambda r: r.get("episode_index", -1))
    for i, r in enumerate(rows):
        if r.get("episode_index") != i:
            raise RecordingError(
                f"{root / 'meta/episodes'}: episode_index: expected 0..{len(rows) - 1} in order, "
                f"got {r.get('episode_index')!r} at {i}"
            )
    return rows


def _totals_from(root: Path, rows: Sequence[Mapping[str, Any]]) -> _Totals:
    """The running totals of a recording's episode rows: counts, tasks, merged stats."""
    t = _Totals(episodes=len(rows), frames=sum(int(r["length"]) for r in rows))
    if (root / lerobot.TASKS_PATH).is_file():
        t.tasks = {task: i for i, task in lerobot.read_tasks(root).items()}
    for r in rows:
        per: dict[str, dict[str, np.ndarray]] = {}
        for key, value in r.items():
            if key.startswith("stats/"):
                feature, stat = key[len("stats/") :].rsplit("/", 1)
                per.setdefault(feature, {})[stat] = np.asarray(value, np.float64)
        for feature, s in per.items():
            t.stats[feature] = merge_stats(t.stats.get(feature), s)
    last = len(rows) - len(rows) % EPISODES_PER_META_FILE if len(rows) % EPISODES_PER_META_FILE else len(rows)
    t.rows = [dict(r) for r in rows[last:]]
    return t


# ---------------------------------------------------------------------------------------------
# Reading back (replay)


@dataclass(frozen=True)
class RecordedEpisode:
    """A recorded episode as replay reads it: its row's t2mem facts and its frames."""

    index: int
    episode_id: str
    checkpoint: str
    principal: str
    serving: dict[str, Any]
    interventions: list[dict[str, Any]]
    finish: str
    complete: bool
    dropped_calls: int
    frames: list[Frame]


def read_episodes(root: str | Path, only: Sequence[int] | None = None) -> Iterator[RecordedEpisode]:
    """The recorded episodes of ``root`` (``only``: these episode indices), one at a time, checked
    as they are read (``RecordingError`` naming the file, episode, frame and key)."""
    root = Path(root)
    info = lerobot.read_info(root)
    spec = RecordSpec.from_features(info["features"])
    tasks = lerobot.read_tasks(root)
    rows = _episode_rows(root)
    for row in rows:
        if only is not None and row["episode_index"] not in only:
            continue
        yield _read_episode(root, info, spec, tasks, row)


def _read_episode(
    root: Path, info: Mapping[str, Any], spec: RecordSpec, tasks: Mapping[int, str], row: Mapping[str, Any]
) -> RecordedEpisode:
    e = int(row["episode_index"])
    rel = lerobot.data_file(row["data/chunk_index"], row["data/file_index"], info["data_path"])
    path = path_inside(root, rel, "data file", RecordingError)
    where = f"{path} episode {e}"
    table = lerobot._read_parquet(path, "data")
    missing = [f.name for f in frame_schema(spec) if f.name not in table.column_names]
    if missing:
        raise RecordingError(f"{where}: column(s) {missing} missing")
    table = table.filter(_pa().compute.equal(table["episode_index"], e)).sort_by("t2mem.step")
    frames = [_frame(spec, tasks, r, f"{where} frame {i}") for i, r in enumerate(table.to_pylist())]
    doc = {k: _json(row, k, where) for k in EPISODE_JSON}
    return RecordedEpisode(
        e, str(row["t2mem/episode_id"]), str(row["t2mem/checkpoint"]), str(row["t2mem/principal"]),
        doc["t2mem/serving"], doc["t2mem/interventions"], str(row["t2mem/finish"]),
        bool(row["t2mem/complete"]), int(row["t2mem/dropped_calls"]), frames,
    )  # fmt: skip


def _json(row: Mapping[str, Any], key: str, where: str) -> Any:
    try:
        return json.loads(row[key])
    except (KeyError, TypeError, ValueError) as err:
        raise RecordingError(f"{where}: {key}: expected JSON text ({err})") from None


def _frame(spec: RecordSpec, tasks: Mapping[int, str], r: Mapping[str, Any], where: str) -> Frame:
    """One data row as a ``Frame`` (images decoded and held to the recording's sizes)."""
    from PIL import Image

    images = {}
    for cam, (h, w) in zip(spec.cameras, spec.image_shapes):
        cell = r[lerobot.CAMERA_PREFIX + cam]
        try:
            with Image.open(io.BytesIO(cell["bytes"])) as img:
                if (img.height, img.width) != (h, w):
                    raise RecordingError(
                        f"{where}: camera {cam!r}: expected {h} x {w}, got {img.height} x {img.width}"
                    )
                images[cam] = np.asarray(img.convert("RGB"))
        except (OSError, ValueError, TypeError) as err:
            raise RecordingError(f"{where}: camera {cam!r}: unreadable image ({err})") from None
    if r["task_index"] not in tasks:
        raise RecordingError(f"{where}: task_index {r['task_index']}: not in {lerobot.TASKS_PATH}")
    shown = dict(zip(spec.cameras, r["t2mem.image_shown"]))
    state = np.asarray(r[lerobot.STATE_KEY], np.float32)
    actions = np.asarray(r[CHUNK_KEY], np.float32)
    data.finite_rows(state[None], f"{where}: {lerobot.STATE_KEY}", RecordingError)
    data.finite_rows(actions, f"{where}: {CHUNK_KEY}", RecordingError)
    seed = seed_from_column(int(r["t2mem.noise_seed"]))
    return Frame(
        step=int(r["t2mem.step"]), act=bool(r["t2mem.act"]), images=images,
        image_mask=shown if r["t2mem.image_mask"] else None, state=state, prompt=tasks[r["task_index"]],
        write=bool(r["t2mem.write"]), wrote=bool(r["t2mem.wrote"]),
        writes_enabled=bool(r["t2mem.writes_enabled"]), noise_seed=seed,
        actions=actions if r["t2mem.act"] else None,
        timings=dict(zip(TIMING_FIELDS, r["t2mem.timings_ms"])), time_s=int(r["t2mem.time_us"]) / 1e6,
    )  # fmt: skip
