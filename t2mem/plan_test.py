"""The per-stage training plan: the paper's Appendix B table, counted on the meta device."""

from __future__ import annotations

import subprocess
import sys

import pytest

from t2mem import params
from t2mem.config import get_config
from t2mem.plan import OPTIMIZER_BYTES, main, plan
from t2mem.train import groups
from t2mem.train.recipe import get_recipe

# The paper's "Updated group" row (Table "Released training recipe"), in this model's groups.
PAPER_TABLE = {
    "1": {groups.LORA, groups.POLICY},  # VLM LoRA, complete AE, action in/out and time projections
    "2A": {groups.MEMORY, groups.GATES},  # interface, memory projections and init, step multipliers, gates
    "2B": {groups.LORA, groups.POLICY, groups.PROPRIO},  # VLM LoRA, AE, action/time and proprio projections
}


def test_paper_recipe_matches_the_papers_table_at_reference_size():
    cfg = get_config("reference")
    stages = {p.stage: p for p in plan(cfg, get_recipe("paper"))}
    for stage, want in PAPER_TABLE.items():
        assert set(stages[stage].trainable) == want, stage
    assert all(groups.VLM not in p.trainable for p in stages.values())  # vision + base VLM frozen throughout
    base = params.count_config(cfg)
    # VLM LoRA rank 16 on q, k, v, o (2048 -> 2048, 2048 -> 256 x 2, 2048 -> 2048), gate_up, down
    per_layer = 16 * ((2048 + 2048) * 2 + (2048 + 256) * 2 + (2048 + 2 * 16_384) + (16_384 + 2048))
    assert stages["2B"].trainable[groups.LORA] == 18 * per_layer == 19_021_824
    assert stages["1"].trainable[groups.POLICY] == base["action expert"] + base["action/time projections"]
    assert stages["2B"].trainable[groups.PROPRIO] == 32 * 1024 + 1024
    assert stages["2A"].trainable[groups.GATES] == 18 * 1024
    memory = 56_678_400 + 9_529_344 + 1_622_016 + 16 * 1024 + 18  # + embeddings, rho
    assert stages["2A"].trainable[groups.MEMORY] == memory
    total = sum(base.values()) + 18 * per_layer
    for p in stages.values():
        assert p.trainable_total + p.frozen == total
        assert p.optimizer_bytes == OPTIMIZER_BYTES * p.trainable_total
    assert stages["joint"].trainable_total == sum(stages[s].trainable_total for s in ("2A", "2B"))


def test_tiny_recipe_trains_the_whole_vlm_and_no_lora():
    stages = {p.stage: p for p in plan(get_config("tiny"), get_recipe("tiny"))}
    assert set(stages["1"].trainable) == {groups.POLICY, groups.PROPRIO, groups.VLM}
    assert set(stages["2B"].trainable) == {groups.POLICY, groups.PROPRIO, groups.VLM}


def test_cli_prints_one_stage(capsys):
    assert main(["reference", "--stage", "2B"]) == 0
    out = capsys.readouterr().out
    assert "Stage 2B" in out and "Stage 2A" not in out and "19,021,824" in out and "33,792" in out
    assert "67,898,386" in out  # the parameter table comes first


@pytest.mark.slow  # a Python process
def test_python_m_t2mem_config_and_no_model_import():
    done = subprocess.run(
        [sys.executable, "-m", "t2mem.config", "reference", "--stage", "2A"], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert "Stage 2A" in done.stdout and "fusion gates" in done.stdout
    probe = (
        "import sys, t2mem.config; print(sorted(m for m in sys.modules if m.startswith(('t2mem.', 'torch'))))"
    )
    mods = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert mods.strip() == "['t2mem.config']"
