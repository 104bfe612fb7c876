"""Training sequences: the write schedule, supervised frames, padding, chunks at the episode end."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from t2mem.train import batches, data
from t2mem.train.batches import Schedule


def test_sequence_plan_follows_the_serving_schedule(synthetic_data: Path):
    ds = data.load(synthetic_data)
    eps = ds.episodes
    rng = np.random.default_rng(0)
    plan = batches.sequence_plan(eps, 0, Schedule(demo_stride=4, demo_offset=2, write_stride=4), rng)
    demo = [s for s in plan if s.frame.demo]
    assert [s.frame.index for s in demo] == [2, 6, 10]
    assert all(s.write and not s.loss for s in demo)
    ex = [s for s in plan if not s.frame.demo]
    assert [s.frame.index for s in ex] == list(range(10))  # every valid frame supervised by default
    assert [s.frame.index for s in ex if s.write] == [0, 4, 8]  # none at the last frame (9)
    assert all(s.loss for s in ex)
    only_first = batches.sequence_plan(
        eps, 0, Schedule(demo_stride=4, demo_offset=2, write_stride=4, loss_frames=0), rng
    )
    first = [s for s in only_first if not s.frame.demo]
    assert [(s.frame.index, s.write, s.loss) for s in first] == [(0, False, True)]  # nothing later
    assert plan.index(demo[-1]) < plan.index(ex[0])  # the prefix comes first


def test_loss_frames_keep_the_replanning_frame_and_writes(synthetic_data: Path):
    eps = data.load(synthetic_data).episodes
    sched = Schedule(demo_stride=16, demo_offset=None, write_stride=4, execution_horizon=8, loss_frames=2)
    for seed in range(5):
        plan = batches.sequence_plan(eps, 1, sched, np.random.default_rng(seed))
        ex = [s for s in plan if not s.frame.demo]
        supervised = [s.frame.index for s in ex if s.loss]
        assert {0, 8} <= set(supervised) and len(supervised) == 4
        assert [s.frame.index for s in ex if s.write] == [w for w in (0, 4, 8) if w < max(supervised)]
        assert [s.frame.index for s in ex] == sorted(s.frame.index for s in ex)
        assert len([s for s in plan if s.frame.demo]) <= 1  # offset in [0, 16) of a 12-frame prefix


def test_padding_is_inert():
    a = [batches.Step(batches.Frame(0, 1, False), True, True)]
    b = a + [batches.Step(batches.Frame(0, 2, False), False, True)]
    pa, pb = batches.pad_plans([a, b])
    assert len(pa) == len(pb) == 2 and not pa[1].write and not pa[1].loss


def test_chunk_is_masked_past_the_episode_end(synthetic_data: Path):
    ep = data.load(synthetic_data).episodes[0]
    actions, valid = batches.chunk(ep, 7, 64)
    assert valid.sum() == 3 and valid[:3].all()
    np.testing.assert_array_equal(actions[:3], ep.actions[7:10])
    assert not actions[3:].any()


def test_frames_are_sampled_over_valid_steps(synthetic_data: Path):
    eps = data.load(synthetic_data).episodes
    frames = batches.sample_frames(eps, 500, np.random.default_rng(0))
    assert all(0 <= f.index < eps[f.episode].steps and not f.demo for f in frames)
    assert len({f.episode for f in frames}) == len(eps)


def test_demo_view_frames_pair_a_prefix_frame_with_the_first_chunk(synthetic_data: Path):
    eps = data.load(synthetic_data).episodes
    frames = batches.sample_frames(eps, 400, np.random.default_rng(0), demo_view=0.5, view_frames=24)
    views = [f for f in frames if f.demo]
    assert 120 < len(views) < 280
    assert all(f.index < eps[f.episode].demo_frames for f in views)  # clamped to the 12-frame prefix
    f = views[0]
    actions, valid = batches.chunk_of(eps[f.episode], f, 64)
    np.testing.assert_array_equal(actions[: eps[f.episode].steps], eps[f.episode].actions)
    assert valid.sum() == eps[f.episode].steps
    plain = batches.sample_frames(eps, 400, np.random.default_rng(0))
    assert not any(f.demo for f in plain)


def test_first_chunk_weight_marks_execution_frame_zero_only(synthetic_data: Path):
    eps = data.load(synthetic_data).episodes
    sched = Schedule(demo_stride=4, demo_offset=2, write_stride=4, first_chunk_weight=5.0)
    plan = batches.sequence_plan(eps, 0, sched, np.random.default_rng(0))
    weighted = [(s.frame.index, s.frame.demo) for s in plan if s.weight != 1.0]
    assert weighted == [(0, False)] and plan[[s.frame.demo for s in plan].index(False)].weight == 5.0
    plain = batches.sequence_plan(
        eps, 0, Schedule(demo_stride=4, demo_offset=2, write_stride=4), np.random.default_rng(0)
    )
    assert [s.frame for s in plain] == [s.frame for s in plan] and all(s.weight == 1.0 for s in plain)
