"""``t2mem_evaluation.graft``: a checkpoint whose named training groups come from another."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from t2mem import checkpoint
from t2mem.config import get_config
from t2mem.policy import T2MemPolicy
from t2mem.train.groups import group_of
from t2mem_evaluation import graft


@pytest.fixture(scope="module")
def two(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("graft")
    base, donor = root / "base", root / "donor"
    for path, seed in ((base, 0), (donor, 1)):
        checkpoint.save(T2MemPolicy(get_config("tiny"), seed=seed), path)
    (base / "training.json").write_text('{"updates": 7}\n')
    return base, donor


def test_the_groups_come_from_the_donor_and_the_rest_from_the_base(two, tmp_path):
    base, donor = two
    out = tmp_path / "out"
    assert (
        graft.main(
            [
                "--ckpt",
                str(base),
                "--donor",
                str(donor),
                "--group",
                "memory",
                "--group",
                "gates",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    a, b, g = (dict(checkpoint.load(p).named_parameters()) for p in (base, donor, out))
    side = {n for n in g if group_of(n) in ("memory", "gates")}
    assert side and len(side) < len(g)
    differ = {n for n in g if not torch.equal(a[n], b[n])}
    assert side & differ and (set(g) - side) & differ  # the two seeds differ on both sides
    assert all(torch.equal(g[n], b[n]) for n in side)
    assert all(torch.equal(g[n], a[n]) for n in set(g) - side)
    info = json.loads((out / graft.GRAFT_FILE).read_text())
    assert info["groups"] == ["memory", "gates"] and info["parameters_from_donor"] == len(side)
    assert (out / "training.json").read_text() == (base / "training.json").read_text()


def test_bad_groups_other_configs_and_overwrites_are_refused(two, tmp_path, capsys):
    base, donor = two
    with pytest.raises(SystemExit):
        graft.parse_args(["--ckpt", str(base), "--donor", str(donor), "--group", "nope", "--out", "x"])
    small = tmp_path / "small"
    cfg = get_config("tiny")
    checkpoint.save(T2MemPolicy(dataclasses.replace(cfg, horizon=cfg.horizon // 2), seed=0), small)
    args = ["--ckpt", str(base), "--donor", str(small), "--group", "memory", "--out", str(tmp_path / "o")]
    assert graft.main(args) == 2 and "another config" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert (
        graft.main(["--ckpt", str(base), "--donor", str(donor), "--group", "gates", "--out", str(base)]) == 2
    )
    assert "a new directory" in capsys.readouterr().err
    assert (base / "training.json").exists() and not (base / graft.GRAFT_FILE).exists()
