"""LoRA merge for serving: a merged checkpoint acts like the unmerged one; format versions."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from t2mem import checkpoint, lora
from t2mem.config import LoRAConfig, get_config
from t2mem.export import main
from t2mem.policy import T2MemPolicy
from t2mem.testing import perturb, torch_threads

TRAINED = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-unmask"  # a version-2 document
# FP32 merge: W + s B A is one rounding per weight; the actions after 10 Euler steps through
# 4 VLM and 4 expert layers differ by rounding only.
ATOL = 1e-5


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


def lora_policy(seed: int = 0, targets=("q", "k", "v", "o", "gate_up", "down")) -> T2MemPolicy:
    policy = perturb(T2MemPolicy(get_config("tiny", vlm_lora=LoRAConfig(4, 8.0, targets)), seed=seed), seed)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():  # trained-looking adapters: B != 0
        for n, p in policy.named_parameters():
            if n.endswith("lora_b"):
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)
    return policy.eval()


def observations(cfg, n: int = 2) -> list[dict]:
    rng = np.random.default_rng(0)
    return [
        {
            "images": {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in cfg.cameras},
            "state": rng.normal(size=cfg.proprio_dim).astype(np.float32),
            "prompt": ["pick up the red cube", "open the drawer"][i % 2],
        }
        for i in range(n)
    ]


def act(policy: T2MemPolicy, obs) -> torch.Tensor:
    noise = torch.randn(
        len(obs), policy.cfg.horizon, policy.cfg.action_pad_dim, generator=torch.Generator().manual_seed(7)
    )
    states = policy.new_state(len(obs))
    policy.observe(obs, states, in_place=True)  # a write first, so the memory path is exercised
    return policy.act(obs, states, noise=noise).actions


def test_attach_changes_nothing_and_adapters_change_the_output():
    base = perturb(T2MemPolicy(get_config("tiny"), seed=0), 0).eval()
    obs = observations(base.cfg)
    before = act(base, obs)
    lora.attach(base, LoRAConfig(4, 8.0))
    # 4 layers x rank 4 x (in + out) of q, o (128 -> 128), k, v (128 -> 32), gate_up (128 -> 1024), down
    assert lora.count(base) == 4 * 4 * (2 * (128 + 128) + 2 * (128 + 32) + (128 + 1024) + (512 + 128))
    torch.testing.assert_close(act(base, obs), before, rtol=0, atol=0)
    trained = lora_policy()
    assert (act(trained, obs) - act(lora.merge(lora_policy()), obs)).abs().max() < ATOL
    assert (act(trained, obs) - before).abs().max() > 1e-3  # the adapters matter


def test_merged_checkpoint_serves_the_same_actions(tmp_path, capsys):
    policy = lora_policy()
    src = checkpoint.save(policy, tmp_path / "lora")
    doc = json.loads((src / "config.json").read_text())
    assert doc["version"] == checkpoint.VERSION == 2 and doc["config"]["vlm_lora"]["rank"] == 4
    assert main(["--merge-lora", str(src), "--out", str(tmp_path / "merged")]) == 0
    assert "LoRA parameters merged" in capsys.readouterr().out
    merged = checkpoint.load(tmp_path / "merged")
    assert merged.cfg.vlm_lora.rank == 0 and lora.count(merged) == 0
    assert not any("lora" in n for n, _ in merged.named_parameters())
    unmerged = checkpoint.load(src)
    obs = observations(policy.cfg)
    a, b = act(unmerged, obs), act(merged, obs)
    assert (a - b).abs().max() < ATOL, float((a - b).abs().max())
    torch.testing.assert_close(act(policy, obs), a, rtol=0, atol=0)  # save/load is exact


def test_export_errors(tmp_path):
    with pytest.raises(SystemExit):
        main(["--merge-lora", str(tmp_path), "--out", str(tmp_path)])
    assert main(["--merge-lora", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


def test_version_1_checkpoints_still_load(tmp_path):
    """Version 1 (before LoRA and tokenizer files): a trained model written as version 1 loads
    with LoRA off and acts like the version-2 document."""
    doc = json.loads((TRAINED / "config.json").read_text())
    assert doc["version"] in checkpoint.READABLE_VERSIONS
    v1 = tmp_path / "v1"
    shutil.copytree(TRAINED, v1, ignore=shutil.ignore_patterns("eval", "*.png"))
    doc["version"] = 1
    doc["config"].pop("vlm_lora", None)
    (v1 / "config.json").write_text(json.dumps(doc))
    policy = checkpoint.load(v1)
    assert policy.cfg.vlm_lora == LoRAConfig() and policy.cfg.tokenizer == "bytes"
    reference = checkpoint.load(TRAINED)
    for (name, a), (_, b) in zip(policy.state_dict().items(), reference.state_dict().items()):
        assert torch.equal(a, b), name
    # a version-1 document cannot claim the version-2 features
    copy = tmp_path / "v1-lora"
    shutil.copytree(v1, copy)
    doc["config"]["vlm_lora"] = {"rank": 2, "alpha": 16.0, "targets": ["q"]}
    (copy / "config.json").write_text(json.dumps(doc))
    with pytest.raises(checkpoint.CheckpointError, match="version: expected 2"):
        checkpoint.load(copy)
    doc["version"] = 3
    (copy / "config.json").write_text(json.dumps(doc))
    with pytest.raises(checkpoint.CheckpointError, match=r"version: expected one of \[1, 2\], got 3"):
        checkpoint.load(copy)
