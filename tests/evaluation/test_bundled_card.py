"""The bundled checkpoint's model card (``checkpoints/tiny-unmask-frozen-vlm/README.md``) against what
lies beside it: every evaluation figure is its record's, the recipe it states is the one its training
records hold, and ``make train-tiny-unmask`` runs that recipe."""

from __future__ import annotations

import json
import shlex
import subprocess
from pathlib import Path
from typing import Any

import pytest

from t2mem_evaluation.cup_choice import choice_table
from t2mem_evaluation.report import wilson
from t2mem_server.cli import DEFAULT_CKPT

ROOT = Path(__file__).resolve().parents[2]
CARD_PATH = DEFAULT_CKPT.relative_to(ROOT).as_posix()

# The evaluation table: row label -> (record folder, condition, the target: at least or
# at most a success rate, or None).
TABLE = {
    "VideoUnmask, with memory": ("vu-easyc", "normal", ("≥", 70)),
    "VideoUnmask, writes disabled": ("vu-easyc", "no_writes", ("≤", 45)),
    "VideoUnmask, conflicting memory": ("vu-easyc", "conflict", None),
    "ButtonUnmask, with memory": ("bu-easyc", "normal", ("≥", 60)),
    "ButtonUnmask, execution writes disabled": ("bu-easyc", "no_exec_writes", ("≤", 35)),
}


def percent(k: int, n: int) -> str:
    return f"{100 * k / n:.1f}%"


def summary(card, folder: str, condition: str) -> dict[str, Any]:
    return card.record(folder, "eval.json")["summary"][condition]


def verdict(k: int, n: int, target: tuple[str, int] | None) -> str:
    """The table's target cell: "—" without a target, else the target and met / **not met**."""
    if target is None:
        return "—"
    sign, percent_bound = target
    met = 100 * k >= percent_bound * n if sign == "≥" else 100 * k <= percent_bound * n
    return f"{sign} {percent_bound}%: {'met' if met else '**not met**'}"


def test_the_bundled_checkpoint_is_this_cards(bundled_card):
    assert DEFAULT_CKPT.name == "tiny-unmask-frozen-vlm"
    assert bundled_card.text.startswith("# tiny-unmask-frozen-vlm: the bundled T²Mem checkpoint")


def test_each_evaluation_row_is_its_record(bundled_card):
    """Successes, rate, 95% interval (recomputed from the counts) and the target's verdict."""
    for label, (folder, condition, target) in TABLE.items():
        s = summary(bundled_card, folder, condition)
        k, n = s["successes"], s["episodes"]
        assert n == 450 and s["ci95"] == pytest.approx(wilson(k, n))
        lo, hi = wilson(k, n)
        assert bundled_card.cells(bundled_card.text, label) == [
            f"{k}/{n} = {percent(k, n)}",
            f"{100 * lo:.1f}–{100 * hi:.1f}%",
            verdict(k, n, target),
        ], label


def test_the_records_are_this_directory_on_untrained_layouts_under_the_protocol(bundled_card):
    for folder, task in (("vu-easyc", "VideoUnmask"), ("bu-easyc", "ButtonUnmask")):
        meta = bundled_card.record(folder, "eval.json")["meta"]
        assert (meta["ckpt"], meta["task"], meta["difficulty"]) == (CARD_PATH, task, "easy-continuous")
        assert meta["seeds"] == list(range(100000, 100150)) and meta["sample_seeds"] == 3
        assert meta["held_out"]["trained_on"] == []
        assert meta["held_out"]["records"] == sorted(p.name for p in DEFAULT_CKPT.glob("training*.json"))


def test_the_opening_figures_are_the_records(bundled_card):
    opening = bundled_card.text.split("\n| file |")[0]
    for folder, condition, bold in (
        ("vu-easyc", "normal", True),
        ("vu-easyc", "no_writes", False),
        ("bu-easyc", "normal", True),
        ("bu-easyc", "no_exec_writes", False),
    ):
        s = summary(bundled_card, folder, condition)
        rate = percent(s["successes"], s["episodes"])
        assert (f"**{rate}**" if bold else f"({rate} with") in opening, (folder, condition)


def test_cup_choice_json_is_the_records_read_again(bundled_card):
    written = bundled_card.record("cup_choice.json")
    assert set(written) == {f"{CARD_PATH}/eval/vu-easyc", f"{CARD_PATH}/eval/bu-easyc"}
    for folder in ("vu-easyc", "bu-easyc"):
        table = choice_table(bundled_card.record(folder, "eval.json"))
        assert written[f"{CARD_PATH}/eval/{folder}"] == json.loads(json.dumps(table))


def training(name: str) -> dict[str, Any]:
    return json.loads((DEFAULT_CKPT / name).read_text())


def cycles(n: int) -> list[list[Any]]:
    return [["memory", 300], ["policy", 300]] * n


# The card's recipe, steps 3 and 4: record -> (schedule, dataset tasks with weights, recipe fields).
STEPS = {
    "training-3-both-tasks.json": (
        [["stage1", 800], *cycles(4)],
        [("VideoUnmask", 1.0), ("ButtonUnmask", 1.0)],
        {"train_vlm": True, "first_chunk_weight": 1.0},
    ),
    "training-4-press.json": (
        [["stage1", 1500]],
        [("VideoUnmask", 1.0), ("ButtonUnmask", 19.0)],
        {"train_vlm": False, "stage1_lr": 1e-3, "stage1_demo_view": 1.0, "stage1_first_without_prefix": True},
    ),
    "training.json": (
        cycles(4),
        [("VideoUnmask", 1.0), ("ButtonUnmask", 3.0)],
        {"train_vlm": False, "first_chunk_weight": 4.0, "stage1_first_without_prefix": True},
    ),
}


@pytest.mark.parametrize("name", STEPS)
def test_each_steps_record_is_the_recipe_the_card_states(name):
    schedule, datasets, fields = STEPS[name]
    doc = training(name)
    assert doc["schedule"] == schedule
    assert [(d["task"], d["weight"]) for d in doc["data"]["datasets"]] == datasets
    for d in doc["data"]["datasets"]:
        assert (d["difficulty"], d["seeds"]) == ("easy-continuous", [0, 1499]), d["root"]
    assert {k: doc["recipe"][k] for k in fields} == fields


def test_each_step_started_from_the_one_before():
    """``init`` of step 4's cycles is step 4's Stage 1, whose ``init`` is step 3, whose ``init`` is
    steps 1-2 (``checkpoints/tiny-videounmask``): the same datasets as those steps' records."""

    def which(datasets: list[dict[str, Any]]) -> list[tuple[Any, ...]]:
        return [(d["root"], d["task"], d["seeds"], d["steps"], d["weight"]) for d in datasets]

    chain = training("training.json")["init"]
    for name in ("training-4-press.json", "training-3-both-tasks.json"):
        assert which(chain["datasets"]) == which(training(name)["data"]["datasets"]), name
        chain = chain["init"]
    assert chain["checkpoint"] == "checkpoints/tiny-videounmask"


def make_steps() -> list[dict[str, Any]]:
    """The training commands ``make train-tiny-unmask`` runs (``make -n``): their --data weights
    and --set values."""
    out = subprocess.run(
        ["make", "-n", "-o", ".venv/.installed", "train-tiny-unmask"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.replace("\\\n", " ")
    steps = []
    for line in out.splitlines():
        if "t2mem.train.cli" not in line:
            continue
        words = shlex.split(line)
        pairs = list(zip(words, words[1:]))
        steps.append(
            {
                "weights": [float(v.rsplit(":", 1)[1]) for k, v in pairs if k == "--data"],
                "set": dict(v.split("=", 1) for k, v in pairs if k == "--set"),
            }
        )
    return steps


def test_make_train_tiny_unmask_runs_the_recorded_recipe():
    """Each of its three training commands sets what the step's record holds, with its weights."""
    steps = make_steps()
    assert len(steps) == len(STEPS)
    for step, name in zip(steps, STEPS):
        doc = training(name)
        assert step["weights"] == [d["weight"] for d in doc["data"]["datasets"]], name
        for key, text in step["set"].items():
            value = doc["recipe"][key]
            parsed = {"true": True, "false": False}.get(text, text)
            if not isinstance(parsed, bool):
                parsed = type(value)(parsed)
            assert parsed == value, (name, key)
        phases = [p for p, _ in doc["schedule"]]
        assert doc["recipe"]["cycles"] == phases.count("memory"), name
