"""The episode format: round trip, verification of bad files, norm stats."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from t2mem.train import data


def test_round_trip(synthetic_data: Path):
    ds = data.load(synthetic_data)
    assert len(ds.episodes) == 6 and not ds.skipped
    ep = ds.episodes[0]
    assert ep.demo_images["front"].shape == (12, 64, 64, 3) and ep.demo_images["front"].dtype == np.uint8
    assert ep.images["wrist"].shape == (10, 64, 64, 3)
    assert ep.state.shape == (10, 5) and ep.actions.shape == (10, 5) and ep.demo_state.shape == (12, 5)
    assert ep.info.meta["target_cup"] in (0, 1, 2)
    doc = json.loads((synthetic_data / data.MANIFEST).read_text())
    assert doc["format"] == data.FORMAT and [e["seed"] for e in doc["episodes"]] == list(range(6))


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete"])
def test_bad_files_are_reported_not_used(synthetic_data: Path, tmp_path: Path, damage: str):
    root = tmp_path / "ds"
    shutil.copytree(synthetic_data, root)
    victim = root / data.episode_file(3)
    if damage == "truncate":
        victim.write_bytes(victim.read_bytes()[:100])
    elif damage == "flip":
        raw = bytearray(victim.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        victim.write_bytes(bytes(raw))
    else:
        victim.unlink()
    with pytest.raises(data.DataError, match="seed-000003"):
        data.load(root)
    ds = data.load(root, skip_bad=True)
    assert [e.info.seed for e in ds.episodes] == [0, 1, 2, 4, 5]
    assert len(ds.skipped) == 1 and "seed-000003" in ds.skipped[0]
    _, good, problems = data.verify(root)
    assert len(good) == 5 and len(problems) == 1


def test_failed_expert_episodes_are_never_used(synthetic_data: Path, tmp_path: Path):
    root = tmp_path / "ds"
    shutil.copytree(synthetic_data, root)
    m = data.read_manifest(root)
    m.episodes[0] = data.EpisodeInfo(
        **{**m.episodes[0].to_dict(), "success": False, "reason": "step limit reached"}
    )
    data.write_manifest(root, m)
    with pytest.raises(data.DataError, match="did not succeed"):
        data.load(root)
    assert 0 not in [e.info.seed for e in data.load(root, skip_bad=True).episodes]


def test_norm_stats_floor_constant_dims():
    states = [np.array([[0.0, 1.0, 1e-7, 0, 0], [1.0, 1.0, -1e-7, 0, 0]], np.float32)]
    stats = data.compute_norm_stats(states, states)
    assert stats.state.std[0] == pytest.approx(0.5)
    assert stats.state.std[1] == stats.state.std[2] == data.STD_FLOOR


def test_tail_actions_round_trip_and_extend_chunks(tmp_path: Path):
    from t2mem.train import batches
    from t2mem.train.conftest import CAMERAS, synthetic_episode

    demo, frames, actions, _ = synthetic_episode(0)
    tail = [np.full(5, 7.0 + i, np.float32) for i in range(3)]
    info = data.write_episode(
        tmp_path, 0, demo, frames, actions, cameras=CAMERAS, success=True, reason="ok", tail_actions=tail
    )
    manifest = data.Manifest("Synthetic", "easy", 64, CAMERAS, 5, 5, [info])
    ep = data.read_episode(tmp_path, info, manifest)
    assert info.tail_steps == 3 and ep.tail_actions.shape == (3, 5) and ep.steps == len(frames)
    target, valid = batches.chunk(ep, len(frames) - 2, 8)
    np.testing.assert_array_equal(target[2:5], np.stack(tail))  # the tail follows the last two steps
    assert valid.tolist() == [True] * 5 + [False] * 3
    # an entry that promises a tail its file lacks is a shape error, not a silent short chunk
    bad = data.EpisodeInfo(**{**info.to_dict(), "tail_steps": 4})
    with pytest.raises(data.DataError, match="tail_actions"):
        data.read_episode(tmp_path, bad, manifest)


def test_load_any_detects_the_format(synthetic_data: Path, tmp_path: Path):
    from t2mem.train import lerobot

    native = data.load_any(synthetic_data)
    assert [e.info.seed for e in native.episodes] == list(range(6)) and native.root == synthetic_data
    lerobot.convert(synthetic_data, tmp_path / "lr", video=lerobot.VideoSettings(crf=0))
    converted = data.load_any(tmp_path / "lr")
    assert converted.root == tmp_path / "lr" and converted.episodes[0].info.file.startswith("data/chunk-000/")
    np.testing.assert_array_equal(converted.episodes[3].actions, native.episodes[3].actions)
    with pytest.raises(data.DataError, match="feature map applies to LeRobot datasets only"):
        data.load_any(synthetic_data, feature_map=lerobot.FeatureMap())
    with pytest.raises(data.DataError, match="manifest.json: missing"):
        data.load_any(tmp_path)  # neither format
