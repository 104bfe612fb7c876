"""Every scripted expert solves its task (physics only) on at least 95 % of 20 seeded episodes."""

from __future__ import annotations

import pytest

from t2mem_client.tasks import DIFFICULTIES, TASKS

SEEDS = range(20)
REQUIRED_SUCCESSES = 19


CASES = [(task, d) for task in sorted(TASKS) for d in DIFFICULTIES] + [
    (task, d) for task in sorted(TASKS) for d in TASKS[task].difficulties if d not in DIFFICULTIES
]


@pytest.mark.parametrize(("task", "difficulty"), CASES)
def test_expert_success_rate(task, difficulty, make_env, run_episode):
    env = make_env(task)
    outcomes = [run_episode(env, seed, difficulty)[0] for seed in SEEDS]
    successes = sum(info["success"] for info in outcomes)
    misses = [(seed, info["reason"]) for seed, info in zip(SEEDS, outcomes) if not info["success"]]
    assert successes >= REQUIRED_SUCCESSES, f"{task}/{difficulty}: {successes}/{len(SEEDS)}, misses: {misses}"
    for info in outcomes:
        if info["success"]:
            assert not info["failure"] and info["reason"]
