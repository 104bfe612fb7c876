"""``t2mem-collect``: the expert's episodes on disk, resumable, bad files collected again."""

from __future__ import annotations

from pathlib import Path

import pytest

from t2mem.train import data
from t2mem_client.tasks import make, make_expert
from t2mem_evaluation.collect import collect, main


def test_collect_writes_resumes_and_repairs(tmp_path: Path, capsys):
    out = tmp_path / "vu"
    collect("VideoUnmask", "easy", 2, out, image_size=32, tail_steps=5)
    ds = data.load(out)
    assert [e.info.seed for e in ds.episodes] == [0, 1]
    ep = ds.episodes[0]
    assert ep.demo_frames == 66 and ep.demo_images["front"].shape == (66, 32, 32, 3)
    assert ep.steps == ep.info.steps and ep.info.success and ep.info.meta["target_cup"] in (0, 1, 2)
    assert ep.info.prompt.startswith("lift the cup hiding the")
    # the plan past the success: the lift continues upwards from the last recorded action
    assert ep.info.tail_steps == 5 and ep.tail_actions.shape == (5, 5)
    assert ep.tail_actions[0, 2] > ep.actions[-1, 2] and (ep.tail_actions[:, 4] < 0).all()  # closed
    first = (out / data.episode_file(0)).stat().st_mtime_ns
    victim = out / data.episode_file(1)
    victim.write_bytes(victim.read_bytes()[:50])  # truncated
    collect("VideoUnmask", "easy", 3, out, image_size=32, tail_steps=5)
    log = capsys.readouterr()
    assert "bad episode" in log.err and "seed-000001" in log.err
    assert "1 kept, 2 to collect" in log.out
    assert (out / data.episode_file(0)).stat().st_mtime_ns == first  # kept, not redone
    assert [e.info.seed for e in data.load(out).episodes] == [0, 1, 2]


def test_collect_redoes_entries_with_another_tail(tmp_path: Path, capsys):
    out = tmp_path / "vu"
    collect("VideoUnmask", "easy", 1, out, image_size=32, tail_steps=0)
    assert data.load(out).episodes[0].tail_actions is None
    collect("VideoUnmask", "easy", 1, out, image_size=32, tail_steps=4)
    assert "another tail length" in capsys.readouterr().out
    assert data.load(out).episodes[0].tail_actions.shape == (4, 5)


def test_a_longer_press_is_held_recorded_and_not_mixed_on_resume(tmp_path: Path, capsys):
    out = tmp_path / "bu"
    collect("ButtonUnmask", "easy-continuous", 1, out, image_size=32, tail_steps=0)
    plain = data.load(out).episodes[0]
    assert "expert" not in plain.info.meta  # the default expert: datasets as before
    collect("ButtonUnmask", "easy-continuous", 1, out, image_size=32, tail_steps=0, expert={"press_dwell": 8})
    assert "another tail length or expert" in capsys.readouterr().out
    held = data.load(out).episodes[0]
    assert held.info.meta["expert"] == {"press_dwell": 8} and held.info.success

    def longest_low_run(actions) -> int:  # steps in a row at the lowest commanded z
        low = actions[:, 2] <= actions[:, 2].min() + 1e-6
        best = run = 0
        for flag in low:
            run = run + 1 if flag else 0
            best = max(best, run)
        return best

    assert longest_low_run(plain.actions) == 4 and longest_low_run(held.actions) == 9  # dwell + 1
    collect("ButtonUnmask", "easy-continuous", 1, out, image_size=32, tail_steps=0, expert={"press_dwell": 8})
    assert "1 kept, 0 to collect" in capsys.readouterr().out


def test_press_dwell_is_checked(tmp_path: Path):
    env = make("ButtonUnmask", image_size=32)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="press_dwell: expected an integer >= 1"):
            make_expert(env, press_dwell=bad)
    env.close()
    for argv in (
        ["--task", "VideoUnmask", "--episodes", "1", "--press-dwell", "8"],
        [
            "--task",
            "ButtonUnmask",
            "--difficulty",
            "easy-continuous",
            "--episodes",
            "1",
            "--press-dwell",
            "0",
        ],
    ):
        with pytest.raises(SystemExit) as stop:
            main([*argv, "--out", str(tmp_path / "x")])
        assert stop.value.code == 2
