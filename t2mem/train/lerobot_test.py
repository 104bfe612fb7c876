"""LeRobotDataset v3.0: the layout as LeRobot reads it, the round trip, bad inputs.

``read_like_lerobot`` reads a dataset the way LeRobot's ``LeRobotDataset`` does (its path
templates from info.json, the episode-metadata columns, ``hf_dataset[idx]`` over the data files in
sorted order, a frame's picture at ``from_timestamp + timestamp`` decoded after a keyframe seek, the
task by ``tasks.iloc[task_index].name`` through pandas), independently of ``t2mem.train.lerobot``'s
own reader. Videos are written at crf 0 here: a decoded pixel is within 2 of the original (of 255;
the RGB <-> YUV 4:4:4 rounding), which is the image tolerance every comparison below states.
"""

from __future__ import annotations

import dataclasses
import io
import json
import shutil
from pathlib import Path
from typing import Any

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

from t2mem.config import get_config
from t2mem.policy import T2MemPolicy
from t2mem.testing import torch_threads
from t2mem.train import batches, data, lerobot
from t2mem.train.batches import Schedule
from t2mem.train.conftest import CAMERAS, SIZE, synthetic_episode

PIXEL_TOLERANCE = 2  # of 255, at crf 0
LOSSLESS = lerobot.VideoSettings(crf=0)
STANDARD = {
    "timestamp": ("float32", [1]),
    "frame_index": ("int64", [1]),
    "episode_index": ("int64", [1]),
    "index": ("int64", [1]),
    "task_index": ("int64", [1]),
}
INFO_KEYS = {
    "codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "robot_type", "splits",
}  # fmt: skip
STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


@pytest.fixture(scope="module")
def stamped(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic episodes with every frame told apart (a band whose grey level counts the
    frames), so a frame from the wrong time or episode shows."""
    root = tmp_path_factory.mktemp("stamped")
    manifest = data.Manifest("Synthetic", "easy", SIZE, CAMERAS, 5, 5)
    for seed in range(6):
        demo, frames, actions, target = synthetic_episode(seed)
        for i, obs in enumerate(demo + frames):
            for img in obs["images"].values():
                img[:6] = (7 * i + 50 * seed) % 256
        info = data.write_episode(
            root, seed, demo, frames, actions, cameras=CAMERAS, success=True, reason="ok",
            meta={"target_cup": target},
        )  # fmt: skip
        manifest.episodes.append(info)
    data.write_manifest(root, manifest)
    eps = [data.read_episode(root, e, manifest) for e in manifest.episodes]
    data.write_norm_stats(root, data.compute_norm_stats([e.state for e in eps], [e.actions for e in eps]))
    return root


@pytest.fixture(scope="module")
def native(stamped: Path) -> data.Dataset:
    return data.load(stamped)


@pytest.fixture(scope="module")
def converted(stamped: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "syn"
    lerobot.convert(stamped, out, video=LOSSLESS, action_names=["x", "y", "z", "yaw", "grip"])
    return out


@pytest.fixture(scope="module")
def rolled(stamped: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Small file limits and one file per chunk: several data and video files, several chunks."""
    out = tmp_path_factory.mktemp("lerobot") / "rolled"
    lerobot.convert(
        stamped, out, video=LOSSLESS, chunks_size=1, data_files_size_in_mb=0.004,
        video_files_size_in_mb=0.05,
    )  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------
# LeRobot's reading, reproduced


def decode_at(path: Path, ts: float, tolerance: float = 1e-4) -> np.ndarray:
    """The frame uint8 [H,W,3] nearest ``ts`` s, decoded forward from the keyframe before it."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(round(ts / stream.time_base) - 1, backward=True, any_frame=False, stream=stream)
        best, best_off = None, np.inf
        for frame in container.decode(stream):
            t = float(frame.pts * stream.time_base)
            if abs(t - ts) < best_off:
                best, best_off = frame.to_ndarray(format="rgb24"), abs(t - ts)
            if t >= ts:
                break
    assert best_off <= tolerance, f"{path}: nearest frame {best_off} s from {ts}"
    return best


def read_like_lerobot(root: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(info, items): every frame as LeRobotDataset.__getitem__ assembles it."""
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    ep_paths = sorted((root / "meta/episodes").glob("*/*.parquet"))
    episodes = pa.concat_tables([pq.read_table(p) for p in ep_paths]).to_pylist()
    episodes = {e["episode_index"]: e for e in episodes}
    data_paths = sorted((root / "data").glob("*/*.parquet"))
    table = pa.concat_tables([pq.read_table(p) for p in data_paths])  # load_nested_dataset
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    tasks.index.name = "task"
    videos = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    items = []
    for idx, row in enumerate(table.to_pylist()):  # hf_dataset[idx]
        ep = episodes[row["episode_index"]]
        item = dict(row)
        for key in videos:
            path = root / info["video_path"].format(
                video_key=key,
                chunk_index=ep[f"videos/{key}/chunk_index"],
                file_index=ep[f"videos/{key}/file_index"],
            )
            item[key] = decode_at(path, ep[f"videos/{key}/from_timestamp"] + row["timestamp"])
        item["task"] = tasks.iloc[row["task_index"]].name
        item["relative_index"] = idx
        items.append(item)
    return info, items


def check_layout(root: Path, native: data.Dataset) -> dict[str, Any]:
    """The v3.0 invariants, and every frame equal to the native episode's (images within
    ``PIXEL_TOLERANCE``). Returns info.json."""
    info, items = read_like_lerobot(root)
    assert set(info) == INFO_KEYS  # LeRobot's DatasetInfo fields, nothing it would warn about
    feats = info["features"]
    for key, (dtype, shape) in STANDARD.items():
        assert (feats[key]["dtype"], feats[key]["shape"]) == (dtype, shape), key
    cams = [f"observation.images.{c}" for c in native.manifest.cameras]
    for key in cams:
        f = feats[key]
        assert f["dtype"] == "video" and f["shape"] == [64, 64, 3]
        assert f["names"] == ["height", "width", "channels"]
        assert f["info"]["video.codec"] == "h264" and f["info"]["video.fps"] == info["fps"]
        assert (f["info"]["video.height"], f["info"]["video.width"], f["info"]["video.channels"]) == (
            64,
            64,
            3,
        )
    assert feats["demonstration"] == {"dtype": "bool", "shape": [1], "names": None}
    ep_paths = sorted((root / "meta/episodes").glob("*/*.parquet"))
    episodes = pa.concat_tables([pq.read_table(p) for p in ep_paths]).to_pylist()
    assert [e["episode_index"] for e in episodes] == list(range(len(native.episodes)))
    assert info["total_episodes"] == len(episodes) and info["splits"] == {"train": f"0:{len(episodes)}"}
    assert info["total_frames"] == len(items) and info["total_tasks"] == 1
    # frame rows: the global index is the position, episodes contiguous, in order
    assert [it["index"] for it in items] == list(range(len(items)))
    for e, (ep, nat) in enumerate(zip(episodes, native.episodes)):
        n = nat.demo_frames + nat.steps
        assert (ep["length"], ep["dataset_to_index"] - ep["dataset_from_index"]) == (n, n)
        assert ep["tasks"] == [nat.info.prompt] and ep["meta/episodes/chunk_index"] == 0
        data_path = root / info["data_path"].format(
            chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]
        )
        in_file = pq.read_table(data_path).column("index").to_pylist()
        assert set(range(ep["dataset_from_index"], ep["dataset_to_index"])) <= set(in_file)
        rows = items[ep["dataset_from_index"] : ep["dataset_to_index"]]
        assert [r["episode_index"] for r in rows] == [e] * n
        assert [r["frame_index"] for r in rows] == list(range(n))
        np.testing.assert_allclose([r["timestamp"] for r in rows], np.arange(n) / info["fps"], atol=1e-6)
        assert {r["task"] for r in rows} == {nat.info.prompt}
        for key in cams:
            span = ep[f"videos/{key}/to_timestamp"] - ep[f"videos/{key}/from_timestamp"]
            assert span == pytest.approx(n / info["fps"])
        # the frames themselves: prefix first (flagged), then execution steps with their actions
        assert [r["demonstration"] for r in rows] == [True] * nat.demo_frames + [False] * nat.steps
        state = np.array([r["observation.state"] for r in rows], np.float32)
        action = np.array([r["action"] for r in rows], np.float32)
        np.testing.assert_array_equal(state, np.concatenate([nat.demo_state, nat.state]))
        np.testing.assert_array_equal(action[nat.demo_frames :], nat.actions)
        assert not action[: nat.demo_frames].any()
        for cam, key in zip(native.manifest.cameras, cams):
            got = np.stack([r[key] for r in rows]).astype(int)
            want = np.concatenate([nat.demo_images[cam], nat.images[cam]]).astype(int)
            assert np.abs(got - want).max() <= PIXEL_TOLERANCE, (e, key)
    # stats: LeRobot's keys and shapes, over every frame
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(feats)
    for key, s in stats.items():
        assert set(s) == STATS, key
        assert s["count"] == [len(items)], key
        shape = [3, 1, 1] if feats[key]["dtype"] == "video" else feats[key]["shape"]
        assert all(list(np.shape(s[k])) == shape for k in STATS - {"count"}), key
    state = np.array([it["observation.state"] for it in items], np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["observation.state"]["q50"], np.median(state, 0), rtol=1e-12)
    front = np.stack([it[cams[0]] for it in items]) / 255.0
    np.testing.assert_allclose(np.ravel(stats[cams[0]]["mean"]), front.mean((0, 1, 2)), atol=3e-3)
    assert np.ravel(stats[cams[0]]["max"]).max() <= 1.0
    return info


def test_layout_as_lerobot_reads_it(converted: Path, native: data.Dataset):
    info = check_layout(converted, native)
    assert info["features"]["action"]["names"] == ["x", "y", "z", "yaw", "grip"]
    files = sorted(str(p.relative_to(converted)) for p in converted.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/t2mem.json",
        "meta/tasks.parquet",
        "videos/observation.images.front/chunk-000/file-000.mp4",
        "videos/observation.images.wrist/chunk-000/file-000.mp4",
    ]
    schema = pq.read_schema(converted / "data/chunk-000/file-000.parquet")
    assert schema.field("observation.state").type == pa.list_(pa.float32(), 5)  # Sequence(length=5)
    assert schema.field("demonstration").type == pa.bool_() and schema.field("index").type == pa.int64()
    # one row group per episode, as LeRobot's writer keeps shards
    assert pq.ParquetFile(converted / "data/chunk-000/file-000.parquet").num_row_groups == 6
    tasks = pd.read_parquet(converted / "meta/tasks.parquet")
    assert int(tasks.loc["lift the cup"].task_index) == 0  # LeRobot's get_task_index


def test_layout_with_files_rolled_over(rolled: Path, native: data.Dataset):
    check_layout(rolled, native)
    data_files = sorted(str(p.relative_to(rolled)) for p in (rolled / "data").rglob("*.parquet"))
    assert len(data_files) > 1 and data_files[:2] == [
        "data/chunk-000/file-000.parquet",
        "data/chunk-001/file-000.parquet",  # chunks_size 1: the next file opens the next chunk
    ]
    assert len(list((rolled / "videos/observation.images.front").rglob("*.mp4"))) > 1
    episodes = pq.read_table(rolled / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    key = "videos/observation.images.front/"
    starts = [e[key + "from_timestamp"] for e in episodes if e[key + "chunk_index"] > 0]
    assert starts and min(starts) == 0.0  # a new video file starts at 0 s
    assert lerobot.next_file(0, 999, 1000) == (1, 0) and lerobot.next_file(2, 3, 1000) == (2, 4)


@pytest.mark.parametrize("which", ["converted", "rolled"])
def test_reader_gives_the_native_episodes(which: str, request, native: data.Dataset):
    ds = lerobot.load(request.getfixturevalue(which))
    assert not ds.skipped and ds.manifest.same_kind(native.manifest)
    assert ds.norm_stats == native.norm_stats  # from the same float32 execution frames
    for got, want in zip(ds.episodes, native.episodes, strict=True):
        for name in ("demo_state", "state", "actions"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))  # bit-equal
        for cam in native.manifest.cameras:
            for name in ("demo_images", "images"):
                a, b = getattr(got, name)[cam].astype(int), getattr(want, name)[cam].astype(int)
                assert a.shape == b.shape and np.abs(a - b).max() <= PIXEL_TOLERANCE
        keep = ("seed", "prompt", "demo_frames", "steps", "success", "meta", "tail_steps")
        assert all(getattr(got.info, k) == getattr(want.info, k) for k in keep)


def test_native_and_lerobot_give_the_same_training_batches(converted: Path, native: data.Dataset):
    ds = lerobot.load(converted)
    with torch_threads(1):
        policy = T2MemPolicy(get_config("tiny"), norm_stats=native.norm_stats, seed=0)
        sched = Schedule(demo_stride=4, demo_offset=1, write_stride=4, execution_horizon=8)
        for source in (native, ds):
            assert len(source.episodes) == 6
        plans = [batches.sequence_plan(native.episodes, e, sched, np.random.default_rng(e)) for e in range(6)]
        again = [batches.sequence_plan(ds.episodes, e, sched, np.random.default_rng(e)) for e in range(6)]
        assert plans == again
        padded = batches.pad_plans(plans)
        cfg = policy.cfg
        noise, tau = torch.randn(6, cfg.horizon, cfg.action_pad_dim), torch.full((6,), 0.5)
        for k in range(len(padded[0])):
            steps = [p[k] for p in padded]
            a = batches.step_inputs(policy, native.episodes, steps, noise, tau)
            b = batches.step_inputs(policy, ds.episodes, steps, noise, tau)
            assert torch.equal(a.obs.state, b.obs.state) and torch.equal(a.obs.tokens, b.obs.tokens)
            assert torch.equal(a.write, b.write) and torch.equal(a.weight, b.weight)
            if a.actions is not None:
                assert torch.equal(a.actions, b.actions) and torch.equal(a.valid, b.valid)
            else:
                assert b.actions is None
            diff = (a.obs.images.int() - b.obs.images.int()).abs().max().item()
            assert diff <= PIXEL_TOLERANCE
        frames = batches.sample_frames(
            native.episodes, 16, np.random.default_rng(3), demo_view=0.5, view_frames=4
        )
        assert frames == batches.sample_frames(ds.episodes, 16, np.random.default_rng(3), 0.5, 4)


def test_tail_actions_and_episode_facts_survive(tmp_path: Path):
    native = tmp_path / "native"
    demo, frames, actions, target = synthetic_episode(0)
    tail = [np.full(5, 7.0 + i, np.float32) for i in range(3)]
    ok = data.write_episode(
        native, 0, demo, frames, actions, cameras=CAMERAS, success=True, reason="lifted",
        meta={"target_cup": target}, tail_actions=tail,
    )  # fmt: skip
    failed = data.write_episode(
        native, 1, demo, frames, actions, cameras=CAMERAS, success=False, reason="late"
    )
    manifest = data.Manifest("Synthetic", "easy", 64, CAMERAS, 5, 5, [ok, failed])
    data.write_manifest(native, manifest)
    info = lerobot.convert(native, tmp_path / "lr", video=LOSSLESS)
    assert info["total_episodes"] == 1  # a failed expert episode is not training data
    (ep,) = lerobot.load(tmp_path / "lr").episodes
    np.testing.assert_array_equal(ep.tail_actions, np.stack(tail))
    assert ep.info.tail_steps == 3 and ep.info.reason == "lifted" and ep.info.meta == {"target_cup": target}
    target_chunk, valid = batches.chunk(ep, len(frames) - 2, 8)
    np.testing.assert_array_equal(target_chunk[2:5], np.stack(tail))
    assert valid.tolist() == [True] * 5 + [False] * 3


# ---------------------------------------------------------------------------------------------
# Other datasets: the feature map


def test_a_foreign_dataset_through_a_feature_map(converted: Path, tmp_path: Path, native: data.Dataset):
    """A dataset with other names and no prefix flag (every frame an execution step)."""
    root = tmp_path / "foreign"
    shutil.copytree(converted, root)
    info = json.loads((root / "meta/info.json").read_text())
    rename = {"observation.images.front": "observation.images.image", "observation.state": "state"}
    info["features"] = {rename.get(k, k): v for k, v in info["features"].items() if k != "demonstration"}
    (root / "meta/info.json").write_text(json.dumps(info))
    shutil.move(root / "videos/observation.images.front", root / "videos/observation.images.image")
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    eps = pq.read_table(ep_path)
    eps = eps.drop_columns([c for c in eps.column_names if c.startswith("t2mem/")])
    front = "observation.images.front"
    eps = eps.rename_columns([c.replace(front, rename[front]) for c in eps.column_names])
    pq.write_table(eps, ep_path)
    path = root / "data/chunk-000/file-000.parquet"
    rows = pq.read_table(path).drop_columns(["demonstration"])
    pq.write_table(rows.rename_columns([rename.get(c, c) for c in rows.column_names]), path)
    (root / "meta/t2mem.json").unlink()
    with pytest.raises(lerobot.LeRobotError, match="'observation.state' \\(state\\) missing"):
        lerobot.load(root)
    fmap = lerobot.FeatureMap.from_json(
        '{"cameras": {"front": "observation.images.image", "wrist": "observation.images.wrist"},'
        ' "state": "state", "demonstration": null}'
    )
    ds = lerobot.load(root, fmap)
    assert ds.manifest.cameras == ("front", "wrist") and ds.manifest.task == "foreign"
    ep, nat = ds.episodes[0], native.episodes[0]
    assert ep.demo_frames == 0 and ep.steps == nat.demo_frames + nat.steps
    np.testing.assert_array_equal(ep.state, np.concatenate([nat.demo_state, nat.state]))
    assert ep.info.seed == 0 and ep.tail_actions is None


def test_image_features_in_the_rows(converted: Path, tmp_path: Path, native: data.Dataset):
    """LeRobot's other camera storage: PNG bytes in the data rows (dtype "image"), read losslessly."""
    root = tmp_path / "images"
    shutil.copytree(converted, root)
    key = "observation.images.front"
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][key] = {"dtype": "image", "shape": [64, 64, 3], "names": ["height", "width", "channels"]}
    (root / "meta/info.json").write_text(json.dumps(info))
    shutil.rmtree(root / "videos" / key)
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    eps = pq.read_table(ep_path)
    pq.write_table(eps.drop_columns([c for c in eps.column_names if c.startswith(f"videos/{key}/")]), ep_path)
    pngs = []
    for ep in native.episodes:
        for img in np.concatenate([ep.demo_images["front"], ep.images["front"]]):
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="PNG")
            pngs.append({"bytes": buf.getvalue(), "path": None})
    path = root / "data/chunk-000/file-000.parquet"
    rows = pq.read_table(path)
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    pq.write_table(rows.append_column(key, pa.array(pngs, image_type)), path)
    ds = lerobot.load(root)
    for got, want in zip(ds.episodes, native.episodes, strict=True):
        np.testing.assert_array_equal(got.images["front"], want.images["front"])  # PNG: exact
        np.testing.assert_array_equal(got.demo_images["front"], want.demo_images["front"])
        assert np.abs(got.images["wrist"].astype(int) - want.images["wrist"]).max() <= PIXEL_TOLERANCE
    broken = rows.append_column(
        key, pa.array([{"bytes": b"not a png", "path": None}] * len(pngs), image_type)
    )
    pq.write_table(broken, path)
    with pytest.raises(lerobot.LeRobotError, match="observation.images.front: row 0: unreadable image"):
        lerobot.load(root)


# ---------------------------------------------------------------------------------------------
# Bad inputs: typed errors naming the key or file


def _edit_info(root: Path, edit) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        ("no_state_feature", r"'observation.state' \(state\) missing"),
        ("state_shape", r"observation.state: expected 7 values a row"),
        (
            "camera_dtype",
            r"features\['observation.images.front'\] \(camera 'front'\): expected dtype 'video'",
        ),
        ("image_column", r"column\(s\) \['observation.images.front'\] missing"),
        ("version", r"codebase_version: expected 'v3.0', got 'v2.1'"),
        ("no_video", r"file-000.mp4: missing \(video of 'observation.images.wrist'\)"),
        ("bad_video", r"file-000.mp4: unreadable video of 'observation.images.wrist'"),
        ("no_data", r"data/chunk-000/file-000.parquet: missing \(data file\)"),
        ("no_tasks", r"meta/tasks.parquet: missing"),
        ("episode_column", r"column\(s\) \['dataset_to_index'\] missing"),
        ("timestamps", r"timestamp: expected frame_index / fps"),
        ("frame_order", r"frame_index: expected 0..21 in order"),
    ],
)
def test_bad_datasets_raise_typed_errors(converted: Path, tmp_path: Path, damage: str, match: str):
    root = tmp_path / "bad"
    shutil.copytree(converted, root)
    data_path = root / "data/chunk-000/file-000.parquet"
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    if damage == "no_state_feature":
        _edit_info(root, lambda i: i["features"].pop("observation.state"))
    elif damage == "state_shape":
        _edit_info(root, lambda i: i["features"]["observation.state"].update(shape=[7]))
    elif damage == "camera_dtype":
        _edit_info(root, lambda i: i["features"]["observation.images.front"].update(dtype="float32"))
    elif damage == "image_column":  # declared as images in the rows, but the rows have none
        _edit_info(root, lambda i: i["features"]["observation.images.front"].update(dtype="image"))
    elif damage == "version":
        _edit_info(root, lambda i: i.update(codebase_version="v2.1"))
    elif damage == "no_video":
        (root / "videos/observation.images.wrist/chunk-000/file-000.mp4").unlink()
    elif damage == "bad_video":
        (root / "videos/observation.images.wrist/chunk-000/file-000.mp4").write_bytes(b"\0" * 4096)
    elif damage == "no_data":
        data_path.unlink()
    elif damage == "no_tasks":
        (root / "meta/tasks.parquet").unlink()
    elif damage == "episode_column":
        pq.write_table(pq.read_table(ep_path).drop_columns(["dataset_to_index"]), ep_path)
    else:
        t = pq.read_table(data_path)
        if damage == "timestamps":
            ts = pa.array(t["timestamp"].to_numpy() + np.float32(0.01))
            t = t.set_column(t.schema.get_field_index("timestamp"), "timestamp", ts)
        else:
            fi = t["frame_index"].to_numpy().copy()
            fi[[3, 4]] = fi[[4, 3]]
            t = t.set_column(t.schema.get_field_index("frame_index"), "frame_index", pa.array(fi))
        pq.write_table(t, data_path)
    fmap = lerobot.FeatureMap()
    if damage == "camera_dtype":  # named by the map: the defaults take only video and image features
        fmap = lerobot.FeatureMap(cameras=(("front", "observation.images.front"),))
    with pytest.raises(lerobot.LeRobotError, match=match):
        lerobot.load(root, fmap)
    assert isinstance(lerobot.LeRobotError("x"), data.DataError)


def test_skip_bad_leaves_out_only_the_bad_episode(converted: Path, tmp_path: Path):
    root = tmp_path / "bad"
    shutil.copytree(converted, root)
    path = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    ts = t["timestamp"].to_numpy().copy()
    ts[t["episode_index"].to_numpy() == 2] += np.float32(0.5)
    pq.write_table(t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts)), path)
    with pytest.raises(lerobot.LeRobotError, match="episode 2: timestamp"):
        lerobot.load(root)
    ds = lerobot.load(root, skip_bad=True)
    assert [e.info.seed for e in ds.episodes] == [0, 1, 3, 4, 5] and len(ds.skipped) == 1


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('{"camera": {}}', r"unknown key\(s\) \['camera'\]"),
        ('{"cameras": ["a"]}', "cameras: expected"),
        ('{"state": 3}', "state: expected a feature key"),
        ("{not json", "feature map: json: expected valid JSON"),
    ],
)
def test_bad_feature_maps(text: str, match: str):
    with pytest.raises(lerobot.LeRobotError, match=match):
        lerobot.FeatureMap.from_json(text)


def test_feature_map_from_a_file_and_a_missing_camera(converted: Path, tmp_path: Path):
    path = tmp_path / "map.json"
    path.write_text('{"cameras": {"front": "observation.images.left"}}')
    with pytest.raises(lerobot.LeRobotError, match=r"'observation.images.left' \(camera 'front'\) missing"):
        lerobot.load(converted, lerobot.FeatureMap.from_json(str(path)))


def test_writer_refuses_to_replace_other_directories(stamped: Path, tmp_path: Path):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    with pytest.raises(lerobot.LeRobotError, match="not a LeRobot dataset"):
        lerobot.convert(stamped, out)
    assert (out / "notes.txt").read_text() == "keep" and not (tmp_path / "precious.partial").exists()


def test_nearest_index():
    times = np.array([0.0, 0.05, 0.1, 0.15])
    assert lerobot.nearest_index(times, np.array([-1.0, 0.0, 0.024, 0.026, 0.1, 9.0])).tolist() == [
        0,
        0,
        0,
        1,
        2,
        3,
    ]
    assert lerobot.nearest_index(np.array([0.5]), np.array([0.0, 0.5, 2.0])).tolist() == [0, 0, 0]


def test_writer_refuses_a_bad_episode_whole(native: data.Dataset, tmp_path: Path):
    ep = native.episodes[0]
    w = lerobot.Writer(tmp_path / "w", cameras=CAMERAS, image_size=SIZE, proprio_dim=5, action_dim=5)
    small = dataclasses.replace(ep, images={**ep.images, "wrist": ep.images["wrist"][:, :32]})
    with pytest.raises(
        lerobot.LeRobotError, match=r"images: camera 'wrist': expected uint8 \[10, 64, 64, 3\]"
    ):
        w.add(small)
    with pytest.raises(lerobot.LeRobotError, match=r"actions: expected shape \[10, 5\], got \[10, 4\]"):
        w.add(dataclasses.replace(ep, actions=ep.actions[:, :4]))
    assert not [p for p in (tmp_path / "w").rglob("*") if p.is_file()]  # nothing written
    w.add(ep)
    assert w.close()["total_episodes"] == 1
    with pytest.raises(ValueError, match="state_names: expected 5 names, got 2"):
        lerobot.Writer(tmp_path / "v", cameras=CAMERAS, image_size=SIZE, proprio_dim=5, action_dim=5,
                       state_names=["x", "y"])  # fmt: skip
