"""Hostile LeRobot datasets: every malformed value, path, dtype or file is refused by the reader as a
``LeRobotError`` naming the file, the episode (and frame) where there is one, and the key; none is
trained on. ``t2mem-train --data BAD`` exits 2 with that message.

Each case copies a small dataset written by ``t2mem.train.lerobot`` (3 episodes of 12 prefix
frames and 10 execution steps) and damages one thing the way a hand-edited or hostile dataset
could: a cell of a data or episode-metadata row, a column's type, info.json, a file.
"""

from __future__ import annotations

import json
import math
import shutil
import struct
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from t2mem.train import cli, data, lerobot
from t2mem.train.conftest import write_synthetic

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
FRONT = "observation.images.front"
WRIST = "observation.images.wrist"
VIDEO = f"videos/{WRIST}/chunk-000/file-000.mp4"
DATA_T, VIDEO_T = lerobot.DATA_PATH, lerobot.VIDEO_PATH


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    native = write_synthetic(tmp_path_factory.mktemp("native"), episodes=3)
    out = tmp_path_factory.mktemp("lerobot") / "syn"
    lerobot.convert(native, out, video=lerobot.VideoSettings(crf=0))
    return out


@pytest.fixture
def bad(dataset: Path, tmp_path: Path) -> Path:
    root = tmp_path / "bad"
    shutil.copytree(dataset, root)
    return root


# ---------------------------------------------------------------------------------------------
# Damage


def edit_rows(path: Path, edit: Callable[[list[dict[str, Any]]], None], schema: Any = None) -> None:
    """Rewrite a parquet file's rows through ``edit`` (a list of row dicts), in its own schema or
    ``schema``."""
    table = pq.read_table(path)
    rows = table.to_pylist()
    edit(rows)
    pq.write_table(pa.Table.from_pylist(rows, schema=schema or table.schema), path)


def frame_cell(key: str, episode: int, frame: int, value: Any) -> Callable[[Path], None]:
    """Data row (episode, frame): ``key`` set to ``value`` (a whole vector or, with an index
    ``key[j]``, one entry)."""
    name, _, j = key.partition("[")

    def damage(root: Path) -> None:
        def edit(rows: list[dict[str, Any]]) -> None:
            (row,) = [r for r in rows if r["episode_index"] == episode and r["frame_index"] == frame]
            if j:
                row[name][int(j.rstrip("]"))] = value
            else:
                row[name] = value

        edit_rows(root / DATA, edit)

    return damage


def episode_cell(column: str, episode: int, value: Any, type_: Any = None) -> Callable[[Path], None]:
    """meta/episodes row ``episode``: ``column`` set to ``value`` (the column retyped to ``type_``)."""

    def damage(root: Path) -> None:
        table = pq.read_table(root / EPISODES)
        schema = table.schema
        if type_ is not None:
            schema = schema.set(schema.get_field_index(column), pa.field(column, type_))

        def edit(rows: list[dict[str, Any]]) -> None:
            if type_ == pa.string():  # the other rows' values as text
                for r in rows:
                    r[column] = str(r[column])
            rows[episode][column] = value

        edit_rows(root / EPISODES, edit, schema)

    return damage


def retype(column: str, values: Callable[[Any], Any]) -> Callable[[Path], None]:
    """The data file's ``column`` replaced by ``values(column)`` (an Arrow array of another type)."""

    def damage(root: Path) -> None:
        t = pq.read_table(root / DATA)
        i = t.schema.get_field_index(column)
        pq.write_table(t.set_column(i, column, values(t[column])), root / DATA)

    return damage


def info(edit: Callable[[dict[str, Any]], None]) -> Callable[[Path], None]:
    def damage(root: Path) -> None:
        doc = json.loads((root / "meta/info.json").read_text())
        edit(doc)
        (root / "meta/info.json").write_text(json.dumps(doc))

    return damage


def raw(rel: str, content: bytes) -> Callable[[Path], None]:
    def damage(root: Path) -> None:
        (root / rel).write_bytes(content)

    return damage


def moved_out(folder: str, template_key: str, template: str) -> Callable[[Path], None]:
    """The dataset's ``folder`` (data or videos) moved outside it, info.json's ``template_key``
    pointing there: ``{outside}`` in ``template`` is that folder's parent, as an absolute path when
    the template starts with "/", else relative to the root."""

    def damage(root: Path) -> None:
        outside = root.parent / "outside"
        outside.mkdir()
        shutil.move(root / folder, outside / folder)
        where = str(outside).lstrip("/") if template.startswith("/") else "../outside"
        info(lambda d: d.update({template_key: template.replace("{outside}", where)}))(root)

    return damage


def linked_out(rel: str) -> Callable[[Path], None]:
    """The file ``rel`` moved outside the dataset, a symbolic link to it left in its place."""

    def damage(root: Path) -> None:
        target = root.parent / "outside" / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(root / rel, target)
        (root / rel).symlink_to(target)

    return damage


def camera_key_outside(root: Path) -> None:
    """A camera whose feature key climbs out of videos/: its video placed where that leads."""
    key = "../../elsewhere"
    info(lambda d: d["features"].update({key: d["features"][WRIST]}))(root)
    target = root / "videos" / key / "chunk-000/file-000.mp4"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(root / VIDEO, target)

    def rename(rows: list[dict[str, Any]]) -> None:
        for r in rows:
            for c in lerobot.video_columns(WRIST):
                r[c.replace(WRIST, key)] = r[c]

    table = pq.read_table(root / EPISODES)
    rows = table.to_pylist()
    rename(rows)
    pq.write_table(pa.Table.from_pylist(rows), root / EPISODES)


def _png_claiming(width: int, height: int) -> bytes:
    """A 1x1 RGB PNG whose header claims ``width`` x ``height`` pixels (a decompression bomb)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0\0\0\0"))
        + chunk(b"IEND", b"")
    )


def images_in_rows(png: bytes) -> Callable[[Path], None]:
    """The front camera as LeRobot "image" features in the rows, every cell ``png``."""

    def damage(root: Path) -> None:
        info(lambda d: d["features"][FRONT].update(dtype="image"))(root)
        t = pq.read_table(root / DATA)
        kind = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        cells = pa.array([{"bytes": png, "path": None}] * t.num_rows, kind)
        pq.write_table(t.append_column(FRONT, cells), root / DATA)

    return damage


NAN5 = [math.nan] * 5
CASES: list[tuple[str, Callable[[Path], None], tuple[str, ...]]] = [
    # 11: values
    (
        "nan-action",
        frame_cell("action[2]", 1, 14, math.nan),
        (f"{DATA} episode 1", "action: frame 14: expected finite values within +-1e+09, got nan at [2]"),
    ),
    (
        "inf-state",
        frame_cell("observation.state[0]", 0, 3, math.inf),
        (f"{DATA} episode 0", "observation.state: frame 3: expected finite values", "got inf at [0]"),
    ),
    (
        "huge-state",
        frame_cell("observation.state[4]", 2, 20, 1e30),
        (f"{DATA} episode 2", "observation.state: frame 20: expected finite values within +-1e+09", "1e+30"),
    ),
    (
        "null-action",
        frame_cell("action", 1, 13, None),
        (f"{DATA} episode 1", "action: frame 13: expected a value, got null"),
    ),
    (
        "null-entry",
        frame_cell("action[1]", 1, 13, None),
        (f"{DATA} episode 1", "action: frame 13: expected a value, got null"),
    ),
    (
        "null-flag",
        frame_cell("demonstration", 0, 0, None),
        (f"{DATA} episode 0", "demonstration: frame 0: expected a value"),
    ),
    (
        "nan-tail",
        episode_cell("t2mem/tail_actions", 1, [NAN5]),
        (
            f"{EPISODES} episode 1",
            "t2mem/tail_actions: row 0: expected finite values within +-1e+09, got nan",
        ),
    ),
    # 12: paths
    (
        "data-path-up",
        moved_out("data", "data_path", "{outside}/" + DATA_T),
        (
            "meta/info.json: data_path",
            "expected a path inside the dataset",
            "'../outside/data/chunk-000/file-000.parquet'",
        ),
    ),
    (
        "data-path-absolute",
        moved_out("data", "data_path", "/{outside}/" + DATA_T),
        ("meta/info.json: data_path", "expected a path inside the dataset"),
    ),
    (
        "video-path-up",
        moved_out("videos", "video_path", "{outside}/" + VIDEO_T),
        ("meta/info.json: video_path", "expected a path inside the dataset"),
    ),
    (
        "video-path-absolute",
        moved_out("videos", "video_path", "/{outside}/" + VIDEO_T),
        ("meta/info.json: video_path", "expected a path inside the dataset"),
    ),
    (
        "template-field",
        info(lambda d: d.update(data_path="data/{chunk_index.__class__}/{file_index}.parquet")),
        ("meta/info.json: data_path: expected a template of {chunk_index} and {file_index}",),
    ),
    (
        "template-braces",
        info(lambda d: d.update(video_path="videos/{video_key/{chunk_index}")),
        ("meta/info.json: video_path: expected a template of {video_key}, {chunk_index} and {file_index}",),
    ),
    ("camera-key-up", camera_key_outside, ("'../../elsewhere'", "expected a path inside the dataset")),
    ("data-link-out", linked_out(DATA), (DATA, "expected a file inside the dataset", "a link to")),
    ("video-link-out", linked_out(VIDEO), (VIDEO, "expected a file inside the dataset", "a link to")),
    ("episodes-link-out", linked_out(EPISODES), (EPISODES, "expected a file inside the dataset")),
    # 13: dtypes, nulls, garbage
    (
        "int-actions",
        retype(
            "action",
            lambda c: pa.array([[int(x * 1000) for x in r] for r in c.to_pylist()], pa.list_(pa.int64(), 5)),
        ),
        (DATA, "action: expected float32 values (info.json's dtype), got int64"),
    ),
    (
        "double-state",
        retype("observation.state", lambda c: c.cast(pa.list_(pa.float64(), 5))),
        (DATA, "observation.state: expected float32 values (info.json's dtype), got double"),
    ),
    (
        "string-timestamps",
        retype("timestamp", lambda c: pa.array([str(x) for x in c.to_pylist()])),
        (DATA, "timestamp: expected float32 values (info.json's dtype), got string"),
    ),
    (
        "int-flag",
        retype("demonstration", lambda c: c.cast(pa.int64())),
        (DATA, "demonstration: expected bool values (info.json's dtype), got int64"),
    ),
    (
        "null-chunk",
        episode_cell("data/chunk_index", 1, None),
        (f"{EPISODES} episode 1", "data/chunk_index: expected an integer >= 0, got None"),
    ),
    (
        "null-episode-index",
        episode_cell("episode_index", 2, None),
        (EPISODES, "row 2", "episode_index: expected an integer"),
    ),
    (
        "negative-file",
        episode_cell("data/file_index", 0, -1),
        (f"{EPISODES} episode 0", "data/file_index: expected an integer >= 0, got -1"),
    ),
    (
        "string-from-index",
        episode_cell("dataset_from_index", 0, "zero", pa.string()),
        (f"{EPISODES} episode 0", "dataset_from_index: expected an integer >= 0, got 'zero'"),
    ),
    (
        "null-from-timestamp",
        episode_cell(f"videos/{WRIST}/from_timestamp", 1, None),
        (f"{EPISODES} episode 1", f"videos/{WRIST}/from_timestamp: expected a finite number >= 0, got None"),
    ),
    (
        "nan-from-timestamp",
        episode_cell(f"videos/{WRIST}/from_timestamp", 1, math.nan),
        (f"{EPISODES} episode 1", "from_timestamp: expected a finite number >= 0, got nan"),
    ),
    (
        "duplicate-episode",
        episode_cell("episode_index", 2, 1),
        (EPISODES, "episode 1: episode_index: expected each episode once"),
    ),
    (
        "bad-meta-json",
        episode_cell("t2mem/meta", 1, "{not json"),
        (f"{EPISODES} episode 1", "t2mem/meta: expected a JSON object, got invalid JSON"),
    ),
    (
        "meta-not-object",
        episode_cell("t2mem/meta", 1, "[1, 2]"),
        (f"{EPISODES} episode 1", "t2mem/meta: expected a JSON object, got list"),
    ),
    (
        "null-seed",
        episode_cell("t2mem/seed", 0, None),
        (f"{EPISODES} episode 0", "t2mem/seed: expected an integer, got None"),
    ),
    (
        "string-success",
        episode_cell("t2mem/success", 0, "yes", pa.string()),
        (f"{EPISODES} episode 0", "t2mem/success: expected true or false, got 'yes'"),
    ),
    (
        "short-tail",
        episode_cell("t2mem/tail_actions", 1, [[1.0] * 4]),
        (f"{EPISODES} episode 1", "t2mem/tail_actions: row 0: expected 5 values (the action dim), got 4"),
    ),
    (
        "tail-not-rows",
        episode_cell("t2mem/tail_actions", 1, [1.0] * 5, pa.list_(pa.float32())),
        (f"{EPISODES} episode 1", "t2mem/tail_actions: expected a list of [5] rows"),
    ),
    (
        "garbage-data",
        raw(DATA, b"PAR1 not really"),
        (DATA, "expected a Parquet file (data), got an unreadable one"),
    ),
    (
        "garbage-episodes",
        raw(EPISODES, b"\0" * 100),
        (EPISODES, "expected a Parquet file (episode metadata), got an unreadable one"),
    ),
    (
        "garbage-tasks",
        raw("meta/tasks.parquet", b"nope"),
        ("meta/tasks.parquet", "expected a Parquet file (tasks)"),
    ),
    (
        "null-task",
        lambda r: edit_rows(r / "meta/tasks.parquet", lambda rows: rows[0].update(task=None)),
        ("meta/tasks.parquet", "task: expected a string, got None"),
    ),
    (
        "info-deep",
        raw("meta/info.json", b"[" * 100_000 + b"]" * 100_000),
        ("meta/info.json", "nesting: expected objects and arrays at most 32 deep"),
    ),
    ("info-list", raw("meta/info.json", b"[]"), ("meta/info.json", "expected a JSON object, got list")),
    (
        "info-not-utf8",
        raw("meta/info.json", b'{"fps": "\xff"}'),
        ("meta/info.json", "encoding: expected UTF-8 text"),
    ),
    (
        "fps-bool",
        info(lambda d: d.update(fps=True)),
        ("meta/info.json: fps: expected a number in (0, 1000], got True",),
    ),
    (
        "fps-nan",
        info(lambda d: d.update(fps=math.nan)),
        ("meta/info.json: fps: expected a number in (0, 1000], got nan",),
    ),
    (
        "feature-not-object",
        info(lambda d: d["features"].update(action=3)),
        ("meta/info.json: features['action']: expected an object with dtype and shape, got 3",),
    ),
    (
        "state-shape-zero",
        info(lambda d: d["features"]["observation.state"].update(shape=[0])),
        (
            "meta/info.json: features['observation.state'] (state): ",
            "expected a float32/float64 vector [D] with 1 <= D <= 4096",
        ),
    ),
    (
        "camera-shape-negative",
        info(lambda d: d["features"][FRONT].update(shape=[-64, 64, 3])),
        (f"meta/info.json: features['{FRONT}'].shape: expected [height, width, 3]", "got [-64, 64, 3]"),
    ),
    ("t2mem-json", raw("meta/t2mem.json", b"{not json"), ("meta/t2mem.json", "json: expected valid JSON")),
    (
        "t2mem-json-types",
        raw("meta/t2mem.json", b'{"image_size": "big"}'),
        ("meta/t2mem.json: image_size: expected an integer in [1, 4096], got 'big'",),
    ),
    (
        "png-bomb",
        images_in_rows(_png_claiming(100_000, 100_000)),
        (f"{DATA} episode 0", f"{FRONT}: row 0: expected a [64, 64, 3] image", "100000"),
    ),
    (
        "png-size",
        images_in_rows(_png_claiming(2, 2)),
        (f"{DATA} episode 0", f"{FRONT}: row 0: expected a [64, 64, 3] image, got 2 x 2"),
    ),
]


@pytest.mark.parametrize(("damage", "expected"), [pytest.param(c[1], c[2], id=c[0]) for c in CASES])
def test_hostile_datasets_are_refused_naming_file_episode_and_key(bad: Path, damage, expected):
    damage(bad)
    fmap = lerobot.FeatureMap()
    if "elsewhere" in (bad / "meta/info.json").read_text(errors="replace"):  # camera-key-up
        fmap = lerobot.FeatureMap(cameras=(("front", FRONT), ("wrist", "../../elsewhere")))
    with pytest.raises(lerobot.LeRobotError) as err:
        lerobot.load(bad, fmap)
    message = str(err.value)
    for part in expected:
        assert part in message, (part, message)


def test_the_undamaged_copy_loads(bad: Path):
    """The sweep's base: nothing refused when nothing is damaged."""
    ds = lerobot.load(bad)
    assert len(ds.episodes) == 3 and not ds.skipped
    assert all(np.isfinite(e.state).all() and np.isfinite(e.actions).all() for e in ds.episodes)


def test_skip_bad_leaves_out_only_the_episode_with_a_nan(bad: Path):
    frame_cell("action[0]", 1, 15, math.nan)(bad)
    ds = lerobot.load(bad, skip_bad=True)
    assert [e.info.seed for e in ds.episodes] == [0, 2] and len(ds.skipped) == 1
    assert "episode 1" in ds.skipped[0] and "frame 15" in ds.skipped[0]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[" * 100_000 + "]" * 100_000, "feature map: nesting: expected objects and arrays at most 32 deep"),
        ("x" * 5000, "feature map: expected a JSON object or a file holding one"),
        ('{"cameras": {"front": "a"}, "state": null}', "feature map: state: expected a feature key"),
    ],
)
def test_hostile_feature_maps(text: str, match: str):
    with pytest.raises(lerobot.LeRobotError, match=match.replace("[", r"\[").replace("(", r"\(")):
        lerobot.FeatureMap.from_json(text)


# ---------------------------------------------------------------------------------------------
# The native format: the same values and paths


def test_native_nan_and_paths_are_refused(tmp_path: Path):
    root = write_synthetic(tmp_path / "native", episodes=2)
    manifest = data.read_manifest(root)
    ep = data.read_episode(root, manifest.episodes[1], manifest)
    arrays = {"demo_state": ep.demo_state, "state": ep.state, "actions": ep.actions.copy()}
    arrays["actions"][4, 2] = math.nan
    arrays.update({f"demo_{c}": v for c, v in ep.demo_images.items()})
    arrays.update(ep.images)
    path = root / manifest.episodes[1].file
    np.savez_compressed(path, **arrays)
    doc = json.loads((root / "manifest.json").read_text())
    raw_bytes = path.read_bytes()
    import hashlib

    doc["episodes"][1].update(bytes=len(raw_bytes), sha256=hashlib.sha256(raw_bytes).hexdigest())
    (root / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(
        data.DataError, match=r"seed-000001\.npz: array 'actions': frame 4: expected finite values"
    ):
        data.load(root)
    doc["episodes"][1]["file"] = "../" + root.name + "/" + doc["episodes"][1]["file"]
    (root / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(data.DataError, match="expected a path inside the dataset"):
        data.load(root)


def test_native_nan_norm_stats_are_refused_naming_the_file(tmp_path: Path):
    root = write_synthetic(tmp_path / "native", episodes=1)
    doc = json.loads((root / "norm_stats.json").read_text())
    doc["state"]["mean"][0] = math.nan
    (root / "norm_stats.json").write_text(json.dumps(doc))
    with pytest.raises(data.DataError, match=r"norm_stats\.json: state\.mean\[0\]: expected a finite number"):
        data.load(root)


# ---------------------------------------------------------------------------------------------
# The command


@pytest.mark.parametrize("case", ["nan-action", "data-path-up", "null-chunk", "garbage-data", "info-deep"])
def test_train_exits_2_with_the_message(bad: Path, tmp_path: Path, capsys, case: str):
    damage, expected = next((c[1], c[2]) for c in CASES if c[0] == case)
    damage(bad)
    out = tmp_path / "out"
    code = cli.main(["--config", "tiny", "--data", str(bad), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("t2mem-train: ") and all(part in err for part in expected), err
    assert not out.exists()  # nothing trained, nothing written


def test_train_init_from_a_bad_checkpoint_exits_2(dataset: Path, tmp_path: Path, capsys):
    from t2mem import checkpoint
    from t2mem.testing import tiny_policy

    ckpt = checkpoint.save(tiny_policy(0), tmp_path / "ckpt")
    doc = json.loads((ckpt / "config.json").read_text())
    doc["config"]["vlm"]["num_kv_heads"] = 0
    (ckpt / "config.json").write_text(json.dumps(doc))
    code = cli.main(
        ["--data", str(dataset), "--init", str(ckpt), "--out", str(tmp_path / "out"), "--no-progress"]
    )
    err = capsys.readouterr().err
    assert code == 2, err
    assert "config.json: config.vlm.num_kv_heads: expected an integer in [1, 256], got 0" in err, err
