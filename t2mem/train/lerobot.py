"""LeRobotDataset v3.0 in and out: t2mem episodes as a LeRobot dataset, and LeRobot datasets as
training episodes.

The layout (``codebase_version`` "v3.0"; paths relative to the dataset root)::

    meta/info.json                                 fps, robot_type, features, totals, file sizes,
                                                   the data/video path templates, splits
    meta/stats.json                                per feature: min max mean std count q01 q10
                                                   q50 q90 q99 over all frames (images: per
                                                   channel, [3,1,1], in [0,1])
    meta/tasks.parquet                             task_index, task (the pandas index column)
    meta/episodes/chunk-000/file-000.parquet       one row per episode (see EPISODE_COLUMNS)
    data/chunk-CCC/file-FFF.parquet                one row per frame, one row group per episode
    videos/<camera key>/chunk-CCC/file-FFF.mp4     the frames of consecutive episodes, back to back

Files roll over at episode boundaries once they would pass ``data_files_size_in_mb`` /
``video_files_size_in_mb``; file ``f`` of chunk ``c`` is followed by ``f + 1``, or by file 0 of
chunk ``c + 1`` after ``chunks_size`` files. A frame's picture is the video frame at
``videos/<key>/from_timestamp + timestamp`` of its episode (to within ``TOLERANCE_S``); every
episode's rows carry ``frame_index`` 0..L-1, ``timestamp = frame_index / fps`` and the global
``index`` from ``dataset_from_index`` to ``dataset_to_index``.

A t2mem episode becomes one LeRobot episode: its demonstration prefix (the video to remember),
then its execution steps. Frame features:

    observation.images.<camera>   video  [S,S,3]    the observation
    observation.state             float32 [P]
    action                        float32 [A]       the expert's action (zeros on prefix frames,
                                                    which have none)
    demonstration                 bool [1]          true on the prefix frames
    timestamp frame_index episode_index index task_index   (LeRobot's standard columns)

The episode row keeps what a frame row cannot: ``t2mem/tail_actions`` (the expert's plan past a
successful end, chunk targets without observations, ``t2mem.train.data``), the seed, outcome and
task facts. ``meta/t2mem.json`` names the task and difficulty. LeRobot's readers ignore both.

Reading (``load``) takes any v3.0 dataset through a ``FeatureMap`` (which keys are the cameras,
the state, the action, the prefix flag, the prompt); the defaults fit t2mem's own datasets and the
usual LeRobot names. Cameras may be videos or LeRobot's "image" features (PNG/JPEG bytes in the
rows). It returns the ``t2mem.train.data.Dataset`` the trainer takes, with norm
stats computed from the execution frames as for the native format. Problems raise
``LeRobotError`` naming the file and the key (and the episode and frame where there is one):
every path stays inside the dataset root (templates checked, links not followed out), every
column has its feature's dtype in info.json, every state, action and tail value is finite and
within ``t2mem.normalize.MAX_ABS``, no cell is null, episode metadata has its types.

Costs: writing encodes each frame once per camera; reading decodes each video file once,
sequentially, and holds one decoded file per camera.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import string
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from t2mem import jsondoc
from t2mem.jsondoc import shown
from t2mem.train import data

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
T2MEM_PATH = "meta/t2mem.json"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
TOLERANCE_S = 1e-4  # a frame's timestamp vs. its video frame's (LeRobot's default)
DEFAULT_FPS = 20  # the MuJoCo tasks' control rate
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_KEYS = ("min", "max", "mean", "std", "count", *(f"q{round(q * 100):02d}" for q in QUANTILES))
MAX_DIM = 4096  # the longest state / action vector, the widest or tallest image a reader takes
MAX_FPS = 1000
MAX_MAP_BYTES = 2**20  # a --lerobot-map file
_SPEC = re.compile(r"(0?[0-9]{1,2})?d?")  # a template field's format spec: "", "03d", ...

CAMERA_PREFIX = "observation.images."
STATE_KEY = "observation.state"
ACTION_KEY = "action"
DEMO_KEY = "demonstration"
STANDARD_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
# t2mem's columns of an episode row (absent from other datasets: defaults apply)
SEED_COLUMN, SUCCESS_COLUMN, REASON_COLUMN = "t2mem/seed", "t2mem/success", "t2mem/reason"
META_COLUMN, TAIL_COLUMN = "t2mem/meta", "t2mem/tail_actions"


class LeRobotError(data.DataError):
    """A LeRobot dataset that cannot be read or written as it is; names the file and the key."""


def _inside(root: Path, rel: str | Path, what: str) -> Path:
    """``root / rel``, refused unless inside the dataset (``data.path_inside``)."""
    return data.path_inside(root, str(rel), what, LeRobotError)


def _read_parquet(
    path: Path, what: str, columns: Sequence[str] | None = None, *, schema: bool = False
) -> Any:
    """A parquet file's table (``columns`` only, if given), or with ``schema`` only its schema; an
    unreadable file is refused naming itself and ``what`` it holds."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        if schema:
            return pq.read_schema(str(path))
        return pq.read_table(str(path), columns=None if columns is None else list(columns))
    except (pa.ArrowException, OSError, ValueError) as err:
        raise LeRobotError(
            f"{path}: expected a Parquet file ({what}), got an unreadable one ({err})"
        ) from None


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _require_pyarrow() -> Any:
    import pyarrow as pa  # optional dependencies: imported only by LeRobot datasets' users

    return pa


# ---------------------------------------------------------------------------------------------
# Paths and episode columns


def data_file(chunk_index: int, file_index: int, template: str = DATA_PATH) -> str:
    return template.format(chunk_index=chunk_index, file_index=file_index)


def video_file(key: str, chunk_index: int, file_index: int, template: str = VIDEO_PATH) -> str:
    return template.format(video_key=key, chunk_index=chunk_index, file_index=file_index)


def next_file(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    """The (chunk, file) after ``(chunk_index, file_index)``: file + 1, or chunk + 1 past the last."""
    if file_index + 1 >= chunks_size:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def video_columns(key: str) -> tuple[str, str, str, str]:
    """The episode-row columns locating camera ``key``'s frames."""
    p = f"videos/{key}/"
    return p + "chunk_index", p + "file_index", p + "from_timestamp", p + "to_timestamp"


EPISODE_COLUMNS = (
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)


# ---------------------------------------------------------------------------------------------
# Statistics (LeRobot's keys; exact over all frames)


def vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over axis 0 of x [N,D] (or [N]: then shaped [1]), float64; ``count`` = [N]."""
    x = np.asarray(x, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q, v in zip(QUANTILES, np.quantile(x, QUANTILES, axis=0)):
        out[f"q{round(q * 100):02d}"] = v
    return out


def channel_histogram(frames: np.ndarray) -> np.ndarray:
    """Per-channel counts of each uint8 value of frames [N,H,W,3]: int64 [3,256]."""
    flat = frames.reshape(-1, frames.shape[-1])  # [N*H*W,3]
    return np.stack([np.bincount(flat[:, c], minlength=256) for c in range(flat.shape[1])])


def image_stats(hist: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """Per-channel stats of pixel values / 255 from histograms hist [C,256], each [C,1,1] (LeRobot's
    image-stat shape); ``count`` = [frames]. Quantiles are the lower value at each fraction of pixels."""
    values = np.arange(256, dtype=np.float64) / 255.0
    n = hist.sum(1, keepdims=True).astype(np.float64)  # [C,1]
    mean = (hist * values).sum(1) / n[:, 0]
    var = (hist * values**2).sum(1) / n[:, 0] - mean**2
    present = hist > 0
    lo = values[np.argmax(present, axis=1)]
    hi = values[255 - np.argmax(present[:, ::-1], axis=1)]
    cdf = np.cumsum(hist, 1) / n  # [C,256]
    out = {"min": lo, "max": hi, "mean": mean, "std": np.sqrt(np.maximum(var, 0.0))}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = values[np.argmax(cdf >= q, axis=1)]
    out = {k: v.reshape(-1, 1, 1) for k, v in out.items()}
    out["count"] = np.array([frames])
    return out


def _stats_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# ---------------------------------------------------------------------------------------------
# Writing


@dataclass(frozen=True)
class VideoSettings:
    """How the cameras are encoded (PyAV, H.264). yuv444p keeps full colour resolution, which a
    64 x 64 image needs; crf 0 (the default) is lossless in YUV, so a decoded pixel is within 2 of
    255 of the original (the RGB <-> YUV rounding); higher crf trades edges for size (0..51).
    ``g``: frames per keyframe (2, as LeRobot records, keeps random access cheap)."""

    codec: str = "libx264"
    pix_fmt: str = "yuv444p"
    crf: int = 0
    g: int = 2

    def options(self) -> dict[str, str]:
        return {"crf": str(self.crf), "g": str(self.g)}


class _VideoStream:
    """One open MP4 file of one camera: frames appended back to back at ``fps``."""

    def __init__(self, path: Path, settings: VideoSettings, fps: int, height: int, width: int):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.fps = path, fps
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(settings.codec, rate=fps, options=settings.options())
        self.stream.pix_fmt, self.stream.height, self.stream.width = settings.pix_fmt, height, width
        self.frames = 0
        self.bytes = 0

    def add(self, frames: np.ndarray) -> None:
        """Append frames uint8 [N,H,W,3] (RGB)."""
        import av

        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts, vf.time_base = self.frames, Fraction(1, self.fps)
            self._mux(self.stream.encode(vf))
            self.frames += 1

    def _mux(self, packets: Iterable[Any]) -> None:
        for p in packets:
            self.bytes += p.size
            self.container.mux(p)

    def close(self) -> None:
        self._mux(self.stream.encode())
        self.container.close()


@dataclass
class _Files:
    """Where the next episode of one kind of file (data, or one camera's video) goes."""

    chunk: int = 0
    file: int = 0
    frames: int = 0  # in the current file
    bytes: float = 0.0

    def roll_if_full(self, frames: int, limit_mb: float, chunks_size: int) -> bool:
        """Move to the next file when this episode (``frames``, at the file's bytes per frame so far)
        would take the current, non-empty file past ``limit_mb``; returns whether it moved."""
        if self.frames and self.bytes + self.bytes / self.frames * frames >= limit_mb * 2**20:
            self.chunk, self.file = next_file(self.chunk, self.file, chunks_size)
            self.frames, self.bytes = 0, 0.0
            return True
        return False


class Writer:
    """Writes t2mem episodes (``data.Episode``) as a LeRobotDataset v3.0 under ``root`` (created).

    ``add`` appends one episode (encoding its frames); ``close`` writes the metadata. File-size
    limits are in MiB (LeRobot's "MB"); the defaults are LeRobot's.
    """

    def __init__(
        self,
        root: Path,
        *,
        cameras: Sequence[str],
        image_size: int,
        proprio_dim: int,
        action_dim: int,
        fps: int = DEFAULT_FPS,
        robot_type: str | None = None,
        video: VideoSettings = VideoSettings(),
        state_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
        source: Mapping[str, Any] | None = None,
        chunks_size: int = CHUNKS_SIZE,
        data_files_size_in_mb: float = DATA_FILE_MB,
        video_files_size_in_mb: float = VIDEO_FILE_MB,
    ):
        pa = _require_pyarrow()
        if fps <= 0 or chunks_size <= 0 or data_files_size_in_mb <= 0 or video_files_size_in_mb <= 0:
            raise ValueError("fps, chunks_size and the file sizes: expected > 0")
        for what, names, dim in (
            ("state_names", state_names, proprio_dim),
            ("action_names", action_names, action_dim),
        ):
            if names is not None and len(names) != dim:
                raise ValueError(f"{what}: expected {dim} names, got {len(names)}")
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.cameras, self.size, self.fps, self.video = tuple(cameras), int(image_size), int(fps), video
        self.p, self.a = int(proprio_dim), int(action_dim)
        self.robot_type, self.source = robot_type, dict(source or {})
        self.chunks_size = chunks_size
        self.limits_mb = (data_files_size_in_mb, video_files_size_in_mb)
        self.features: dict[str, dict[str, Any]] = {}
        for cam in self.cameras:
            self.features[CAMERA_PREFIX + cam] = {
                "dtype": "video",
                "shape": [self.size, self.size, 3],
                "names": ["height", "width", "channels"],
            }
        self.features[STATE_KEY] = {
            "dtype": "float32",
            "shape": [self.p],
            "names": list(state_names) if state_names else None,
        }
        self.features[ACTION_KEY] = {
            "dtype": "float32",
            "shape": [self.a],
            "names": list(action_names) if action_names else None,
        }
        self.features[DEMO_KEY] = {"dtype": "bool", "shape": [1], "names": None}
        self.features.update({k: dict(v) for k, v in STANDARD_FEATURES.items()})
        self.schema = pa.schema(
            [
                (STATE_KEY, pa.list_(pa.float32(), self.p)),
                (ACTION_KEY, pa.list_(pa.float32(), self.a)),
                (DEMO_KEY, pa.bool_()),
                ("timestamp", pa.float32()),
                ("frame_index", pa.int64()),
                ("episode_index", pa.int64()),
                ("index", pa.int64()),
                ("task_index", pa.int64()),
            ]
        )
        self.tasks: dict[str, int] = {}
        self.rows: list[dict[str, Any]] = []  # episode rows
        self.frames = 0
        self.data_at, self.data_writer = _Files(), None
        self.video_at = {c: _Files() for c in self.cameras}
        self.videos: dict[str, _VideoStream] = {}
        self.numeric: dict[str, list[np.ndarray]] = {k: [] for k in self.schema.names}
        self.hist = {c: np.zeros((3, 256), np.int64) for c in self.cameras}

    # -- one episode --------------------------------------------------------------------------

    def add(self, ep: data.Episode) -> None:
        """Append one episode: its prefix frames, then its execution steps (shapes as ``data``)."""
        pa = _require_pyarrow()
        td, t = ep.demo_frames, ep.steps
        n = td + t
        for name, arr, shape in (
            ("demo_state", ep.demo_state, (td, self.p)),
            ("state", ep.state, (t, self.p)),
            ("actions", ep.actions, (t, self.a)),
        ):
            if arr.shape != shape:
                raise LeRobotError(
                    f"episode {ep.info.seed}: {name}: expected shape {list(shape)}, got {list(arr.shape)}"
                )
        if ep.tail_actions is not None and ep.tail_actions.shape[1:] != (self.a,):
            raise LeRobotError(f"episode {ep.info.seed}: tail_actions: expected [K,{self.a}]")
        videos = {}
        for cam in self.cameras:
            if cam not in ep.images or cam not in ep.demo_images:
                raise LeRobotError(f"episode {ep.info.seed}: camera {cam!r} missing")
            for what, arr, count in (("demo_images", ep.demo_images[cam], td), ("images", ep.images[cam], t)):
                if arr.shape != (count, self.size, self.size, 3) or arr.dtype != np.uint8:
                    raise LeRobotError(
                        f"episode {ep.info.seed}: {what}: camera {cam!r}: expected uint8 "
                        f"{[count, self.size, self.size, 3]}, got {arr.dtype} {list(arr.shape)}"
                    )
            videos[cam] = np.concatenate([ep.demo_images[cam], ep.images[cam]])  # [N,S,S,3]
        # checked: from here on the episode is written whole
        index = len(self.rows)
        task = self.tasks.setdefault(ep.info.prompt, len(self.tasks))
        frame_index = np.arange(n, dtype=np.int64)
        columns = {
            STATE_KEY: np.concatenate([ep.demo_state, ep.state]).astype(np.float32),  # [N,P]
            ACTION_KEY: np.concatenate([np.zeros((td, self.a), np.float32), ep.actions]),  # [N,A]
            DEMO_KEY: np.arange(n) < td,
            "timestamp": (frame_index / self.fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(n, index, np.int64),
            "index": self.frames + frame_index,
            "task_index": np.full(n, task, np.int64),
        }
        arrays = []
        for name in self.schema.names:
            col = columns[name]
            if col.ndim == 2:
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(col.reshape(-1)), col.shape[1]))
            else:
                arrays.append(pa.array(col))
        table = pa.Table.from_arrays(arrays, schema=self.schema)
        row: dict[str, Any] = {
            "episode_index": index,
            "tasks": [ep.info.prompt],
            "length": n,
            **self._write_rows(table, n),
            "dataset_from_index": self.frames,
            "dataset_to_index": self.frames + n,
        }
        stats: dict[str, dict[str, np.ndarray]] = {}
        for cam, frames in videos.items():
            row.update(self._write_video(cam, frames))
            hist = channel_histogram(frames)
            self.hist[cam] += hist
            stats[CAMERA_PREFIX + cam] = image_stats(hist, n)
        for name in self.schema.names:
            self.numeric[name].append(columns[name])
            stats[name] = vector_stats(columns[name])
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        for key, s in stats.items():
            for stat, value in s.items():
                row[f"stats/{key}/{stat}"] = np.asarray(value).tolist()
        tail = ep.tail_actions if ep.tail_actions is not None else np.zeros((0, self.a), np.float32)
        row.update(
            {
                SEED_COLUMN: int(ep.info.seed),
                SUCCESS_COLUMN: bool(ep.info.success),
                REASON_COLUMN: str(ep.info.reason),
                META_COLUMN: json.dumps(ep.info.meta, sort_keys=True),
                TAIL_COLUMN: tail.astype(np.float32).tolist(),
            }
        )
        self.rows.append(row)
        self.frames += n

    def _write_rows(self, table: Any, n: int) -> dict[str, int]:
        import pyarrow.parquet as pq

        at = self.data_at
        if at.roll_if_full(n, self.limits_mb[0], self.chunks_size) and self.data_writer is not None:
            self.data_writer.close()
            self.data_writer = None
        if self.data_writer is None:
            path = self.root / data_file(at.chunk, at.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.data_writer = pq.ParquetWriter(str(path), self.schema, compression="snappy")
        self.data_writer.write_table(table)  # one row group per episode
        at.frames += n
        at.bytes += table.nbytes
        return {"data/chunk_index": at.chunk, "data/file_index": at.file}

    def _write_video(self, cam: str, frames: np.ndarray) -> dict[str, Any]:
        key = CAMERA_PREFIX + cam
        at = self.video_at[cam]
        if at.roll_if_full(len(frames), self.limits_mb[1], self.chunks_size) and cam in self.videos:
            self.videos.pop(cam).close()
        if cam not in self.videos:
            path = self.root / video_file(key, at.chunk, at.file)
            self.videos[cam] = _VideoStream(path, self.video, self.fps, self.size, self.size)
        stream = self.videos[cam]
        start = stream.frames
        stream.add(frames)
        at.frames, at.bytes = stream.frames, float(stream.bytes)
        chunk_col, file_col, from_col, to_col = video_columns(key)
        return {
            chunk_col: at.chunk,
            file_col: at.file,
            from_col: start / self.fps,
            to_col: (start + len(frames)) / self.fps,
        }

    # -- the metadata -------------------------------------------------------------------------

    def close(self) -> dict[str, Any]:
        """Flush the files, write ``meta/``; returns the info.json document."""
        pa = _require_pyarrow()
        import pyarrow.parquet as pq

        if not self.rows:
            raise LeRobotError(f"{self.root}: no episodes to write")
        if self.data_writer is not None:
            self.data_writer.close()
        for stream in self.videos.values():
            stream.close()
        for cam in self.cameras:
            key = CAMERA_PREFIX + cam
            self.features[key]["info"] = probe_video(self.root / video_file(key, 0, 0), self.video)
        episodes = pa.Table.from_pylist(self.rows)
        episodes = episodes.cast(_episode_schema(episodes.schema))
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(episodes, str(path))
        write_tasks(self.root / TASKS_PATH, self.tasks)
        stats = {CAMERA_PREFIX + c: image_stats(self.hist[c], self.frames) for c in self.cameras}
        stats.update({k: vector_stats(np.concatenate(v)) for k, v in self.numeric.items()})
        _write_json(self.root / STATS_PATH, _stats_json(stats))
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.rows),
            "total_frames": self.frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.limits_mb[0],
            "video_files_size_in_mb": self.limits_mb[1],
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": self.features,
        }
        _write_json(self.root / INFO_PATH, info)
        _write_json(self.root / T2MEM_PATH, {"format": "t2mem-lerobot", "version": 1, **self.source})
        return info


def _episode_schema(schema: Any) -> Any:
    """Index columns int64, timestamps float64, stats float64 lists, tails float32 [K][A]."""
    pa = _require_pyarrow()
    fields = []
    for f in schema:
        t = f.type
        if f.name == TAIL_COLUMN:
            t = pa.list_(pa.list_(pa.float32()))
        elif pa.types.is_integer(t):
            t = pa.int64()
        fields.append(pa.field(f.name, t))
    return pa.schema(fields)


def write_tasks(path: Path, tasks: Mapping[str, int]) -> None:
    """meta/tasks.parquet as pandas writes a frame indexed by "task" with a "task_index" column,
    pandas metadata included (so ``pandas.read_parquet`` restores the index, as LeRobot reads it)."""
    pa = _require_pyarrow()
    import pyarrow.parquet as pq

    names = sorted(tasks, key=tasks.get)
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }  # fmt: skip
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())]).with_metadata(
        {b"pandas": json.dumps(pandas_meta).encode()}
    )
    table = pa.table({"task_index": [tasks[t] for t in names], "task": names}, schema=schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


def probe_video(path: Path, settings: VideoSettings | None = None) -> dict[str, Any]:
    """The ``info`` block of a video feature, read from the file's first video stream: height,
    width, codec, pix_fmt, fps, channels, has_audio, and the encoder settings used."""
    import av

    with av.open(str(path)) as container:
        s = container.streams.video[0]
        info: dict[str, Any] = {
            "video.height": s.height,
            "video.width": s.width,
            "video.codec": s.codec.canonical_name,
            "video.pix_fmt": s.pix_fmt,
            "is_depth_map": False,
            "video.fps": int(s.base_rate),
            "video.channels": 3 if s.pix_fmt.startswith(("yuv", "rgb", "bgr", "gbr")) else 1,
            "has_audio": bool(container.streams.audio),
        }
    if settings is not None:
        info.update({"video.g": settings.g, "video.crf": settings.crf, "video.video_backend": "pyav"})
    return info


def _write_json(path: Path, doc: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=4) + "\n")
    os.replace(tmp, path)


def write_dataset(
    episodes: Iterable[data.Episode],
    manifest: data.Manifest,
    out: Path,
    *,
    fps: int = DEFAULT_FPS,
    video: VideoSettings = VideoSettings(),
    robot_type: str | None = "t2mem-mujoco",
    state_names: Sequence[str] | None = None,
    action_names: Sequence[str] | None = None,
    **limits: Any,
) -> dict[str, Any]:
    """Write ``episodes`` (of ``manifest``'s kind) as a LeRobot dataset at ``out``.

    Written under ``out.partial`` and moved into place: ``out`` is replaced if it is a LeRobot
    dataset (has meta/info.json), refused if it is anything else. Returns info.json.
    """
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not (out / INFO_PATH).is_file():
        raise LeRobotError(f"{out}: exists and is not a LeRobot dataset (no {INFO_PATH}); not replacing it")
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    writer = Writer(
        tmp,
        cameras=manifest.cameras,
        image_size=manifest.image_size,
        proprio_dim=manifest.proprio_dim,
        action_dim=manifest.action_dim,
        fps=fps,
        robot_type=robot_type,
        video=video,
        state_names=state_names,
        action_names=action_names,
        source={"task": manifest.task, "difficulty": manifest.difficulty, "image_size": manifest.image_size},
        **limits,
    )
    try:
        for ep in episodes:
            writer.add(ep)
        info = writer.close()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return info


def convert(native: Path, out: Path, **kwargs: Any) -> dict[str, Any]:
    """A native dataset (``t2mem-collect``) as a LeRobot one: its usable episodes, one at a time.
    Bad files raise ``DataError`` (listing them) before anything is written."""
    manifest, good, problems = data.verify(native)
    if problems:
        raise data.DataError(f"{native}: {len(problems)} bad episode(s):\n  " + "\n  ".join(problems))
    usable = [e for e in good if e.success]
    if not usable:
        raise data.DataError(f"{native}: no usable episodes")
    episodes = (data.read_episode(native, e, manifest) for e in usable)
    return write_dataset(episodes, manifest, out, **kwargs)


# ---------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True)
class FeatureMap:
    """Which LeRobot features are what t2mem trains on.

    ``cameras``: (t2mem camera name, video feature key) pairs, in the checkpoint's camera order;
    empty: every video feature, named by its key without ``observation.images.``.
    ``demonstration``: a bool feature marking the prefix frames; None: no prefix (every frame an
    execution step); "auto": ``demonstration`` if the dataset has it. ``prompt``: "task" (the
    frame's task) or a string feature's key.
    """

    cameras: tuple[tuple[str, str], ...] = ()
    state: str = STATE_KEY
    action: str = ACTION_KEY
    demonstration: str | None = "auto"
    prompt: str = "task"

    @classmethod
    def from_json(cls, text: str) -> FeatureMap:
        """From a JSON object (or a path to a file holding one)::

        {"cameras": {"front": "observation.images.image", "wrist": "observation.images.wrist_image"},
         "state": "observation.state", "action": "action", "demonstration": null, "prompt": "task"}
        """
        try:
            if text.lstrip().startswith(("{", "[")):
                doc = jsondoc.parse(text.encode("utf-8", "surrogatepass"))
            elif _is_file(text):
                doc = jsondoc.read(text, max_bytes=MAX_MAP_BYTES)
            else:
                raise LeRobotError(
                    f"feature map: expected a JSON object or a file holding one, got {shown(text)}"
                )
        except jsondoc.DocumentError as err:
            raise LeRobotError(f"feature map: {err}") from None
        except OSError as err:
            raise LeRobotError(f"feature map: {text}: unreadable ({err})") from None
        if not isinstance(doc, dict):
            raise LeRobotError("feature map: expected a JSON object")
        unknown = sorted(set(doc) - {"cameras", "state", "action", "demonstration", "prompt"})
        if unknown:
            raise LeRobotError(
                f"feature map: unknown key(s) {unknown}; "
                "expected cameras, state, action, demonstration, prompt"
            )
        cams = doc.get("cameras", {})
        if not isinstance(cams, dict) or not all(isinstance(v, str) for v in cams.values()):
            raise LeRobotError('feature map: cameras: expected {"camera name": "video feature key", ...}')
        for key in ("state", "action", "prompt"):
            if key in doc and not isinstance(doc[key], str):
                raise LeRobotError(f"feature map: {key}: expected a feature key (string)")
        if "demonstration" in doc and not (
            doc["demonstration"] is None or isinstance(doc["demonstration"], str)
        ):
            raise LeRobotError("feature map: demonstration: expected a feature key or null")
        return cls(
            cameras=tuple(cams.items()),
            state=doc.get("state", STATE_KEY),
            action=doc.get("action", ACTION_KEY),
            demonstration=doc.get("demonstration", "auto"),
            prompt=doc.get("prompt", "task"),
        )

    def resolve(self, features: Mapping[str, Mapping[str, Any]], where: str) -> FeatureMap:
        """This map with defaults filled in from ``features``, every key checked: a missing key,
        a camera that is not a video or image, or a state/action that is not a float vector raises."""
        cams = self.cameras or tuple(
            (k[len(CAMERA_PREFIX) :] if k.startswith(CAMERA_PREFIX) else k, k)
            for k, f in features.items()
            if f.get("dtype") in ("video", "image")  # LeRobot's camera keys
        )
        if not cams:
            raise LeRobotError(f"{where}: features: no video or image feature (a camera) to train on")
        for name, key in cams:
            f = _feature(features, key, where, f"camera {name!r}")
            if f.get("dtype") not in ("video", "image"):
                raise LeRobotError(
                    f"{where}: features[{key!r}] (camera {name!r}): "
                    f"expected dtype 'video' (MP4 frames) or 'image' (PNG/JPEG in the rows), "
                    f"got {f.get('dtype')!r}"
                )
            shape = f.get("shape")
            if not (isinstance(shape, list) and len(shape) == 3 and _sizes(shape[:2]) and shape[2] == 3):
                raise LeRobotError(
                    f"{where}: features[{key!r}].shape: expected [height, width, 3] with 1 <= height, "
                    f"width <= {MAX_DIM}, got {shown(shape)}"
                )
        for role, key in (("state", self.state), ("action", self.action)):
            f = _feature(features, key, where, role)
            shape = f.get("shape")
            if f.get("dtype") not in ("float32", "float64") or not (
                isinstance(shape, list) and len(shape) == 1 and _sizes(shape)
            ):
                raise LeRobotError(
                    f"{where}: features[{key!r}] ({role}): expected a float32/float64 vector [D] with "
                    f"1 <= D <= {MAX_DIM}, got {shown(f.get('dtype'))} {shown(shape)}"
                )
        demo = self.demonstration
        if demo == "auto":
            demo = DEMO_KEY if DEMO_KEY in features else None
        if demo is not None:
            f = _feature(features, demo, where, "demonstration")
            if f.get("dtype") != "bool" or f.get("shape") != [1]:
                raise LeRobotError(
                    f"{where}: features[{demo!r}] (demonstration): expected bool [1], "
                    f"got {f.get('dtype')!r} {f.get('shape')}"
                )
        if self.prompt != "task":
            f = _feature(features, self.prompt, where, "prompt")
            if f.get("dtype") != "string":
                raise LeRobotError(f"{where}: features[{self.prompt!r}] (prompt): expected dtype 'string'")
        return FeatureMap(tuple(cams), self.state, self.action, demo, self.prompt)


def _is_file(text: str) -> bool:
    try:
        return Path(text).is_file()
    except (OSError, ValueError):  # a name too long, a NUL byte
        return False


def _sizes(dims: Sequence[Any]) -> bool:
    """Whether every entry is an integer in [1, MAX_DIM]."""
    return all(isinstance(d, int) and not isinstance(d, bool) and 1 <= d <= MAX_DIM for d in dims)


def _feature(features: Mapping[str, Any], key: str, where: str, role: str) -> Mapping[str, Any]:
    if key not in features:
        raise LeRobotError(f"{where}: features: {key!r} ({role}) missing; the dataset has {sorted(features)}")
    return features[key]


def is_lerobot(root: str | Path) -> bool:
    """Whether ``root`` looks like a LeRobot dataset (has meta/info.json)."""
    return (Path(root) / INFO_PATH).is_file()


def read_info(root: Path) -> dict[str, Any]:
    """meta/info.json, checked: version v3.0, positive fps, features, path templates."""
    path = root / INFO_PATH
    if not path.is_file():
        raise LeRobotError(f"{path}: missing (not a LeRobot dataset)")
    info = data.read_json(_inside(root, INFO_PATH, "info"), LeRobotError)
    if not isinstance(info, dict):
        raise LeRobotError(f"{path}: expected a JSON object, got {type(info).__name__}")
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise LeRobotError(
            f"{path}: codebase_version: expected {CODEBASE_VERSION!r}, "
            f"got {shown(info.get('codebase_version'))}"
        )
    fps = info.get("fps")
    if not (isinstance(fps, (int, float)) and not isinstance(fps, bool) and 0 < fps <= MAX_FPS):
        raise LeRobotError(f"{path}: fps: expected a number in (0, {MAX_FPS}], got {shown(fps)}")
    features = info.get("features")
    if not isinstance(features, dict):
        raise LeRobotError(f"{path}: features: expected an object, got {shown(features)}")
    for key, f in features.items():
        if not (isinstance(f, dict) and isinstance(f.get("dtype"), str) and isinstance(f.get("shape"), list)):
            raise LeRobotError(
                f"{path}: features[{key!r}]: expected an object with dtype and shape, got {shown(f)}"
            )
    _check_template(path, "data_path", info.get("data_path"), ("chunk_index", "file_index"))
    info.setdefault("video_path", VIDEO_PATH)
    if info["video_path"] is None:
        info["video_path"] = VIDEO_PATH
    _check_template(path, "video_path", info["video_path"], ("video_key", "chunk_index", "file_index"))
    return info


def _check_template(path: Path, key: str, template: Any, fields: tuple[str, ...]) -> None:
    """A path template of info.json: only ``fields`` (format specs like ``:03d``), and the path it
    gives relative with no ".." part (each formatted path is checked again where it is read)."""
    names = ", ".join("{" + f + "}" for f in fields[:-1]) + " and {" + fields[-1] + "}"
    expected = f"expected a template of {names} (format specs like :03d)"
    if not isinstance(template, str) or len(template) > 1024:
        raise LeRobotError(f"{path}: {key}: {expected}, got {shown(template)}")
    try:
        parts = [(f, spec) for _, f, spec, _ in string.Formatter().parse(template) if f is not None]
    except ValueError:
        parts = None
    if parts is None or not all(f in fields and _SPEC.fullmatch(spec or "") for f, spec in parts):
        raise LeRobotError(f"{path}: {key}: {expected}, got {shown(template)}")
    example = template.format(**{f: "key" if f == "video_key" else 0 for f in fields})
    rel = PurePosixPath(example)
    if rel.is_absolute() or ".." in rel.parts or not rel.parts:
        raise LeRobotError(f"{path}: {key}: expected a path inside the dataset, got {example!r}")


def read_tasks(root: Path) -> dict[int, str]:
    """task_index -> task from meta/tasks.parquet (the task column, or the pandas index column)."""
    path = root / TASKS_PATH
    if not path.is_file():
        raise LeRobotError(f"{path}: missing")
    table = _read_parquet(_inside(root, TASKS_PATH, "tasks"), "tasks")
    index_cols = (table.schema.pandas_metadata or {}).get("index_columns", [])
    task_col = (
        "task" if "task" in table.column_names else next((c for c in index_cols if isinstance(c, str)), None)
    )
    if task_col is None or "task_index" not in table.column_names:
        raise LeRobotError(f"{path}: columns: expected 'task' and 'task_index', got {table.column_names}")
    tasks: dict[int, str] = {}
    for i, task in zip(table.column("task_index").to_pylist(), table.column(task_col).to_pylist()):
        if not _is_count(i):
            raise LeRobotError(f"{path}: task_index: expected an integer >= 0, got {shown(i)}")
        if not isinstance(task, str):
            raise LeRobotError(f"{path}: task_index {i}: task: expected a string, got {shown(task)}")
        tasks[i] = task
    return tasks


def read_episode_rows(
    root: Path, features: Mapping[str, Any], action_dim: int | None = None
) -> list[dict[str, Any]]:
    """Every row of meta/episodes/*/*.parquet, by episode_index, with the columns a reader needs,
    each value checked (``check_episode_row``; with ``action_dim``, t2mem's columns parsed too)."""
    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise LeRobotError(f"{root / 'meta/episodes'}: no episode metadata (chunk-*/file-*.parquet)")
    rows: list[dict[str, Any]] = []
    videos = [k for k, f in features.items() if f.get("dtype") == "video"]
    needed = list(EPISODE_COLUMNS) + [c for k in videos for c in video_columns(k)]
    seen: dict[int, Path] = {}
    for path in paths:
        path = _inside(root, path.relative_to(root), "episode metadata")
        table = _read_parquet(path, "episode metadata")
        missing = [c for c in needed if c not in table.column_names]
        if missing:
            raise LeRobotError(f"{path}: column(s) {missing} missing")
        keep = [c for c in table.column_names if not c.startswith("stats/")]
        for i, row in enumerate(table.select(keep).to_pylist()):
            check_episode_row(row, f"{path} row {i}", videos, action_dim)
            e = row["episode_index"]
            if e in seen:
                raise LeRobotError(
                    f"{path} episode {e}: episode_index: expected each episode once, got it again "
                    f"(first in {seen[e]})"
                )
            seen[e] = path
            rows.append(row)
    rows.sort(key=lambda r: r["episode_index"])
    return rows


def check_episode_row(row: dict[str, Any], where: str, videos: Sequence[str], action_dim: int | None) -> None:
    """One episode-metadata row's values: indices integers >= 0, video timestamps finite and >= 0,
    t2mem's columns of their types. With ``action_dim``, ``t2mem/meta`` (JSON text) and
    ``t2mem/tail_actions`` ([K][A] numbers) are replaced by their parsed values (a dict, a float32
    [K,A] array or None). ``where`` names the row until its episode_index is known."""
    e = row.get("episode_index")
    if not _is_count(e):
        raise LeRobotError(f"{where}: episode_index: expected an integer >= 0, got {shown(e)}")
    where = where.rsplit(" row ", 1)[0] + f" episode {e}"
    counts = [c for c in EPISODE_COLUMNS if c != "tasks"]
    counts += [c for k in videos for c in video_columns(k)[:2]]
    for c in counts:
        if not _is_count(row.get(c)):
            raise LeRobotError(f"{where}: {c}: expected an integer >= 0, got {shown(row.get(c))}")
    for k in videos:
        for c in video_columns(k)[2:]:
            t = row.get(c)
            if not (isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) and t >= 0):
                raise LeRobotError(f"{where}: {c}: expected a finite number >= 0, got {shown(t)}")
    for c, kinds, what in (
        (SEED_COLUMN, int, "an integer"),
        (SUCCESS_COLUMN, bool, "true or false"),
        (REASON_COLUMN, str, "a string"),
        (META_COLUMN, str, "JSON text"),
    ):
        if c in row and (not isinstance(row[c], kinds) or (kinds is int and isinstance(row[c], bool))):
            raise LeRobotError(f"{where}: {c}: expected {what}, got {shown(row[c])}")
    if action_dim is None:
        return
    if row.get(META_COLUMN):
        try:
            meta = jsondoc.parse(row[META_COLUMN].encode("utf-8", "surrogatepass"))
        except jsondoc.DocumentError as err:
            raise LeRobotError(
                f"{where}: {META_COLUMN}: expected a JSON object, got invalid JSON ({err})"
            ) from None
        if not isinstance(meta, dict):
            raise LeRobotError(f"{where}: {META_COLUMN}: expected a JSON object, got {type(meta).__name__}")
        row[META_COLUMN] = meta
    else:
        row[META_COLUMN] = {}
    row[TAIL_COLUMN] = _tail(row.get(TAIL_COLUMN), action_dim, f"{where}: {TAIL_COLUMN}")


def _tail(value: Any, a: int, where: str) -> np.ndarray | None:
    """t2mem/tail_actions ([K][A] numbers, or empty / null) as float32 [K,A], or None when empty."""
    if value is None or (isinstance(value, list) and not value):
        return None
    if not isinstance(value, list) or not all(isinstance(r, list) for r in value):
        raise LeRobotError(f"{where}: expected a list of [{a}] rows, got {shown(value)}")
    for j, r in enumerate(value):
        if len(r) != a:
            raise LeRobotError(f"{where}: row {j}: expected {a} values (the action dim), got {len(r)}")
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in r):
            raise LeRobotError(f"{where}: row {j}: expected {a} numbers, got {shown(r)}")
    tail = np.asarray(value, np.float64)
    data.finite_rows(tail, where, LeRobotError, unit="row")
    return tail.astype(np.float32)


def nearest_index(sorted_times: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """For each query [N], the index of the nearest of ``sorted_times`` [F] (F >= 1): int64 [N]."""
    hi = np.clip(np.searchsorted(sorted_times, queries), 0, len(sorted_times) - 1)
    lo = np.maximum(hi - 1, 0)
    return np.where(np.abs(sorted_times[lo] - queries) <= np.abs(sorted_times[hi] - queries), lo, hi)


class _Frames:
    """Decoded frames of one video file at a time (per camera): times [F] s, frames uint8 [F,H,W,3]."""

    def __init__(self) -> None:
        self.path: Path | None = None
        self.times = np.zeros(0)
        self.frames = np.zeros((0, 0, 0, 3), np.uint8)

    def at(
        self, path: Path, times: np.ndarray, key: str, tolerance: float, shape: Sequence[int]
    ) -> np.ndarray:
        """Frames uint8 [N,H,W,3] of ``path`` nearest ``times`` [N]; each within ``tolerance`` s.
        A video whose frames are not ``shape`` [H,W,3] is refused before it is decoded."""
        if path != self.path:
            self._decode(path, key, shape)
        if not len(self.times):
            raise LeRobotError(f"{path}: {key}: no video frames")
        nearest = nearest_index(self.times, times)
        off = np.abs(self.times[nearest] - times)
        if (off > tolerance).any():
            bad = int(np.argmax(off > tolerance))
            raise LeRobotError(
                f"{path}: {key}: no frame within {tolerance} s of {times[bad]:.6f} s "
                f"(nearest {self.times[nearest[bad]]:.6f} s; the video has {len(self.times)} frames)"
            )
        return self.frames[nearest]

    def _decode(self, path: Path, key: str, shape: Sequence[int]) -> None:
        import av

        if not path.is_file():
            raise LeRobotError(f"{path}: missing (video of {key!r})")
        times, frames = [], []
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                if [stream.height, stream.width] != list(shape[:2]):
                    raise LeRobotError(
                        f"{path}: {key}: frames are {[stream.height, stream.width, 3]}, "
                        f"info.json says {list(shape)}"
                    )
                for f in container.decode(stream):
                    if f.pts is None:
                        continue
                    times.append(float(f.pts * stream.time_base))
                    frames.append(f.to_ndarray(format="rgb24"))  # [H,W,3]
        except (av.error.FFmpegError, IndexError) as err:
            raise LeRobotError(f"{path}: unreadable video of {key!r} ({err})") from None
        order = np.argsort(times, kind="stable")
        self.path = path
        self.times = np.asarray(times, np.float64)[order]
        self.frames = np.stack(frames)[order] if frames else np.zeros((0, 0, 0, 3), np.uint8)


@dataclass
class _Tables:
    """Data files, read once each (only the columns a reader needs)."""

    root: Path
    template: str
    columns: list[str]
    features: Mapping[str, Mapping[str, Any]]
    cache: dict[str, Any] = field(default_factory=dict)

    def get(self, chunk: int, file: int) -> Any:
        rel = data_file(chunk, file, self.template)
        if rel not in self.cache:
            path = _inside(self.root, rel, "data file")
            if not path.is_file():
                raise LeRobotError(f"{path}: missing (data file)")
            schema = _read_parquet(path, "data", schema=True)
            missing = [c for c in self.columns if c not in schema.names]
            if missing:
                raise LeRobotError(f"{path}: column(s) {missing} missing")
            for c in self.columns:
                _check_type(path, c, schema.field(c).type, {**STANDARD_FEATURES, **self.features}[c])
            self.cache = {rel: _read_parquet(path, "data", self.columns)}  # one file at a time
        return self.cache[rel]


def _check_type(path: Path, key: str, arrow_type: Any, feature: Mapping[str, Any]) -> None:
    """A data column's Arrow type is its feature's dtype in info.json (a vector: a list of it; an
    image: LeRobot's struct of bytes and path)."""
    import pyarrow as pa

    dtype = feature.get("dtype")
    t = arrow_type
    if dtype == "image":
        if not (pa.types.is_struct(t) and t.get_field_index("bytes") >= 0):
            raise LeRobotError(f"{path}: {key}: expected LeRobot's image structs (bytes, path), got {t}")
        return
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        t = t.value_type
    if dtype == "string":
        ok = pa.types.is_string(t) or pa.types.is_large_string(t)
    else:
        try:
            ok = t == pa.type_for_alias(str(dtype))
        except ValueError:  # a dtype Arrow does not name: no column can be it
            ok = False
    if not ok:
        raise LeRobotError(f"{path}: {key}: expected {dtype} values (info.json's dtype), got {t}")


def _decode_images(column: Any, key: str, where: str, shape: Sequence[int]) -> np.ndarray:
    """An image column (LeRobot's ``{"bytes", "path"}`` structs, the bytes a PNG or JPEG) as uint8
    [N,H,W,3] RGB, each image ``shape`` [H,W,3] (its header is checked before it is decoded).
    Images stored only as paths outside the table are refused."""
    import io

    from PIL import Image, UnidentifiedImageError

    out = []
    want = f"expected a {list(shape)} image"
    for i, cell in enumerate(column.to_pylist()):
        raw = cell.get("bytes") if isinstance(cell, dict) else None
        if not raw:
            raise LeRobotError(f"{where}: row {i}: no image bytes in the table (expected embedded images)")
        try:
            with Image.open(io.BytesIO(raw)) as img:
                if [img.height, img.width] != list(shape[:2]):
                    raise LeRobotError(f"{where}: row {i}: {want}, got {img.width} x {img.height}")
                out.append(np.asarray(img.convert("RGB")))  # [H,W,3]
        except Image.DecompressionBombError as err:
            raise LeRobotError(f"{where}: row {i}: {want}, got a larger one ({err})") from None
        except (UnidentifiedImageError, OSError, ValueError) as err:
            raise LeRobotError(f"{where}: row {i}: unreadable image ({err})") from None
    try:
        return np.stack(out)
    except ValueError:
        raise LeRobotError(f"{where}: images of different sizes") from None


def _vectors(column: Any, dim: int, where: str) -> np.ndarray:
    """A list / fixed-size-list column of N rows (or, for ``dim`` 1, a plain column: LeRobot stores
    shape-[1] features as scalars) as float64 [N,dim]; a null or a row of another length raises,
    naming the frame."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    t = col.type
    if not (pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)):
        if dim != 1:
            raise LeRobotError(f"{where}: expected {dim} values a row, got one value a row ({t})")
        values = col
    else:
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if (lengths != dim).any():
            i = int(np.flatnonzero(lengths != dim)[0])
            raise LeRobotError(f"{where}: expected {dim} values a row, got {int(lengths[i])} in frame {i}")
        values = col.flatten()
        if values.null_count:
            i = int(np.flatnonzero(pc.is_null(values).to_numpy(zero_copy_only=False))[0]) // dim
            raise LeRobotError(f"{where}: frame {i}: expected a value, got null")
    return values.to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(col), dim)


def _no_nulls(rows: Any, where: str) -> None:
    """No null cell in any column of one episode's rows; else the first, by frame."""
    import pyarrow.compute as pc

    for name in rows.column_names:
        if rows[name].null_count:
            i = int(np.flatnonzero(pc.is_null(rows[name]).to_numpy(zero_copy_only=False))[0])
            raise LeRobotError(f"{where}: {name}: frame {i}: expected a value, got null")


def _read_source(root: Path) -> dict[str, Any]:
    """meta/t2mem.json (task, difficulty, image size of a dataset t2mem wrote), or {} if absent."""
    path = root / T2MEM_PATH
    if not path.is_file():
        return {}
    doc = data.read_json(_inside(root, T2MEM_PATH, "t2mem facts"), LeRobotError)
    if not isinstance(doc, dict):
        raise LeRobotError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    for key in ("task", "difficulty"):
        if key in doc and not isinstance(doc[key], str):
            raise LeRobotError(f"{path}: {key}: expected a string, got {shown(doc[key])}")
    if "image_size" in doc and not _sizes([doc["image_size"]]):
        raise LeRobotError(
            f"{path}: image_size: expected an integer in [1, {MAX_DIM}], got {shown(doc['image_size'])}"
        )
    return doc


def load(
    root: str | Path,
    feature_map: FeatureMap = FeatureMap(),
    *,
    skip_bad: bool = False,
    tolerance_s: float = TOLERANCE_S,
) -> data.Dataset:
    """A LeRobot v3.0 dataset as training episodes (``data.Dataset``), every frame in memory.

    Episodes whose t2mem outcome says the expert failed are never used. A bad episode (rows or
    frames missing, indices or timestamps off) raises ``LeRobotError`` listing all problems;
    ``skip_bad`` leaves it out instead (listed in ``Dataset.skipped``).
    """
    root = Path(root)
    info = read_info(root)
    features = info["features"]
    fmap = feature_map.resolve(features, str(root / INFO_PATH))
    fps = float(info["fps"])
    tasks = read_tasks(root)
    source = _read_source(root)
    p = int(features[fmap.state]["shape"][0])
    a = int(features[fmap.action]["shape"][0])
    rows = read_episode_rows(root, features, a)
    columns = ["episode_index", "index", "frame_index", "timestamp", "task_index", fmap.state, fmap.action]
    columns += [c for c in (fmap.demonstration, None if fmap.prompt == "task" else fmap.prompt) if c]
    columns += [key for _, key in fmap.cameras if features[key]["dtype"] == "image"]
    tables = _Tables(root, info["data_path"], list(dict.fromkeys(columns)), features)
    videos = {key: _Frames() for _, key in fmap.cameras if features[key]["dtype"] == "video"}
    shapes = {key: tuple(features[key]["shape"]) for _, key in fmap.cameras}
    episodes: list[data.Episode] = []
    problems: list[str] = []
    for row in rows:
        if not bool(row.get(SUCCESS_COLUMN, True)):
            problems.append(
                f"{root} episode {row['episode_index']}: "
                f"the expert did not succeed ({row.get(REASON_COLUMN)})"
            )
            continue
        try:
            episodes.append(
                _read_episode(root, info, row, fmap, tasks, tables, videos, shapes, p, a, fps, tolerance_s)
            )
        except LeRobotError as err:
            problems.append(str(err))
    if problems and not skip_bad:
        raise LeRobotError(f"{root}: {len(problems)} bad episode(s):\n  " + "\n  ".join(problems))
    if not episodes:
        raise LeRobotError(f"{root}: no usable episodes")
    sizes = {s[0] for s in shapes.values()} | {s[1] for s in shapes.values()}
    manifest = data.Manifest(
        task=str(source.get("task", root.name)),
        difficulty=str(source.get("difficulty", "")),
        image_size=int(source.get("image_size", max(sizes))),
        cameras=tuple(name for name, _ in fmap.cameras),
        proprio_dim=p,
        action_dim=a,
        episodes=[e.info for e in episodes],
    )
    stats = data.compute_norm_stats([e.state for e in episodes], [e.actions for e in episodes])
    return data.Dataset(root, manifest, episodes, stats, problems)


def _read_episode(
    root: Path,
    info: Mapping[str, Any],
    row: Mapping[str, Any],
    fmap: FeatureMap,
    tasks: Mapping[int, str],
    tables: _Tables,
    videos: Mapping[str, _Frames],
    shapes: Mapping[str, tuple[int, ...]],
    p: int,
    a: int,
    fps: float,
    tolerance_s: float,
) -> data.Episode:
    """One episode's rows and frames, checked against LeRobot's invariants."""
    import pyarrow.compute as pc

    e = int(row["episode_index"])
    start, stop, length = int(row["dataset_from_index"]), int(row["dataset_to_index"]), int(row["length"])
    rel = data_file(row["data/chunk_index"], row["data/file_index"], info["data_path"])
    where = f"{root / rel} episode {e}"
    table = tables.get(row["data/chunk_index"], row["data/file_index"])
    mask = pc.and_(pc.greater_equal(table["index"], start), pc.less(table["index"], stop))
    rows = table.filter(mask).sort_by("index")
    _no_nulls(rows, where)
    n = rows.num_rows
    if stop - start != length or n != length:
        raise LeRobotError(
            f"{where}: length {length}, dataset_from_index..to_index {start}..{stop}, "
            f"but {n} rows in the file"
        )
    if n == 0:
        raise LeRobotError(f"{where}: no frames")
    col = {
        name: rows[name].to_numpy()
        for name in ("episode_index", "index", "frame_index", "timestamp", "task_index")
    }
    if (col["episode_index"] != e).any():
        raise LeRobotError(f"{where}: episode_index: rows of another episode in its index range")
    if (col["frame_index"] != np.arange(n)).any():
        raise LeRobotError(f"{where}: frame_index: expected 0..{n - 1} in order")
    off = np.abs(col["timestamp"].astype(np.float64) - col["frame_index"] / fps)
    if (off > tolerance_s).any():
        raise LeRobotError(
            f"{where}: timestamp: expected frame_index / fps (fps {fps:g}), off by up to {off.max():.6f} s"
        )
    state = _vectors(rows[fmap.state], p, f"{where}: {fmap.state}")  # [N,P]
    action = _vectors(rows[fmap.action], a, f"{where}: {fmap.action}")  # [N,A]
    data.finite_rows(state, f"{where}: {fmap.state}", LeRobotError)
    data.finite_rows(action, f"{where}: {fmap.action}", LeRobotError)
    state, action = state.astype(np.float32), action.astype(np.float32)
    if fmap.demonstration is not None:
        demo = rows[fmap.demonstration].to_numpy(zero_copy_only=False).astype(bool)
    else:
        demo = np.zeros(n, bool)
    td = int(demo.sum())
    if demo[:td].sum() != td:
        raise LeRobotError(f"{where}: {fmap.demonstration}: the prefix frames must come first")
    if td == n:
        raise LeRobotError(f"{where}: {fmap.demonstration}: no execution frame after the prefix")
    if fmap.prompt == "task":
        t = int(col["task_index"][td])
        if t not in tasks:
            raise LeRobotError(f"{where}: task_index {t}: not in {TASKS_PATH}")
        prompt = tasks[t]
    else:
        prompt = rows[fmap.prompt][td].as_py()
        if not isinstance(prompt, str):
            raise LeRobotError(f"{where}: {fmap.prompt}: frame {td}: expected a string, got {shown(prompt)}")
    images: dict[str, np.ndarray] = {}
    for name, key in fmap.cameras:
        if key in videos:
            chunk_col, file_col, from_col, _ = video_columns(key)
            rel_video = video_file(key, row[chunk_col], row[file_col], info["video_path"])
            path = _inside(root, rel_video, f"video of {key!r}")
            frames = videos[key].at(
                path, row[from_col] + col["timestamp"].astype(np.float64), key, tolerance_s, shapes[key]
            )
        else:
            path = root / rel
            frames = _decode_images(rows[key], key, f"{where}: {key}", shapes[key])
        if frames.shape[1:] != shapes[key]:
            raise LeRobotError(
                f"{path}: {key}: frames are {list(frames.shape[1:])}, info.json says {list(shapes[key])}"
            )
        images[name] = frames  # [N,H,W,3]
    tail, meta = row[TAIL_COLUMN], row[META_COLUMN]  # parsed and checked by check_episode_row
    ep_info = data.EpisodeInfo(
        seed=int(row.get(SEED_COLUMN, e)),
        file=rel,
        bytes=0,
        sha256="",
        prompt=prompt,
        demo_frames=td,
        steps=n - td,
        success=bool(row.get(SUCCESS_COLUMN, True)),
        reason=str(row.get(REASON_COLUMN) or ""),
        meta=meta,
        tail_steps=0 if tail is None else len(tail),
    )
    return data.Episode(
        demo_images={c: v[:td] for c, v in images.items()},
        demo_state=state[:td],
        images={c: v[td:] for c, v in images.items()},
        state=state[td:],
        actions=action[td:],
        info=ep_info,
        tail_actions=tail,
    )


__all__ = [
    "CODEBASE_VERSION",
    "FeatureMap",
    "LeRobotError",
    "VideoSettings",
    "Writer",
    "convert",
    "is_lerobot",
    "load",
    "write_dataset",
]
