"""Held-out layouts: no evaluation target of t2mem-eval repeats a layout of the training recipe.

The training seeds are those of the ``t2mem-collect`` commands of the recipe in
client/tasks/README.md (``--seed-start`` .. + ``--episodes``); the targets are t2mem-eval's
(``FIRST_EVAL_SEED`` .., 150 episodes as the issue's protocol, plus the conflicting-donor pool).
Layout parameters are compared for every seed (VideoUnmask by the seed's draw, which is what its
reset lays out; ButtonUnmask by its reset, which has no prefix to play), rendered first frames for
the nearest training layout of a few targets. The original easy difficulty fails the same checks.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from t2mem_client.tasks import make
from t2mem_client.tasks.cups import CONTINUOUS, CupGameTask
from t2mem_evaluation.cli import DONOR_POOL, FIRST_EVAL_SEED, layout_vector, parse_args, shared_layouts

README = Path(__file__).parents[2] / "client" / "tasks" / "README.md"
TARGETS = range(FIRST_EVAL_SEED, FIRST_EVAL_SEED + 150 + DONOR_POOL)


def recipe() -> list[dict[str, Any]]:
    """The README recipe's t2mem-collect commands: task, difficulty, training seeds."""
    out = []
    for line in README.read_text().splitlines():
        if not line.startswith("t2mem-collect "):
            continue
        words = shlex.split(line)[1:]
        # options with a value; a flag (no value: the next word is an option) has none
        pairs = zip(words, [*words[1:], "--"])
        args = {w: v for w, v in pairs if w.startswith("--") and not v.startswith("--")}
        start = int(args.get("--seed-start", 0))
        seeds = range(start, start + int(args["--episodes"]))
        out.append({"task": args["--task"], "difficulty": args["--difficulty"], "seeds": seeds})
    return out


def layouts(task: str, difficulty: str, seeds: range) -> dict[int, dict[str, Any]]:
    if task == "VideoUnmask":
        return {s: CupGameTask.draw_cups(np.random.default_rng(s), difficulty).params() for s in seeds}
    env = make(task, render=False)
    try:
        return {s: env.reset(s, difficulty)[1]["layout"] for s in seeds}
    finally:
        env.close()


def test_the_recipe_collects_continuous_layouts_from_seed_zero():
    steps = recipe()
    assert {(r["task"], r["difficulty"]) for r in steps} == {
        ("VideoUnmask", "easy-continuous"),
        ("ButtonUnmask", "easy-continuous"),
    }
    assert all(r["seeds"].start == 0 and r["seeds"].stop <= FIRST_EVAL_SEED for r in steps)
    assert parse_args(["--ckpt", "x", "--server", "127.0.0.1:1"]).first_seed == FIRST_EVAL_SEED


def test_the_draw_is_what_reset_lays_out():
    env = make("VideoUnmask", render=False)
    try:
        for seed in (0, TARGETS[0], TARGETS[-1]):
            _, info = env.reset(seed, "medium-continuous")
            assert (
                info["layout"]
                == CupGameTask.draw_cups(np.random.default_rng(seed), "medium-continuous").params()
            )
    finally:
        env.close()


@pytest.mark.parametrize(
    "task, difficulty",
    sorted({(r["task"], r["difficulty"]) for r in recipe()}),
)
def test_no_target_shares_a_training_layout(task, difficulty):
    train_seeds = max(
        (r["seeds"] for r in recipe() if (r["task"], r["difficulty"]) == (task, difficulty)), key=len
    )
    train = layouts(task, difficulty, train_seeds)
    targets = layouts(task, difficulty, TARGETS)
    assert shared_layouts(targets, list(train.values())) == []
    # positions alone (ignoring colours and target): still none within a millimetre
    train_pos = np.array([layout_vector(v)[1] for v in train.values()])  # [train, positions]
    target_pos = np.array([layout_vector(v)[1] for v in targets.values()])  # [targets, positions]
    nearest = np.abs(target_pos[:, None, :] - train_pos[None, :, :]).max(axis=2).min(axis=1)  # [targets]
    assert nearest.min() > 1e-3


# What the bundled checkpoint's model card evaluates (its figures' t2mem-eval commands).
CARD_EVALS = [
    ("VideoUnmask", "easy-continuous"),
    ("VideoUnmask", "medium-continuous"),
    ("ButtonUnmask", "easy-continuous"),
]


def bundled_trained_seeds() -> dict[tuple[str, str], set[int]]:
    """Every (task, difficulty) -> seeds the bundled checkpoint was trained on, over all its
    training steps (each ``training*.json``, ``--init`` records followed)."""
    from t2mem.train.mixture import checkpoint_trained_seeds
    from t2mem_server.cli import DEFAULT_CKPT

    return checkpoint_trained_seeds(DEFAULT_CKPT)[1]


def test_the_bundled_checkpoint_trained_on_the_recipe():
    trained = bundled_trained_seeds()
    for r in recipe():
        assert set(r["seeds"]) <= trained[(r["task"], r["difficulty"])], r
    assert all(max(seeds) < FIRST_EVAL_SEED for seeds in trained.values()), trained


@pytest.mark.parametrize("task, difficulty", CARD_EVALS)
def test_the_bundled_checkpoint_never_saw_an_evaluated_layout(task, difficulty):
    """Against every layout of every difficulty of the task the checkpoint trained on."""
    targets = layouts(task, difficulty, TARGETS)
    for (trained_task, trained_difficulty), seeds in bundled_trained_seeds().items():
        if trained_task != task:
            continue
        if trained_difficulty == difficulty:
            assert not set(TARGETS) & seeds
        train = layouts(task, trained_difficulty, range(min(seeds), max(seeds) + 1))
        assert shared_layouts(targets, list(train.values())) == [], (trained_difficulty, difficulty)


def test_the_original_easy_repeats_training_layouts():
    train = layouts("VideoUnmask", "easy", range(120))  # make train-tiny's seeds
    targets = layouts("VideoUnmask", "easy", TARGETS)
    assert len(shared_layouts(targets, list(train.values()))) == len(TARGETS)


def first_frame(env, seed: int, difficulty: str) -> np.ndarray:
    obs, info = env.reset(seed, difficulty)
    frame = info["demo"][0] if info["demo"] else obs
    return np.concatenate([frame["images"]["front"], frame["images"]["wrist"]])


@pytest.mark.parametrize("task", ["VideoUnmask", "ButtonUnmask"])
def test_nearest_training_layouts_render_other_first_frames(task):
    difficulty = "easy-continuous"
    train = layouts(task, difficulty, range(2000))
    train_seeds = list(train)
    train_pos = np.array([layout_vector(train[s])[1] for s in train_seeds])  # [train, positions]
    env = make(task, image_size=64)
    try:
        for target in TARGETS[:2]:
            pos = np.array(layout_vector(layouts(task, difficulty, range(target, target + 1))[target])[1])
            nearest = train_seeds[int(np.abs(train_pos - pos).max(axis=1).argmin())]
            assert not np.array_equal(
                first_frame(env, target, difficulty), first_frame(env, nearest, difficulty)
            )
        if task == "VideoUnmask":  # the original easy: the same layout, the same pixels
            easy = layouts(task, "easy", range(120))
            twin = next(s for s, v in easy.items() if v == layouts(task, "easy", TARGETS[:1])[TARGETS[0]])
            assert np.array_equal(first_frame(env, TARGETS[0], "easy"), first_frame(env, twin, "easy"))
    finally:
        env.close()


def test_continuous_difficulties_are_the_recipes():
    assert {r["difficulty"] for r in recipe()} <= set(CONTINUOUS)


def test_eval_data_overlap_counts_targets_that_repeat_a_collected_layout(tmp_path):
    """``t2mem-eval --data``: the layouts t2mem-collect recorded, against the targets' resets."""
    from t2mem_evaluation.cli import overlap, task_facts
    from t2mem_evaluation.collect import collect

    collect("ButtonUnmask", "easy-continuous", 2, tmp_path, image_size=16, tail_steps=0)
    facts = task_facts("ButtonUnmask", "easy-continuous", [0, 1, FIRST_EVAL_SEED])
    report = overlap(tmp_path, facts)
    assert report["targets_with_seen_layout"] == 2 and report["training_layouts"] == 2  # seeds 0, 1
    assert report["targets"] == 3 and report["targets_with_seen_configuration"] >= 2
