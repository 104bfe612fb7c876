"""``t2mem-train``: ``--init`` starts a fresh run from another checkpoint's weights, also under
``--resume`` while there is nothing to resume (the bundled checkpoint's second step); ``--data``
takes a LeRobot dataset, ``--lerobot-map`` says which of its features are what (training on one:
``tests/evaluation/test_lerobot_collect.py``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from safetensors.torch import load_file

BASE = ["--recipe", "test", "--set", "stage1_batch=4", "--set", "demo_offset=2"]
POLICY_ONLY = ["--set", "stage1_updates=0", "--set", "memory_updates=0", "--set", "policy_updates=1"]


def run_cli(*args: str, config: str | None = "tiny") -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    cmd = [sys.executable, "-m", "t2mem.train.cli", "--threads", "1", "--no-progress"]
    cmd += ["--config", config] if config else []
    run = subprocess.run(
        [*cmd, *args], capture_output=True, text=True, timeout=240, env={**env, "OMP_NUM_THREADS": "1"}
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]


def test_init_applies_under_resume_until_a_state_exists(synthetic_data: Path, tmp_path: Path):
    first, second = tmp_path / "first", tmp_path / "second"
    run_cli("--data", str(synthetic_data), "--out", str(first), *BASE)
    run_cli(
        "--data", str(synthetic_data), "--out", str(second), "--init", str(first), "--resume",
        *BASE, *POLICY_ONLY,
    )  # fmt: skip
    a = load_file(str(first / "model.safetensors"))
    b = load_file(str(second / "model.safetensors"))
    memory = [k for k in a if k.startswith("interface.")]  # phi: interface, memory, gates
    assert memory, sorted(a)[:20]
    # one policy-only update: the memory mechanism is exactly the initializing checkpoint's ...
    assert all((a[k] == b[k]).all() for k in memory)
    # ... and the policy moved from it (not a fresh random init: that would differ everywhere)
    moved = [k for k in a if not (a[k] == b[k]).all()]
    assert moved and not set(moved) & set(memory)


def test_recipe_defaults_to_the_init_checkpoints_config(synthetic_data: Path, tmp_path: Path):
    """Without --config and --recipe, a run from a tiny checkpoint trains the tiny recipe (not
    the paper's, whose VLM LoRA and learning rates are for a pretrained reference model)."""
    first, second = tmp_path / "first", tmp_path / "second"
    run_cli("--data", str(synthetic_data), "--out", str(first), *BASE)
    one = ["--set", "stage1_updates=1", "--set", "stage1_batch=4", "--set", "cycles=0"]
    run_cli("--data", str(synthetic_data), "--out", str(second), "--init", str(first), *one, config=None)
    info = json.loads((second / "training.json").read_text())
    assert info["recipe"]["name"] == "tiny" and info["recipe"]["vlm_lora_rank"] == 0


def test_init_from_an_imported_pi05_takes_its_config_and_tokenizer(synthetic_data: Path, tmp_path: Path):
    """Stage 0 from pi0.5: ``t2mem-import`` then ``t2mem-train --init`` with no ``--config``."""
    from t2mem import checkpoint
    from t2mem.config import get_config
    from t2mem.openpi_import import main as import_main
    from t2mem.openpi_layout import tiny_sentencepiece, write_openpi_checkpoint

    dims = {"state": 5, "actions": 5}  # the synthetic episodes' state and action sizes
    stats = {
        k: {"mean": [0.0] * n, "std": [1.0] * n, "q01": [-1.0] * n, "q99": [1.0] * n} for k, n in dims.items()
    }
    pi05, imported, trained = tmp_path / "pi05", tmp_path / "imported", tmp_path / "trained"
    write_openpi_checkpoint(
        pi05, get_config("tiny"), seed=3, norm_stats=stats, tokenizer_model=tiny_sentencepiece(200)
    )
    args = ["--openpi", str(pi05), "--config", "tiny", "--out", str(imported), "--max-token-len", "48"]
    assert import_main([*args, "--discrete-state-input", "false"]) == 0
    run_cli(
        "--data",
        str(synthetic_data),
        "--out",
        str(trained),
        "--init",
        str(imported),
        *BASE,
        *POLICY_ONLY,
        config=None,
    )
    start, end = checkpoint.load(imported), checkpoint.load(trained)
    assert end.cfg == start.cfg and end.cfg.tokenizer == "gemma"
    assert end.tokenizer.encode("pick") == start.tokenizer.encode("pick")  # its tokenizer.model came along
    a = load_file(str(imported / "model.safetensors"))
    b = load_file(str(trained / "model.safetensors"))
    moved = [k for k in a if not (a[k] == b[k]).all()]
    assert moved and len(moved) < len(a)  # trained from the import, not from a fresh init


def test_bad_maps_and_misfits_are_usage_errors(synthetic_data: Path, tmp_path: Path, capsys):
    """Refused before a model is built (in process: nothing here trains)."""
    from t2mem.train import cli, lerobot

    lerobot.convert(synthetic_data, tmp_path / "lr")
    args = ["--config", "tiny", "--out", str(tmp_path / "x"), *BASE]
    left = '{"cameras": {"front": "observation.images.left"}}'
    assert cli.main([*args, "--data", str(tmp_path / "lr"), "--lerobot-map", left]) == 2
    assert "'observation.images.left' (camera 'front') missing" in capsys.readouterr().err
    assert cli.main([*args, "--data", str(synthetic_data), "--lerobot-map", "{}"]) == 2
    assert "feature map applies to LeRobot datasets only" in capsys.readouterr().err
    assert cli.main([*args, "--data", str(tmp_path / "lr"), "--lerobot-map", '{"state": 1}']) == 2
    assert "state: expected a feature key" in capsys.readouterr().err
    renamed = '{"cameras": {"left": "observation.images.front"}}'
    assert cli.main([*args, "--data", str(tmp_path / "lr"), "--lerobot-map", renamed]) == 2
    assert "camera(s) ['left'] not among the config's ['front', 'wrist']" in capsys.readouterr().err
    assert cli.main([*args, "--data", str(synthetic_data), "--model-set", "proprio_dim=4"]) == 2
    assert "state dim 5 (the config's proprio_dim is 4)" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
