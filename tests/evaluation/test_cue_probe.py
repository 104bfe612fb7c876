"""``t2mem_evaluation.cue_probe``: the fast state and the read-out along the write schedule, and the
linear classifier it scores them with."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from t2mem import checkpoint
from t2mem.train import data
from t2mem.train.batches import Frame, observation_dict
from t2mem_client.schedule import Horizons
from t2mem_client.tasks.cups import CUP_COLORS
from t2mem_evaluation import cue_probe as cp
from t2mem_evaluation.collect import collect
from t2mem_evaluation.cup_choice import settled_places
from t2mem_evaluation.linear_probe import classify, splits


@pytest.fixture(scope="module")
def videos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cue") / "vu"
    collect("VideoUnmask", "medium-continuous", 6, out, image_size=64, tail_steps=0)
    return out


def test_the_classifier_reads_a_planted_label_and_not_noise():
    rng = np.random.default_rng(0)
    y = rng.integers(3, size=(300, 2))
    planted = np.concatenate([np.eye(3)[y[:, 0]], np.eye(3)[y[:, 1]], rng.normal(size=(300, 30))], 1)
    fit, choose, test = splits(300)
    found = classify(planted + 0.1 * rng.normal(size=planted.shape), y, 3, fit, choose, test)
    assert found["accuracy"] == 1.0
    noise = classify(rng.normal(size=(300, 36)), y, 3, fit, choose, test)
    assert noise["accuracy"] < 0.5
    modal = [np.bincount(y[fit, j], minlength=3).argmax() for j in range(2)]
    assert found["blind"] == noise["blind"] == pytest.approx(float((y[test] == modal).mean()))


def test_the_written_state_is_each_episodes_own_replay_of_the_schedule(videos, random_ckpt):
    """Batched with masks, the states equal one episode at a time through ``observe``: the prefix
    frames 8, 24, ..., then execution frames 0, 16, ... before the query, none past its end."""
    policy = checkpoint.load(random_ckpt)
    episodes = data.load(videos).episodes
    until = max(ep.info.steps for ep in episodes) + 16  # past the end of every episode
    assert len({ep.info.steps for ep in episodes}) > 1
    with torch.inference_mode():
        batched = cp.written_states(policy, episodes, until, Horizons())
        for row, ep in list(enumerate(episodes))[:3]:
            frames = [Frame(0, i, True) for i in range(8, ep.info.demo_frames, 16)]
            frames += [Frame(0, t, False) for t in range(0, ep.info.steps, 16)]
            assert len(frames) > 4
            states = policy.new_state(1)
            for f in frames:
                states = policy.observe(
                    policy.prepare([observation_dict(ep, f, ep.info.prompt)]), states
                ).states
            for mine, theirs in zip(states, batched):
                for a, b in zip(mine, theirs):
                    torch.testing.assert_close(a[0], b[row], rtol=1e-5, atol=1e-6)
        w0 = policy.init_states()
        assert any(float(x.abs().max()) > 0 for x in cp.state_features(batched, w0))


def test_the_labels_are_the_settled_layout(videos):
    episodes = data.load(videos).episodes
    target, colours = cp.labels(episodes)
    swapped = 0
    for ep, (t,), at_place in zip(episodes, target, colours):
        layout = ep.info.meta["layout"]
        places = settled_places(layout["slots"], layout["swaps"])
        assert t == places[layout["target_cup"]]
        assert [CUP_COLORS[c] for c in at_place] == [layout["colors"][places.index(p)] for p in range(3)]
        swapped += places != sorted(places)
    assert swapped > 0  # medium-continuous swaps: the settled order, not the drawn one


def test_the_command_probes_every_query_and_refuses_a_dataset_without_cups(
    videos, random_ckpt, tmp_path, capsys
):
    out = tmp_path / "cue.json"
    assert (
        cp.main(
            ["--ckpt", str(random_ckpt), "--data", str(videos), "--at", "0", "--at", "16", "--out", str(out)]
        )
        == 0
    )
    result = json.loads(out.read_text())
    cfg = checkpoint.load(random_ckpt).cfg
    m = cfg.memory
    state = m.heads * (2 * m.head_dim * m.hidden + m.hidden + m.head_dim)
    readout = cfg.expert.num_kv_heads * m.num_tokens * cfg.expert.head_dim
    expected = {"pixels": 16 * 16 * 3}
    for layer in range(cfg.expert.depth):
        expected[f"state {layer}"] = state
        expected[f"readout {layer}"] = expected[f"readout {layer} at W0"] = readout
    for t in (0, 16):
        rows = [r for r in result["rows"] if r["at"] == t]
        assert {(r["features"], r["label"]) for r in rows} == {
            (f, lab) for f in expected for lab in ("target place", "colour at place")
        }
        assert all(r["dims"] == expected[r["features"]] and 0 <= r["accuracy"] <= 1 for r in rows)
    assert [q["at"] for q in result["queries"]] == [0, 16] and result["trained_on"] == 0
    assert "readout 0 at W0" in capsys.readouterr().out
    plain = tmp_path / "stop"
    collect("StopCube", "easy", 3, plain, image_size=64, tail_steps=0)
    assert cp.main(["--ckpt", str(random_ckpt), "--data", str(plain)]) == 2
    err = capsys.readouterr().err
    assert "episode seed 0" in err and "meta.layout" in err


CUE_ROWS = {  # the card's probe rows: label -> (record in eval/cue/, query step)
    "`tiny-unmask` (this card), VideoUnmask, step 0": ("tiny-unmask-vu", 0),
    "`tiny-unmask`, ButtonUnmask, step 32": ("tiny-unmask-bu", 32),
    "`tiny-unmask`, ButtonUnmask, step 64": ("tiny-unmask-bu", 64),
    "the 2-cycle pilot above, VideoUnmask, step 0": ("bu3-c2-vu", 0),
    "the 2-cycle pilot, ButtonUnmask, step 32": ("bu3-c2-bu", 32),
    "the 2-cycle pilot, ButtonUnmask, step 64": ("bu3-c2-bu", 64),
    "the same after 4 cycles, ButtonUnmask, step 32": ("bu3-c4-bu", 32),
    "the same after 4 cycles, ButtonUnmask, step 64": ("bu3-c4-bu", 64),
    "4 cycles + 900 memory-phase updates, VideoUnmask, step 0": ("bu3-c4-mem900-vu", 0),
    "4 cycles + 900 memory-phase updates, ButtonUnmask, step 32": ("bu3-c4-mem900-bu", 32),
    "4 cycles + 900 memory-phase updates, ButtonUnmask, step 64": ("bu3-c4-mem900-bu", 64),
    "`tiny-unmask` + 600 Stage 1 updates, VLM frozen, VideoUnmask, step 0": ("frozen-s1-vu", 0),
    "`tiny-unmask` + 600 Stage 1 updates, VLM frozen, ButtonUnmask, step 32": ("frozen-s1-bu", 32),
    "`tiny-unmask` + 600 Stage 1 updates, VLM frozen, ButtonUnmask, step 64": ("frozen-s1-bu", 64),
    "`tiny-unmask` + 1,500 such updates, ButtonUnmask in 19 of 20 rows, VideoUnmask, step 0": (
        "frozen-s1-1500-vu",
        0,
    ),
    "`tiny-unmask` + 1,500 such updates, ButtonUnmask, step 32": ("frozen-s1-1500-bu", 32),
    "`tiny-unmask` + 1,500 such updates, ButtonUnmask, step 64": ("frozen-s1-1500-bu", 64),
}


def _pct(v: float) -> str:
    return f"{100 * v:.0f}%"


def _span(values: list[float]) -> str:
    lo, hi = _pct(min(values)), _pct(max(values))
    return lo if lo == hi else f"{lo[:-1]}–{hi}"


def test_the_model_cards_cue_table_is_its_probe_records(model_card):
    """Each row: the prompted place's test accuracy, over layers 0-3 of the state and 1-3 of the
    read-outs, from ``eval/cue/``; every probe on untrained seeds with 90 test episodes."""
    section = model_card.section("## Where the cue is lost")
    table = section.split("| checkpoint, task, query step |")[1].split("\n\n")[0]
    assert len([line for line in table.splitlines() if line.startswith("| ")]) == len(CUE_ROWS)
    for label, (name, t) in CUE_ROWS.items():
        record = model_card.record("cue", f"{name}.json")
        assert record["trained_on"] == 0
        (query,) = [q for q in record["queries"] if q["at"] == t]
        assert query["episodes"] == 600 and query["test"] == 90
        r = {x["features"]: x for x in record["rows"] if x["at"] == t and x["label"] == "target place"}
        expected = [
            _span([r[f"state {layer}"]["accuracy"] for layer in range(4)]),
            _span([r[f"readout {layer}"]["accuracy"] for layer in (1, 2, 3)]),
            _span([r[f"readout {layer} at W0"]["accuracy"] for layer in (1, 2, 3)]),
            _pct(r["pixels"]["accuracy"]),
        ]
        assert model_card.cells(table, label) == expected, label


def _successes(model_card, folder: str, condition: str, below: int | None = None) -> str:
    """``k/n`` of an evaluation's condition (``below``: its seeds under it at sampling seed 0)."""
    rows = [
        o
        for o in model_card.record(*folder.split("/"), "eval.json")["outcomes"]
        if o["condition"] == condition and (below is None or (o["seed"] < below and o["sample_seed"] == 0))
    ]
    return f"{sum(o['success'] for o in rows)}/{len(rows)}"


def test_the_model_cards_frozen_vlm_table_is_its_diagnostics_and_evaluations(model_card):
    """The frozen-VLM pilots' rows: the press diagnostic's counts (``summary``, ``after_press`` and
    the settled episodes whose prompted cup rose 13 cm) and the 50 x 1 evaluations, the bundled
    row from its own 150 x 3 records (seeds 100000-100049 at sampling seed 0)."""
    section = model_card.section("## Where the cue is lost")
    table = section.split("| checkpoint | pressed | after a press:")[1].split("\n\n")[0]
    rows = {
        "`tiny-unmask` (this card; its evaluations' seeds 100000-100049, sampling seed 0)": (
            "lift/tiny-unmask.json",
            ("bu-easyc", "vu-easyc", 100050),
        ),
        "`tiny-unmask` + 1,500 Stage 1 updates, the VLM frozen": ("press/frozen-s1-1500.json", None),
        "the same + 1 cycle, the VLM frozen": ("lift/frozen-c1.json", ("pilots/frozen-c1",) * 2 + (None,)),
    }
    for c in (2, 3, 4):
        rows[f"the same + {c} cycles"] = (f"lift/frozen-c{c}.json", (f"pilots/frozen-c{c}",) * 2 + (None,))
    assert len([line for line in table.splitlines() if line.startswith("| ")]) == len(rows)
    for label, (press, evals) in rows.items():
        record = model_card.record(*press.split("/"))
        s, a = record["summary"], record["after_press"]
        high = sum(
            e.get("ready_step") is not None and e["target_raised_cm"] >= 13 for e in record["episodes"]
        )
        expected = [
            f"{s['pressed']}/{s['episodes']}",
            *(str(a[k]) for k in ("near_target", "near_other_only", "down_at_target", "raised_target")),
            str(high),
            str(s["successes"]),
        ]
        if evals is None:
            expected += ["—", "—"]
        else:
            bu, vu, below = evals
            if below is None:
                bu, vu = f"{bu}/bu-easyc", f"{vu}/vu-easyc"
            for folder, ablation in ((bu, "no_exec_writes"), (vu, "no_writes")):
                normal = _successes(model_card, folder, "normal", below)
                expected.append(f"{normal} / {_successes(model_card, folder, ablation, below)}")
        assert model_card.cells(table, label) == expected, label


@pytest.mark.parametrize("cycles", [4, 6])
@pytest.mark.parametrize(
    "task, ablation, ablated",
    [("vu", "no_writes", "with writes disabled"), ("bu", "no_exec_writes", "with execution writes disabled")],
)
def test_the_model_cards_frozen_vlm_protocol_figures_are_the_record(
    model_card, task, ablation, ablated, cycles
):
    record = model_card.record("pilots", f"frozen-c{cycles}", f"{task}-easyc-150x3", "eval.json")
    assert record["meta"]["episodes"] == 150 and record["meta"]["sample_seeds"] == 3
    assert record["meta"]["held_out"]["trained_on"] == []
    section = " ".join(model_card.section("## Where the cue is lost").split())
    for cond, label in (("normal", "with its memory"), (ablation, ablated)):
        s = record["summary"][cond]
        lo, hi = s["ci95"]
        figure = f"{s['successes']}/{s['episodes']} = {100 * s['rate']:.1f}%"
        if cond == "normal":
            figure += f" (95% CI {100 * lo:.1f}-{100 * hi:.1f}%)"
        assert f"{figure} {label}" in section, figure


def test_the_model_cards_shorter_step_3_table_is_its_diagnostics_and_evaluations(model_card):
    """The frozen-VLM step from four step-3 checkpoints: the press after its Stage 1 and the
    evaluations' seeds 100000-100049 at sampling seed 0, each from its committed record."""
    section = model_card.section("## A shorter step 3 under the frozen-VLM step")
    table = section.split("| frozen-VLM step from |")[1].split("\n\n")[0]
    ablations = {
        "vu": ("no_writes", "with writes disabled"),
        "bu": ("no_exec_writes", "without execution writes"),
    }
    rows = {
        "`tiny-unmask` (step 3: 800 + 8 cycles of 300 + 300 updates)": (
            "frozen-s1-1500",
            "frozen-c6",
            "-150x3",
        ),
        'the "Waiting over the cup" run\'s Stage 1 (1,400 updates)': ("w14-s1", "w14-c6", ""),
        "that run after 3 cycles (3,200 updates)": ("w32-s1", "w32-c6", "-150x1"),
        "`tiny-unmask`'s step 3 cut at 4 cycles (800 + 4 cycles)": ("s3c4-s1", "s3c4-c6", "-150x1"),
    }
    assert len([line for line in table.splitlines() if line.startswith("| ")]) == len(rows)
    for label, (press, pilot, protocol) in rows.items():
        summary = model_card.record("press", f"{press}.json")["summary"]
        expected = [f"{summary['pressed']}/{summary['episodes']}"]
        for task, (ablation, _) in ablations.items():
            folder = f"pilots/{pilot}/{task}-easyc{protocol}"
            assert model_card.record(*folder.split("/"), "eval.json")["meta"]["held_out"]["trained_on"] == []
            normal = _successes(model_card, folder, "normal", 100050)
            expected.append(f"{normal} / {_successes(model_card, folder, ablation, 100050)}")
        assert model_card.cells(table, label) == expected, label
    figures = " ".join(section.split())
    for folder in (
        "w32-c6/vu-easyc-150x1",
        "s3c4-c4/vu-easyc-150x1",
        "s3c4-c4/bu-easyc-150x1",
        "s3c4-c6/vu-easyc-150x1",
        "s3c4-c6/bu-easyc-150x1",
        "s3c4-c6/vu-easyc-150x3",
        "s3c4-c6/bu-easyc-150x3",
    ):
        summary = model_card.record("pilots", *folder.split("/"), "eval.json")["summary"]
        for cond, label in (("normal", "with memory"), ablations[folder.split("/")[1][:2]]):
            s = summary[cond]
            assert f"{s['successes']}/{s['episodes']} = {100 * s['rate']:.1f}% {label}" in figures, folder
