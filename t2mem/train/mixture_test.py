"""Several datasets in one run: ``--data`` parsing, sampling by weight, union norm stats,
incompatible datasets refused, resume bit-exact (and refused with another list), the record of
every dataset in ``training.json``. Two toy tasks (``conftest.py``): the synthetic VideoUnmask
(6 episodes with a prefix) and the synthetic ButtonUnmask (3 episodes without one)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from t2mem.config import get_config
from t2mem.policy import T2MemPolicy
from t2mem.testing import perturb, torch_threads
from t2mem.train import data, mixture, recipe, state
from t2mem.train.conftest import write_synthetic, write_synthetic_button
from t2mem.train.trainer import TRAINING_INFO, DataMismatchError, Trainer


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def video(synthetic_data: Path) -> data.Dataset:
    return data.load(synthetic_data)


@pytest.fixture(scope="module")
def button(synthetic_button_data: Path) -> data.Dataset:
    return data.load(synthetic_button_data)


def make_policy(mix: mixture.Mixture, seed: int = 0) -> T2MemPolicy:
    return perturb(T2MemPolicy(get_config("tiny"), norm_stats=mix.norm_stats, seed=seed), seed).train()


def test_parse_source():
    assert mixture.parse_source("out/data/vu") == mixture.Source(Path("out/data/vu"))
    assert mixture.parse_source("out/data/vu:0.5") == mixture.Source(Path("out/data/vu"), 0.5)
    assert mixture.parse_source("out/data/vu:2") == mixture.Source(Path("out/data/vu"), 2.0)
    assert mixture.parse_source("a:b/vu") == mixture.Source(Path("a:b/vu"))  # not a number: a path
    for bad in ("vu:0", "vu:-1", "vu:nan", "vu:inf"):
        with pytest.raises(mixture.SourceError, match="expected a finite number > 0"):
            mixture.parse_source(bad)


def test_load_sources_mixes_native_and_lerobot(synthetic_data, synthetic_button_data, tmp_path):
    from t2mem.train import lerobot

    lerobot.convert(synthetic_button_data, tmp_path / "lr")
    fmap = lerobot.FeatureMap.from_json("{}")  # the defaults: applies to the LeRobot one only
    parts, weights = mixture.load_sources([str(synthetic_data), f"{tmp_path / 'lr'}"], feature_map=fmap)
    assert weights is None and [p.manifest.task for p in parts] == ["Synthetic", "SyntheticButton"]
    assert [len(p.episodes) for p in parts] == [6, 3] and parts[1].episodes[0].demo_frames == 0
    mix = mixture.combine(parts)
    assert mix.summary()["datasets"][1]["seed_runs"] == [[500, 502]]  # the seeds came through
    parts, weights = mixture.load_sources([f"{synthetic_data}:1", f"{tmp_path / 'lr'}:3"])
    assert weights == [1.0, 3.0]
    with pytest.raises(data.DataError, match="feature map applies to LeRobot datasets only"):
        mixture.load_sources([str(synthetic_data)], feature_map=fmap)
    with pytest.raises(mixture.SourceError, match="without: " + str(synthetic_data)):
        mixture.load_sources([str(synthetic_data), f"{tmp_path / 'lr'}:3"])


def test_sampling_follows_the_weights(video, button):
    rng = np.random.default_rng(0)
    n = 6000
    default = mixture.combine([video, button])  # by episode count: 6 / 9
    assert default.probabilities.tolist() == pytest.approx([6 / 9, 3 / 9])
    weighted = mixture.combine([video, button], [1.0, 3.0])
    for mix, share in ((default, 6 / 9), (weighted, 1 / 4)):
        rows = mix.sample_episodes(n, rng)
        from_video = float(np.mean(rows < len(video.episodes)))
        assert abs(from_video - share) < 0.03, (from_video, share)  # binomial sd at n=6000: ~0.006
        frames = mix.sample_frames(n, rng)
        from_video = float(np.mean([f.episode < len(video.episodes) for f in frames]))
        assert abs(from_video - share) < 0.03, (from_video, share)
        # within a dataset: every episode and every frame index can be drawn, none outside
        assert set(rows.tolist()) == set(range(len(mix.episodes)))
        assert all(0 <= f.index < mix.episodes[f.episode].steps for f in frames)
    # equal weights: Stage-1 frames are per dataset, not per frame (button has 42 of 102 frames)
    even = mixture.combine([video, button], [1.0, 1.0])
    frames = even.sample_frames(n, rng)
    assert abs(np.mean([f.episode >= 6 for f in frames]) - 0.5) < 0.03
    # demo-view rows come only from episodes with a prefix; the button task's rows stay execution frames
    frames = even.sample_frames(n, rng, demo_view=0.5, view_frames=4)
    demo = [f for f in frames if f.demo]
    assert demo and all(f.episode < 6 and f.index <= 4 for f in demo)
    assert abs(len(demo) / n - 0.25) < 0.03
    assert abs(np.mean([f.episode >= 6 for f in frames]) - 0.5) < 0.03
    # with first_without_prefix, the button task's views are its episodes' step-0 frames instead
    frames = even.sample_frames(
        n, np.random.default_rng(5), demo_view=0.5, view_frames=4, first_without_prefix=True
    )
    first = [f for f in frames if f.episode >= 6 and f.index == 0 and not f.demo]
    assert abs(len(first) / n - 0.25) < 0.04  # a plain draw of step 0 is 1 in ~7 of the button's rows
    assert abs(len([f for f in frames if f.demo]) / n - 0.25) < 0.03


def test_one_dataset_draws_what_it_always_drew(video):
    """A mixture of one is the single-dataset trainer: the same draws from the same generator."""
    from t2mem.train import batches

    one = mixture.Mixture([video], [5.0])  # a weight changes nothing with one dataset
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    assert one.sample_episodes(16, a).tolist() == b.integers(len(video.episodes), size=16).tolist()
    assert one.sample_frames(16, a, 0.5, 4) == batches.sample_frames(video.episodes, 16, b, 0.5, 4)
    assert one.norm_stats == video.norm_stats
    assert one.summary() == mixture.dataset_summary(video)
    assert set(one.summary()) == {"root", "task", "difficulty", "image_size", "episodes", "seeds", "steps"}


def test_union_norm_stats(video, button):
    mix = mixture.combine([video, button])
    a = np.concatenate([e.actions for e in video.episodes])  # [Ta,5]
    b = np.concatenate([e.actions for e in button.episodes])  # [Tb,5]
    union = (len(a) * a.mean(0) + len(b) * b.mean(0)) / (len(a) + len(b))
    np.testing.assert_allclose(mix.norm_stats.actions.mean, union, rtol=1e-6)
    assert not np.allclose(mix.norm_stats.actions.mean, video.norm_stats.actions.mean)
    assert mix.norm_stats.mode == "mean_std"


def test_incompatible_datasets_are_refused(video, tmp_path):
    small = data.load(write_synthetic(tmp_path / "small", 2, size=32))
    with pytest.raises(mixture.IncompatibleDataError) as err:
        mixture.combine([video, small])
    assert err.value.field == "image_size" and err.value.dataset == small.root
    assert (err.value.got, err.value.expected) == (32, 64)
    assert str(small.root) in str(err.value) and "image_size 32" in str(err.value)
    other = data.load(write_synthetic(tmp_path / "other", 2))
    other.manifest.proprio_dim = 7  # as a dataset of another robot would declare
    with pytest.raises(mixture.IncompatibleDataError, match="proprio_dim 7 differs") as err:
        mixture.combine([video, other])
    assert err.value.field == "proprio_dim"
    other.manifest.proprio_dim, other.manifest.cameras = 5, ("front",)
    with pytest.raises(mixture.IncompatibleDataError, match=r"cameras \['front'\] differs"):
        mixture.combine([video, other])
    with pytest.raises(data.DataError, match="given twice"):
        mixture.combine([video, data.load(video.root)])


def test_resume_is_bit_exact_with_two_datasets(video, button, tmp_path):
    mix = mixture.combine([video, button], [2.0, 1.0])
    # stage1 3, memory 1, policy 1; demo-view frames and a drawn demo offset exercise every draw
    r = recipe.get_recipe("test", stage1_updates=3, demo_offset=None, sequence_batch=4)
    # the run's draws (update u's generator is seeded with (seed, u)) take from both datasets
    rows = [int(e) for u in (3, 4) for e in mix.sample_episodes(4, np.random.default_rng([0, u]))]
    frames = [
        f.episode for u in (0, 1, 2) for f in mix.sample_frames(4, np.random.default_rng([0, u]), 0.5, 24)
    ]
    assert min(rows) < 6 <= max(rows) and min(frames) < 6 <= max(frames), (rows, frames)
    straight = make_policy(mix)
    Trainer(straight, mix, r, tmp_path / "a", progress=False, save_every=100).run()
    first = make_policy(mix)
    Trainer(first, mix, r, tmp_path / "b", progress=False, save_every=100).run(until=2)
    resumed = make_policy(mix, seed=1)  # different weights: everything must come from the save
    again = mixture.combine([data.load(video.root), data.load(button.root)], [2.0, 1.0])  # reloaded
    t = Trainer(resumed, again, r, tmp_path / "b", progress=False, resume=True)
    assert t.update == 2
    t.run()
    a, b = dict(straight.named_parameters()), dict(resumed.named_parameters())
    assert all(torch.equal(a[n], b[n]) for n in a), [n for n in a if not torch.equal(a[n], b[n])][:5]
    saved = json.loads((tmp_path / "b" / "training" / "update-000005" / state.STATE_FILE).read_text())
    assert [d["root"] for d in saved["data"]["datasets"]] == [str(video.root), str(button.root)]
    assert [d["weight"] for d in saved["data"]["datasets"]] == [2.0, 1.0]


def test_resume_with_another_list_is_refused(video, button, tmp_path):
    r = recipe.get_recipe("test")
    mix = mixture.combine([video, button])
    Trainer(make_policy(mix), mix, r, tmp_path, progress=False).run(until=1)
    for other, what in (
        (mixture.combine([button, video]), "saved with --data"),  # another order
        (mixture.Mixture([video]), "saved with --data"),  # one left out
        (mixture.combine([video, button], [1.0, 1.0]), "saved with weights"),
    ):
        with pytest.raises(DataMismatchError, match=what) as err:
            Trainer(make_policy(other), other, r, tmp_path, progress=False, resume=True)
        assert "same datasets in the same order with the same weights" in str(err.value)
    Trainer(make_policy(mix), mix, r, tmp_path, progress=False, resume=True)  # the same list: resumes


def test_the_probe_covers_both_tasks(video, button, tmp_path):
    mix = mixture.combine([video, button])
    rows = mix.probe_rows(24)
    assert rows[:2] == [0, 6]  # taken in turn from the datasets
    assert sorted(rows) == list(range(9))
    trainer = Trainer(
        make_policy(mix), mix, recipe.get_recipe("test", demo_stride=4), tmp_path, progress=False
    )
    probe = trainer.probe()  # the button task has no prefix: its view frame is execution frame 0
    assert set(probe) == {"probe_memory", "probe_no_writes", "probe_view"}
    assert all(np.isfinite(list(probe.values())))


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    cmd = [sys.executable, "-m", "t2mem.train.cli", "--config", "tiny", "--threads", "1", "--no-progress"]
    cmd += ["--recipe", "test", "--set", "stage1_batch=4", "--set", "demo_offset=2"]
    return subprocess.run(
        [*cmd, *args], capture_output=True, text=True, timeout=240, env={**env, "OMP_NUM_THREADS": "1"}
    )


def test_cli_trains_on_two_tasks_and_lists_both(synthetic_data, synthetic_button_data, tmp_path):
    out = tmp_path / "ckpt"
    data_args = ["--data", f"{synthetic_data}:3", "--data", f"{synthetic_button_data}:1"]
    run = run_cli(*data_args, "--out", str(out))
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    assert "6 episodes of Synthetic easy (share 0.75) + 3 episodes of SyntheticButton easy (share 0.25)" in (
        run.stdout
    )
    info = json.loads((out / TRAINING_INFO).read_text())
    listed = info["datasets"]
    assert [d["root"] for d in listed] == [str(synthetic_data), str(synthetic_button_data)]
    assert [d["task"] for d in listed] == ["Synthetic", "SyntheticButton"]
    assert [d["seed_runs"] for d in listed] == [[[0, 5]], [[500, 502]]]
    assert [(d["episodes"], d["weight"], d["share"]) for d in listed] == [(6, 3.0, 0.75), (3, 1.0, 0.25)]
    assert info["data"]["episodes"] == 9
    # the hold-out proof per task: which seeds each task was trained on
    seeds = mixture.trained_seeds(info)
    assert seeds == {("Synthetic", "easy"): set(range(6)), ("SyntheticButton", "easy"): {500, 501, 502}}
    # the checkpoint's norm stats are the union's (what the server will normalize with)
    saved = json.loads((out / "norm_stats.json").read_text())
    mix = mixture.combine([data.load(synthetic_data), data.load(synthetic_button_data)])
    assert saved == json.loads(json.dumps(mix.norm_stats.to_dict()))
    # a resume with another list is a usage error naming both lists
    again = run_cli("--data", str(synthetic_data), "--out", str(out), "--resume")
    assert again.returncode == 2 and "saved with --data" in again.stderr, again.stderr[-2000:]
    mixed = run_cli("--data", f"{synthetic_data}:3", "--data", str(synthetic_button_data), "--out", str(out))
    assert mixed.returncode == 2 and "to every dataset or to none" in mixed.stderr
    # a step started from this checkpoint (--init) on one task records the first step's datasets too
    tail = tmp_path / "tail"
    policy_only = ["--set", "stage1_updates=0", "--set", "memory_updates=0", "--set", "policy_updates=1"]
    step = run_cli("--data", str(synthetic_button_data), "--out", str(tail), "--init", str(out), *policy_only)
    assert step.returncode == 0, step.stderr[-2000:]
    second = json.loads((tail / TRAINING_INFO).read_text())
    assert [d["task"] for d in second["datasets"]] == ["SyntheticButton"]
    assert second["init"]["checkpoint"] == str(out) and second["init"]["datasets"] == listed
    assert mixture.trained_seeds(second) == seeds


def test_trained_seeds_of_a_three_step_checkpoint():
    """``checkpoints/tiny-unmask``: its last step's record lists both datasets and, through
    ``init``, the first steps' one dataset (a record from before several datasets: the seed range
    of that dataset)."""
    root = Path(__file__).parents[2] / "checkpoints" / "tiny-unmask"
    info = json.loads((root / TRAINING_INFO).read_text())
    assert mixture.trained_seeds(info) == {
        ("VideoUnmask", "easy"): set(range(120)),
        ("VideoUnmask", "easy-continuous"): set(range(1500)),
        ("ButtonUnmask", "easy-continuous"): set(range(1500)),
    }
    first = json.loads((root / "training-1-videounmask.json").read_text())
    assert mixture.trained_seeds(first) == {("VideoUnmask", "easy"): set(range(120))}
    gaps = {
        "datasets": [{"task": "T", "difficulty": "d", "seed_runs": mixture.seed_runs([0, 1, 2, 7, 9, 8])}]
    }
    assert gaps["datasets"][0]["seed_runs"] == [[0, 2], [7, 9]]
    assert mixture.trained_seeds(gaps) == {("T", "d"): {0, 1, 2, 7, 8, 9}}


def test_cli_refuses_incompatible_datasets(synthetic_data, tmp_path, capsys):
    """In process: refused before a model is built."""
    from t2mem.train import cli

    small = write_synthetic_button(tmp_path / "small", 1, size=32)
    args = ["--config", "tiny", "--out", str(tmp_path / "x"), "--recipe", "test"]
    assert cli.main([*args, "--data", str(synthetic_data), "--data", str(small)]) == 2
    err = capsys.readouterr().err
    assert f"--data {small}: image_size 32 differs from {synthetic_data}'s 64" in err, err
    assert cli.main([*args, "--data", str(synthetic_data), "--data", f"{synthetic_data}"]) == 2
    assert "given twice" in capsys.readouterr().err
    assert cli.main([*args, "--data", f"{synthetic_data}:0"]) == 2
    assert "weight '0': expected a finite number > 0" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
