"""``t2mem_evaluation.cup_choice``: the cup lifted and where it stood, from an evaluation record alone,
checked against the environment's own episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from t2mem_client.tasks import make, make_expert
from t2mem_evaluation import cup_choice
from t2mem_evaluation.cup_choice import CupChoiceError, choice_table, lifted_cup, settled_places

CASES = [
    ("VideoUnmask", "medium-continuous"),
    ("ButtonUnmask", "medium-continuous"),
    ("ButtonUnmask", "easy-continuous"),
]


def scripted_episode(env, seed: int, difficulty: str, cup: int) -> tuple[list[float], dict]:
    """Reset, then the expert lifting ``cup`` to the end: the cups' x once settled, the final info."""
    obs, info = env.reset(seed, difficulty)
    expert = make_expert(env, cup=cup)
    settled_x = None
    for _ in range(env.step_limits[difficulty]):
        if settled_x is None and env.cups_settled:
            settled_x = [float(env.cup_xy(c)[0]) for c in range(len(env.colors))]
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        if terminated or truncated:
            break
    assert settled_x is not None and (terminated or truncated), info
    return settled_x, info


@pytest.fixture(scope="module")
def episodes() -> dict[tuple[str, str], list[dict]]:
    """Per case, four seeds of scripted lifts (each seed lifts cup seed % 3): the record fields."""
    out = {}
    for task, difficulty in CASES:
        env = make(task, image_size=32, render=False)
        rows = []
        try:
            for seed in range(100000, 100004):
                cup = seed % 3
                settled_x, info = scripted_episode(env, seed, difficulty, cup)
                drawn = type(env).draw_cups(np.random.default_rng(seed), difficulty)
                assert drawn.params().items() <= env.layout_params().items()  # ButtonUnmask adds its button
                rows.append(
                    {"seed": seed, "cup": cup, "settled_x": settled_x, "info": info, "episode": drawn}
                )
        finally:
            env.close()
        out[task, difficulty] = rows
    return out


def test_the_place_and_the_cup_read_from_the_record_are_where_the_environment_had_them(episodes):
    swapped = 0
    for rows in episodes.values():
        for r in rows:
            ranks = list(np.argsort(np.argsort(r["settled_x"])))
            assert settled_places(r["episode"].layout.slots, r["episode"].layout.swaps) == ranks
            assert lifted_cup(r["info"]["reason"], r["episode"]) == r["cup"]
            swapped += ranks != list(np.argsort(np.argsort(r["episode"].layout.slots[:, 0])))
    assert swapped > 0  # some swap moved a cup to another place: the swaps are followed, not ignored


def record(rows: list[dict], task: str, difficulty: str, condition: str = "normal") -> dict:
    outcomes = [
        {
            "condition": condition,
            "seed": r["seed"],
            "success": bool(r["info"]["success"]),
            "reason": r["info"]["reason"],
        }
        for r in rows
    ]
    return {"meta": {"task": task, "difficulty": difficulty}, "outcomes": outcomes}


def test_the_table_counts_each_lift_at_its_places_and_no_lift_apart(episodes):
    task, difficulty = CASES[0]
    rows = episodes[task, difficulty]
    rec = record(rows, task, difficulty)
    rec["outcomes"].append(
        {"condition": "normal", "seed": 7, "success": False, "reason": "step limit reached"}
    )
    rec["outcomes"].append(
        {"condition": "other", "seed": 8, "success": False, "reason": "step limit reached"}
    )
    tables = choice_table(rec)
    assert set(tables) == {"normal", "other"}
    t = tables["normal"]
    expected = np.zeros((3, 4), dtype=int)
    for r in rows:
        places = settled_places(r["episode"].layout.slots, r["episode"].layout.swaps)
        expected[places[r["episode"].target_cup], places[r["cup"]]] += 1
    seven = type(make(task, image_size=32, render=False)).draw_cups(np.random.default_rng(7), difficulty)
    expected[settled_places(seven.layout.slots, seven.layout.swaps)[seven.target_cup], 3] += 1
    assert np.array_equal(np.array(t["counts"]), expected)
    right = sum(r["cup"] == r["episode"].target_cup for r in rows)
    assert (t["episodes"], t["lifts"], t["right"]) == (len(rows) + 1, len(rows), right)
    assert t["right_of_lifts"] == pytest.approx(right / len(rows))
    by_place = expected[:, :3].sum(axis=0)
    assert t["modal_place"] == int(np.argmax(by_place)) + 1
    assert t["modal_share"] == pytest.approx(by_place.max() / len(rows))
    assert tables["other"]["lifts"] == 0 and tables["other"]["right_of_lifts"] is None


def test_records_it_cannot_read_are_refused_with_the_field_named(episodes, tmp_path: Path):
    task, difficulty = CASES[0]
    good = record(episodes[task, difficulty], task, difficulty)
    flipped = json.loads(json.dumps(good))
    flipped["outcomes"][1]["success"] = not flipped["outcomes"][1]["success"]
    with pytest.raises(CupChoiceError, match=r"outcomes\[1\]\.success"):
        choice_table(flipped)
    colour = json.loads(json.dumps(good))
    colour["outcomes"][0]["reason"] = "lifted wrong cup (purple)"
    with pytest.raises(CupChoiceError, match=r"outcomes\[0\]\.reason: colour 'purple'"):
        choice_table(colour)
    with pytest.raises(CupChoiceError, match=r"meta\.task: expected a cup task"):
        choice_table({**good, "meta": {"task": "StopCube", "difficulty": "easy"}})
    with pytest.raises(CupChoiceError, match=r"meta\.difficulty"):
        choice_table({**good, "meta": {"task": task, "difficulty": "impossible"}})
    with pytest.raises(CupChoiceError, match=r"outcomes\[0\]: expected condition, seed"):
        choice_table({**good, "outcomes": [{"seed": 1}]})


def test_the_command_prints_and_writes_the_tables_and_refuses_a_missing_record(episodes, tmp_path, capsys):
    task, difficulty = CASES[1]
    folder = tmp_path / "eval"
    folder.mkdir()
    (folder / "eval.json").write_text(json.dumps(record(episodes[task, difficulty], task, difficulty)))
    out = tmp_path / "choice.json"
    assert cup_choice.main([str(folder), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    written = json.loads(out.read_text())
    assert written[str(folder)] == json.loads(
        json.dumps(choice_table(record(episodes[task, difficulty], task, difficulty)))
    )
    assert "| prompted cup's place | lifted place 1 | lifted place 2 | lifted place 3 | no lift |" in printed
    assert cup_choice.main([str(tmp_path / "missing")]) == 2
    assert "EVAL: no evaluation record at" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("[1, 2]")
    assert cup_choice.main([str(tmp_path / "bad.json")]) == 2
    assert "holds list, expected an object" in capsys.readouterr().err


CUE_SECTION = "## Where the cue is lost"


def test_the_model_cards_cup_choice_table_is_its_evaluations_read_again(model_card):
    """Each row of the card's cup-choice table is ``choice_table`` of the committed evaluation, and
    ``eval/cup_choice.json`` is what the command wrote for them."""
    section = model_card.section(CUE_SECTION)
    table = section.split("| evaluation | condition |")[1].split("\n\n")[0]
    rows = {
        ("`tiny-unmask`, VideoUnmask easy-continuous", "with memory"): ("vu-easyc", "normal"),
        ("", "writes disabled"): ("vu-easyc", "no_writes"),
        ("`tiny-unmask`, VideoUnmask medium-continuous", "with memory"): ("vu-mediumc", "normal"),
        ("the 2-cycle pilot above, VideoUnmask", "with memory"): ("pilots/bu3-c2/vu-easyc", "normal"),
        ("the 2-cycle pilot above, ButtonUnmask", "with memory"): ("pilots/bu3-c2/bu-easyc", "normal"),
    }
    lines = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("|---")]
    assert len(lines) == len(rows)
    written = model_card.record("cup_choice.json")
    for line, ((label, cond), (folder, key)) in zip(lines, rows.items()):
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        t = choice_table(model_card.record(*folder.split("/"), "eval.json"))[key]
        assert written[f"checkpoints/tiny-unmask/eval/{folder}"][key] == json.loads(json.dumps(t))
        expected = [
            label,
            cond,
            str(t["lifts"]),
            f"{100 * t['right_of_lifts']:.0f}%",
            f"place {t['modal_place']}, {100 * t['modal_share']:.0f}%",
        ]
        assert cells == expected, line
