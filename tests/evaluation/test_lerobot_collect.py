"""``t2mem-collect --format lerobot`` and ``--convert``: expert episodes as a LeRobotDataset v3.0,
equal to the native record (state, actions, tails bit-equal; pixels within 2 of 255 at crf 0), and
a few training updates on it through ``t2mem-train``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from t2mem.train import data, lerobot
from t2mem_evaluation import collect, report

PIXEL_TOLERANCE = 2  # of 255, at crf 0 (RGB <-> YUV 4:4:4 rounding)


@pytest.fixture(scope="module")
def collected(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "vu"
    argv = ["--episodes", "2", "--out", str(out), "--image-size", "32", "--tail-steps", "4"]
    assert collect.main([*argv, "--format", "lerobot", "--crf", "0"]) == 0
    return out


def test_collect_writes_the_native_record_and_the_lerobot_dataset(collected: Path):
    native = data.load(collected.with_name("vu-native"))
    ds = lerobot.load(collected)
    info = json.loads((collected / "meta/info.json").read_text())
    assert info["fps"] == 20 and info["robot_type"] == "t2mem-mujoco"
    assert info["features"]["action"]["names"] == ["x", "y", "z", "yaw", "gripper"]
    assert info["features"]["observation.state"]["names"] == list(collect.STATE_NAMES)
    assert info["features"]["observation.images.front"]["shape"] == [32, 32, 3]
    assert ds.manifest.same_kind(native.manifest) and ds.norm_stats == native.norm_stats
    for got, want in zip(ds.episodes, native.episodes, strict=True):
        assert got.demo_frames == want.demo_frames == 66 and got.steps == want.steps
        np.testing.assert_array_equal(got.state, want.state)
        np.testing.assert_array_equal(got.actions, want.actions)
        np.testing.assert_array_equal(got.demo_state, want.demo_state)
        np.testing.assert_array_equal(got.tail_actions, want.tail_actions)  # the expert's plan, 4 steps
        assert got.info.prompt == want.info.prompt and got.info.meta == want.info.meta
        for cam in native.manifest.cameras:
            for name in ("demo_images", "images"):
                a, b = getattr(got, name)[cam].astype(int), getattr(want, name)[cam].astype(int)
                assert np.abs(a - b).max() <= PIXEL_TOLERANCE, (cam, name)


def test_convert_writes_the_same_dataset(collected: Path, tmp_path: Path):
    out = tmp_path / "again"
    assert collect.main(["--convert", str(collected.with_name("vu-native")), "--format", "lerobot",
                         "--crf", "0", "--out", str(out)]) == 0  # fmt: skip
    a, b = lerobot.load(collected), lerobot.load(out)
    for x, y in zip(a.episodes, b.episodes, strict=True):
        np.testing.assert_array_equal(x.state, y.state)
        assert all(np.abs(x.images[c].astype(int) - y.images[c]).max() <= PIXEL_TOLERANCE for c in x.images)
    first = json.loads((collected / "meta/info.json").read_text())
    assert json.loads((out / "meta/info.json").read_text()) == first


def test_convert_usage_errors(tmp_path: Path, capsys):
    for argv, field in (
        (["--convert", str(tmp_path), "--out", str(tmp_path / "o")], "--convert: expected --format lerobot"),
        (["--convert", str(tmp_path), "--format", "lerobot", "--out", str(tmp_path / "o")], "manifest.json"),
        (["--episodes", "1", "--native", str(tmp_path), "--out", str(tmp_path / "o")], "--native"),
        (["--out", str(tmp_path / "o")], "--episodes"),
        (["--episodes", "1", "--crf", "99", "--out", str(tmp_path / "o")], "--crf"),
    ):
        with pytest.raises(SystemExit) as exc:
            collect.main(argv)
        assert exc.value.code == 2 and field in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_train_a_few_updates_on_the_collected_lerobot_dataset(collected: Path, tmp_path: Path):
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    out = tmp_path / "ckpt"
    cmd = [
        sys.executable, "-m", "t2mem.train.cli", "--config", "tiny", "--threads", "1", "--no-progress",
        "--data", str(collected), "--out", str(out), "--recipe", "test", "--set", "demo_offset=2",
    ]  # fmt: skip
    run = subprocess.run(
        cmd, capture_output=True, text=True, timeout=240, env={**env, "OMP_NUM_THREADS": "1"}
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    assert "on 2 episodes of VideoUnmask easy" in run.stdout
    training = json.loads((out / "training.json").read_text())
    assert training["updates"] == 4 and training["data"]["root"] == str(collected)
    losses = [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert losses and all(np.isfinite(losses))
    # the run's training figure, from the rows the trainer wrote
    assert report.main(["--run", str(out)]) == 0
    assert (out / "training.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
