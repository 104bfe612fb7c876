"""``t2mem-collect``: the expert's episodes on disk, resumable, bad files collected again."""

from __future__ import annotations

from pathlib import Path

import numpy as np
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


def test_an_expert_waiting_over_the_cup_chooses_it_after_the_covering_and_is_recorded(tmp_path: Path):
    """``--wait-over-cup``: the expert leaves the button only once the cups have covered the cubes
    (and its pause after), then hovers over the prompted cup's knob with the fingers open until the
    release, and still lifts it; the option is recorded and checked."""
    from t2mem_client.tasks.button_unmask import COVERED_PAUSE_STEPS
    from t2mem_client.tasks.expert import KNOB_GRASP_HEIGHT, OPEN, SAFE_HEIGHT

    env = make("ButtonUnmask", image_size=32, render=False)
    for seed in (0, 100001):
        obs, info = env.reset(seed=seed, difficulty="easy-continuous")
        expert = make_expert(env, press_dwell=8, wait_over_cup=True)
        button_xy = env.button_xy()
        covered_at = moved_at = released_at = None
        hover = []
        for step in range(env.step_limit):
            action = expert.act(obs, info)
            if covered_at is not None and moved_at is None and np.linalg.norm(action[:2] - button_xy) > 1e-6:
                moved_at = step
            if moved_at is not None and released_at is None:
                hover.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            if covered_at is None and env.cups_covered:
                covered_at = step
            if released_at is None and env.cups_settled:
                released_at = step
            if terminated or truncated:
                break
        assert info["success"], (seed, info)
        assert moved_at >= covered_at + COVERED_PAUSE_STEPS >= 32, (seed, covered_at, moved_at)
        last = hover[-1]  # the commanded pose when the cups are released: over the prompted cup
        assert np.linalg.norm(last[:2] - env.cup_xy(env.target_cup)) < 0.01
        assert last[2] == pytest.approx(SAFE_HEIGHT + KNOB_GRASP_HEIGHT) and last[4] == OPEN
    with pytest.raises(ValueError, match="wait_over_cup: expected true or false"):
        make_expert(env, wait_over_cup="yes")
    env.close()
    out = tmp_path / "bu"
    waiting = {"wait_over_cup": True}
    collect("ButtonUnmask", "easy-continuous", 1, out, image_size=32, tail_steps=0, expert=waiting)
    assert data.load(out).episodes[0].info.meta["expert"] == {"wait_over_cup": True}
    with pytest.raises(SystemExit) as stop:
        main(["--task", "VideoUnmask", "--episodes", "1", "--wait-over-cup", "--out", str(tmp_path / "x")])
    assert stop.value.code == 2


def test_the_waiting_expert_lifts_on_every_checked_layout_and_acts_as_the_default_until_it_leaves():
    """On seeds 0-19 (trained) and 100000-100029 (evaluated) the ``wait_over_cup`` expert succeeds,
    leaves the button after step 32 (the first replanning point of the SDK's default horizon), and
    commands exactly the default expert's actions until then."""
    env = make("ButtonUnmask", image_size=32, render=False)
    for seed in [*range(20), *range(100000, 100030)]:
        runs = {}
        for waiting in (False, True):
            obs, info = env.reset(seed=seed, difficulty="easy-continuous")
            expert = make_expert(env, press_dwell=8, wait_over_cup=waiting)
            actions = []
            for _ in range(env.step_limit):
                actions.append(expert.act(obs, info))
                obs, _, terminated, truncated, info = env.step(actions[-1])
                if terminated or truncated:
                    break
            assert info["success"], (seed, waiting, info)
            runs[waiting] = np.array(actions)
        differ = np.flatnonzero(
            np.any(runs[True][: len(runs[False])] != runs[False][: len(runs[True])], axis=1)
        )
        assert differ.size and differ[0] > 32, (seed, differ[:1])
    env.close()
