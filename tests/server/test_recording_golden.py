"""A recording as LeRobot 0.6.1 itself reads it: ``recording_golden/lerobot-0.6.1.json`` is every
item ``LeRobotDataset(repo_id, root=recorded)`` gave for the committed ``recording_golden/recorded``
(made once by ``recording_golden/make_golden.py``, which needs LeRobot and is not run here).

t2mem's reader must see the same frames in those files, and today's writer, given the same calls,
must write files that read as those items: a change of layout, column type, row order or task
table that LeRobot would read differently fails here.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from t2mem.train import lerobot
from t2mem_server.recorded import read_episodes, seed_to_column

GOLDEN = Path(__file__).resolve().parent / "recording_golden"
LEROBOT = json.loads((GOLDEN / "lerobot-0.6.1.json").read_text())


def _make_golden() -> Any:
    spec = importlib.util.spec_from_file_location("recording_make_golden", GOLDEN / "make_golden.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pixels_sha(image: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(image, np.uint8).tobytes()).hexdigest()


def items_as_lerobot_reads_them(root: Path) -> list[dict[str, Any]]:
    """Each frame as ``LeRobotDataset.__getitem__`` gives it (rows in ``index`` order, every
    feature of info.json, images decoded to pixels, ``task`` from meta/tasks), in the golden's form."""
    info = json.loads((root / "meta/info.json").read_text())
    table = pa.concat_tables(
        [pq.read_table(p) for p in sorted((root / "data").glob("chunk-*/file-*.parquet"))]
    )
    tasks = lerobot.read_tasks(root)
    items = []
    for row in sorted(table.to_pylist(), key=lambda r: r["index"]):
        item: dict[str, Any] = {}
        for key, feature in info["features"].items():
            if feature["dtype"] == "image":
                with Image.open(io.BytesIO(row[key]["bytes"])) as img:
                    item[key] = _pixels_sha(np.asarray(img.convert("RGB")))
            else:
                item[key] = row[key]
        item["task"] = tasks[row["task_index"]]
        items.append(item)
    return items


def test_lerobot_and_t2mems_reader_see_the_same_frames():
    recorded = GOLDEN / "recorded"
    episodes = list(read_episodes(recorded))
    assert [e.episode_id for e in episodes] == LEROBOT["episode_ids"]
    assert [e.principal for e in episodes] == LEROBOT["principals"]
    frames = [f for e in episodes for f in e.frames]
    assert len(frames) == LEROBOT["len"] == 8 and LEROBOT["num_episodes"] == 2
    for f, item in zip(frames, LEROBOT["items"], strict=True):
        for cam, image in f.images.items():
            assert _pixels_sha(image) == item[lerobot.CAMERA_PREFIX + cam]
        assert f.state.tolist() == item["observation.state"]
        assert (f.step, f.act, f.prompt) == (item["t2mem.step"], item["t2mem.act"], item["task"])
        assert (f.write, f.wrote, f.writes_enabled) == (
            item["t2mem.write"], item["t2mem.wrote"], item["t2mem.writes_enabled"],
        )  # fmt: skip
        assert seed_to_column(f.noise_seed) == item["t2mem.noise_seed"]
        assert round(f.time_s * 1e6) == item["t2mem.time_us"]  # to the microsecond in both
        if f.act:
            assert f.actions.tolist() == item["t2mem.actions"] and f.actions[0].tolist() == item["action"]
    assert {f.noise_seed for f in frames if f.act} == {(1 << 64) - 1, (1 << 64) - 2, 0, 1}


def test_todays_writer_writes_what_lerobot_read(tmp_path):
    root = tmp_path / "recorded"
    _make_golden().record(root)
    info = json.loads((root / "meta/info.json").read_text())
    golden_info = json.loads((GOLDEN / "recorded/meta/info.json").read_text())
    assert sorted(info["features"]) == LEROBOT["features"]
    assert info["features"] == golden_info["features"]
    assert (info["total_frames"], info["total_episodes"], info["fps"]) == (
        LEROBOT["len"],
        2,
        golden_info["fps"],
    )
    assert items_as_lerobot_reads_them(root) == LEROBOT["items"]


def test_the_stand_in_reads_the_committed_files_as_lerobot_did():
    """``items_as_lerobot_reads_them`` (what the writer's test compares) gives LeRobot's own items
    for the files LeRobot read."""
    assert items_as_lerobot_reads_them(GOLDEN / "recorded") == LEROBOT["items"]
