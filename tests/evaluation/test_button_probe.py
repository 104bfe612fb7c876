"""``t2mem_evaluation.button_probe``: ridge probes of the button's place in the step-0 frame."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from t2mem import checkpoint
from t2mem.train import data
from t2mem_evaluation import button_probe as bp
from t2mem_evaluation.collect import collect


def test_ridge_recovers_a_linear_place_and_not_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 20))
    y = x[:, :2] @ np.array([[0.03, -0.01], [0.02, 0.04]]) + rng.normal(scale=1e-4, size=(200, 2))
    fit, choose, test = bp.splits(200)
    found = bp.ridge(x, y, fit, choose, test)
    assert found["rmse"] < 0.01 * found["blind"]
    noise = bp.ridge(rng.normal(size=(200, 20)), y, fit, choose, test)
    assert noise["rmse"] > 0.9 * noise["blind"]
    blind = np.sqrt(((y[test] - y[fit].mean(0)) ** 2).sum(1).mean())
    assert found["blind"] == pytest.approx(blind)


def test_the_dual_form_gives_the_primal_answer():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 10))
    y = x[:, :2] + rng.normal(scale=0.3, size=(40, 2))
    fit, choose, test = bp.splits(40)
    primal = bp.ridge(x, y, fit, choose, test)  # 10 features, 28 fit rows
    padded = np.concatenate([x, np.ones((40, 30))], axis=1)  # 40 features: the dual form; the pad is 0
    dual = bp.ridge(padded, y, fit, choose, test)
    assert dual["rmse"] == pytest.approx(primal["rmse"], rel=1e-9)
    assert dual["strength"] == primal["strength"]


def test_splits_and_pixel_cells():
    assert bp.splits(20) == (slice(0, 14), slice(14, 17), slice(17, 20))
    with pytest.raises(bp.ProbeError, match="at least 3 episodes"):
        bp.splits(2)
    img = np.zeros((1, 64, 64, 3), np.uint8)
    img[0, 4:8, 8:12, 1] = 200  # one 4 x 4 cell of the green channel: row 1, column 2
    cells = bp.pixel_features(img).reshape(16, 16, 3)
    assert cells[1, 2, 1] == 200 and cells.sum() == 200
    with pytest.raises(bp.ProbeError, match="divisible by 16"):
        bp.pixel_features(np.zeros((1, 40, 40, 3), np.uint8))


@pytest.fixture(scope="module")
def buttons(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("probe") / "bu"
    collect("ButtonUnmask", "easy-continuous", 9, out, image_size=64, tail_steps=0)
    return out


def test_every_camera_and_layer_is_probed_against_the_recorded_button(buttons, random_ckpt, tmp_path, capsys):
    out = tmp_path / "probe.json"
    assert bp.main(["--ckpt", str(random_ckpt), "--data", str(buttons), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    cfg = checkpoint.load(random_ckpt).cfg
    n, kv = cfg.vision.tokens_per_image, cfg.vlm.num_kv_heads * cfg.vlm.head_dim
    expected = {}
    for cam in cfg.cameras:
        expected[f"pixels {cam}"] = 16 * 16 * 3
        expected[f"vit {cam}"] = n * cfg.vlm.width
        for layer in range(cfg.vlm.depth):
            expected[f"keys {layer} {cam}"] = expected[f"values {layer} {cam}"] = n * kv
            expected[f"mean values {layer} {cam}"] = kv
    assert {r["features"]: r["dims"] for r in result["rows"]} == expected
    assert result["episodes"] == {"fit": 6, "choose": 1, "test": 2} and result["test_seeds"] == [7, 8]
    assert result["trained_on"] == 0  # a checkpoint without training records
    episodes = data.load(buttons).episodes
    y = np.array([ep.info.meta["layout"]["button"] for ep in episodes])
    blind = 100 * np.sqrt(((y[7:] - y[:6].mean(0)) ** 2).sum(1).mean())
    assert all(r["blind_cm"] == pytest.approx(blind) for r in result["rows"])
    assert all(np.isfinite(r["rmse_cm"]) for r in result["rows"])
    assert "vit front" in capsys.readouterr().out


def test_a_dataset_without_a_button_is_refused(random_ckpt, tmp_path, capsys):
    out = tmp_path / "vu"
    collect("VideoUnmask", "easy", 3, out, image_size=64, tail_steps=0)
    assert bp.main(["--ckpt", str(random_ckpt), "--data", str(out)]) == 2
    err = capsys.readouterr().err
    assert "episode seed 0" in err and "meta.layout.button" in err


PROBE_SECTION = "## The button's place is in the prefix"  # the card's section of the probe tables
CHUNK_TABLE = "And what the first chunk does with it"  # where its second table begins


def _span(values: list[float]) -> str:
    return f"{min(values):.2f}–{max(values):.2f} cm"


def test_the_model_cards_probe_tables_are_its_records(model_card):
    """Each row of the card's probe table is its JSON in ``eval/probe/``, and each row of the
    first-chunk table its localization JSON (``eval/localization/step0/``) and press JSON."""
    from t2mem_evaluation.button_press import summary

    section = model_card.section(PROBE_SECTION)
    text, chunk_text = section.split(CHUNK_TABLE)  # the probe table, then the first-chunk table
    probes = {
        "tiny-unmask": "`tiny-unmask` (this card)",
        "woc-1400": "woc 1,400 updates (its Stage 1)",
        "woc-5600": "woc 5,600 updates (7 cycles)",
    }
    for name, label in probes.items():
        record = model_card.record("probe", f"{name}.json")
        assert record["trained_on"] == 0
        r = {row["features"]: row for row in record["rows"]}
        layers = range(4)
        kv = [r[f"{k} {layer} front"]["rmse_cm"] for k in ("keys", "values") for layer in layers]
        wrist = [r[f"{k} {layer} wrist"]["rmse_cm"] for k in ("keys", "values") for layer in layers]
        expected = [
            f"{r['pixels front']['rmse_cm']:.2f} cm",
            f"{r['vit front']['rmse_cm']:.2f} cm",
            _span(kv),
            _span([r[f"mean values {layer} front"]["rmse_cm"] for layer in layers]),
            _span(wrist),
            f"{r['pixels front']['blind_cm']:.2f} cm",
        ]
        assert model_card.cells(text, label) == expected, label
    chunks = {
        "tiny-unmask": ("tiny-unmask", "`tiny-unmask` (this card)"),
        "woc-1400": ("woc-1400", "woc 1,400 updates (its Stage 1, both tasks)"),
        "woc-5600": ("woc-5600", "woc 5,600 updates (7 cycles)"),
        "woc-s1-bu-3e4": ("woc-s1-bu-3e4", "woc 1,400 + 600 Stage 1 updates, ButtonUnmask alone, lr 3e-4"),
        "woc-s1-bu-1e3": ("woc-s1-bu-1e3", "woc 1,400 + 600 Stage 1 updates, ButtonUnmask alone, lr 1e-3"),
        "woc-s1-both-1e3": ("woc-s1-both-1e3", "woc 1,400 + 600 Stage 1 updates, both tasks, lr 1e-3"),
        "bu-scratch-base": ("bu-scratch-base", "from scratch, 1,200 Stage 1 updates, ButtonUnmask alone"),
        "bu-scratch-kv4": ("bu-scratch-kv4", "the same with 4 KV heads instead of 1"),
        "woc-bu1e3-mem-both": (
            "woc-bu1e3-mem-both",
            "the lr 1e-3 pilot + one memory phase (300 updates), both tasks",
        ),
        "woc-bu1e3-mem-bu": (
            "woc-bu1e3-mem-bu",
            "the lr 1e-3 pilot + one memory phase (300 updates), ButtonUnmask alone",
        ),
        "woc-s1-dv05": (
            "woc-s1-dv05",
            "woc 1,400 + 600 Stage 1 updates, both tasks, lr 1e-3, half the views any execution frame",
        ),
        "woc-s1-dv05-c1": ("woc-s1-dv05-c1", "the same + 1 cycle (300 memory + 300 policy updates)"),
        "woc-bu1e3-c1-bu3": (
            "woc-bu1e3-c1-bu3",
            "the lr 1e-3 pilot + 1 cycle (300 memory + 300 policy updates), ButtonUnmask in 3 of 4 rows",
        ),
        "woc-bu1e3-c2-bu3": ("woc-bu1e3-c2-bu3", "the same after 2 cycles"),
        "frozen-s1": (
            "frozen-s1",
            "`tiny-unmask` + 600 Stage 1 updates, the VLM frozen, ButtonUnmask in 3 of 4 rows, lr 1e-3",
        ),
        "frozen-s1-1500": (
            "frozen-s1-1500",
            "`tiny-unmask` + 1,500 such updates, ButtonUnmask in 19 of 20 rows",
        ),
    }
    assert len([line for line in text.splitlines() if line.startswith("| ")]) == 1 + len(
        probes
    )  # the header and the rows
    assert len([line for line in chunk_text.splitlines() if line.startswith("| ")]) == 1 + len(chunks)
    for loc, (press, label) in chunks.items():
        (group,) = model_card.record("localization", "step0", f"{loc}.json")["groups"]
        assert group["trained_on"] == 0 and group["seeds"] == [100000, 100039, 40]
        s = summary(model_card.record("press", f"{press}.json")["episodes"])
        expected = [
            f"{group['end_cm']:.1f} cm",
            f"{group['end_follow']:.2f}",
            f"{s['pressed']}/{s['episodes']}",
        ]
        assert model_card.cells(chunk_text, label) == expected, label


def test_a_missing_checkpoint_or_dataset_is_refused(buttons, random_ckpt, tmp_path, capsys):
    assert bp.main(["--ckpt", str(tmp_path / "none"), "--data", str(buttons)]) == 2
    assert "--ckpt" in capsys.readouterr().err
    assert bp.main(["--ckpt", str(random_ckpt), "--data", str(tmp_path / "none")]) == 2
    assert "--data" in capsys.readouterr().err
