"""Checkpoint round trips and every load error (tiny config)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from t2mem import checkpoint
from t2mem.checkpoint import CheckpointError
from t2mem.config import get_config
from t2mem.normalize import FieldStats, NormStats
from t2mem.policy import T2MemPolicy
from t2mem.testing import random_observation, tiny_policy, torch_threads


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[T2MemPolicy, Path]:
    policy = tiny_policy(3)
    policy.norm_stats = NormStats(
        state=FieldStats(q01=(-1.0, -2.0, -3.0, -4.0, -5.0), q99=(1.0, 2.0, 3.0, 4.0, 5.0)),
        actions=FieldStats(q01=(-0.5,) * 5, q99=(0.5, 1.0, 1.5, 2.0, 2.5)),
        mode="quantile",
    )
    out = checkpoint.save(policy, tmp_path_factory.mktemp("ckpt") / "tiny")
    return policy, out


def copy_of(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


def test_round_trip_is_exact(saved):
    policy, path = saved
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors", "norm_stats.json"]
    loaded = checkpoint.load(path)
    assert loaded.cfg == policy.cfg and loaded.norm_stats == policy.norm_stats
    ref = dict(policy.named_parameters())
    for n, p in loaded.named_parameters():
        assert p.dtype == ref[n].dtype and torch.equal(p, ref[n]), n
    rng = np.random.default_rng(0)
    obs = [random_observation(policy.cfg, rng) for _ in range(2)]
    noise = policy.make_noise(2, torch.Generator().manual_seed(0))
    states = policy.new_state(2)
    a = policy.act(obs, states, noise=noise).actions
    b = loaded.act(obs, loaded.new_state(2), noise=noise).actions
    assert torch.equal(a, b)


def test_bf16_weights_keep_fast_state_fp32(saved, tmp_path):
    policy, _ = saved
    path = checkpoint.save(policy, tmp_path / "bf16", weights_dtype=torch.bfloat16)
    raw = load_file(str(path / "model.safetensors"))
    keep = policy.fp32_names()
    assert keep and all(raw[n].dtype == torch.float32 for n in keep)
    assert all(t.dtype == torch.bfloat16 for n, t in raw.items() if n not in keep)
    loaded = checkpoint.load(path)
    assert loaded.dtype == torch.bfloat16
    w0, ref = loaded.init_states()[0], policy.init_states()[0]
    assert w0.w1.dtype == torch.float32 and torch.equal(w0.w1, ref.w1)
    as_fp32 = checkpoint.load(path, dtype=torch.float32)
    assert as_fp32.dtype == torch.float32
    torch.testing.assert_close(as_fp32.embed.weight, policy.embed.weight, atol=0, rtol=2**-8)
    assert json.loads((path / "config.json").read_text())["weights_dtype"] == "bfloat16"


def test_cli_writes_a_loadable_checkpoint(tmp_path, capsys):
    assert checkpoint.main(["--config", "tiny", "--seed", "7", "--out", str(tmp_path / "init")]) == 0
    assert "wrote" in capsys.readouterr().out
    a = checkpoint.load(tmp_path / "init")
    b = T2MemPolicy(get_config("tiny"), seed=7)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    with pytest.raises(SystemExit):
        checkpoint.main(["--config", "tiny", "--out", str(tmp_path / "init")])  # exists, no --force


@pytest.mark.parametrize("name", ["config.json", "model.safetensors", "norm_stats.json"])
def test_missing_file(saved, tmp_path, name):
    path = copy_of(saved[1], tmp_path)
    (path / name).unlink()
    with pytest.raises(CheckpointError, match=f"{name}: file: expected an existing file, got missing") as err:
        checkpoint.load(path)
    assert err.value.path.endswith(name)


def test_missing_directory(tmp_path):
    with pytest.raises(CheckpointError, match="directory: expected an existing checkpoint directory"):
        checkpoint.load(tmp_path / "nope")


def _edit_config(path: Path, fn) -> None:
    doc = json.loads((path / "config.json").read_text())
    fn(doc)
    (path / "config.json").write_text(json.dumps(doc))


def test_config_that_does_not_match_the_weights(saved, tmp_path):
    path = copy_of(saved[1], tmp_path)
    _edit_config(path, lambda d: d["config"]["expert"].update(mlp_dim=512))
    with pytest.raises(
        CheckpointError,
        match=r"tensor 'expert\.0\.mlp\.gate_up\.weight': expected shape \[1024, 128\]"
        r" \(from config\.json\), got shape \[512, 128\]",
    ):
        checkpoint.load(path)


def test_config_with_more_layers_than_the_weights(saved, tmp_path):
    path = copy_of(saved[1], tmp_path)

    def deeper(d):
        d["config"]["vlm"]["depth"] = 5
        d["config"]["expert"]["depth"] = 5

    _edit_config(path, deeper)
    with pytest.raises(
        CheckpointError, match=r"model\.safetensors: tensor '.*\.4\..*': expected shape .* got missing"
    ):
        checkpoint.load(path)


def test_unknown_and_invalid_config_fields(saved, tmp_path):
    path = copy_of(saved[1], tmp_path)
    _edit_config(path, lambda d: d["config"].update(colour="red"))
    with pytest.raises(
        CheckpointError, match=r"config\.json: config\.colour: .*got unknown key\(s\) \['colour'\]"
    ):
        checkpoint.load(path)
    path = copy_of(saved[1], tmp_path / "b")
    _edit_config(path, lambda d: d["config"]["memory"].update(heads=3))
    with pytest.raises(
        CheckpointError, match=r"config\.memory\.heads: expected .* = expert\.width \(128\), not 96"
    ):
        checkpoint.load(path)
    path = copy_of(saved[1], tmp_path / "c")
    _edit_config(path, lambda d: d.update(format="something-else"))
    with pytest.raises(CheckpointError, match="format: expected 't2mem-checkpoint'"):
        checkpoint.load(path)
    path = copy_of(saved[1], tmp_path / "d")
    (path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="json: expected valid JSON"):
        checkpoint.load(path)


def test_wrong_shape_and_dtype_and_unknown_tensor(saved, tmp_path):
    path = copy_of(saved[1], tmp_path)
    weights = path / "model.safetensors"
    tensors = load_file(str(weights))
    tensors["interface.memory.1.w1"] = torch.zeros(1, 4, 32, 64)
    save_file(tensors, str(weights))
    with pytest.raises(
        CheckpointError, match=r"tensor 'interface\.memory\.1\.w1': expected shape \[1, 4, 32, 128\]"
    ):
        checkpoint.load(path)
    tensors = load_file(str(saved[1] / "model.safetensors"))
    tensors["interface.memory.1.w1"] = tensors["interface.memory.1.w1"].to(torch.bfloat16)
    save_file(tensors, str(weights))
    with pytest.raises(
        CheckpointError, match=r"tensor 'interface\.memory\.1\.w1': expected dtype torch\.float32"
    ):
        checkpoint.load(path)
    tensors = load_file(str(saved[1] / "model.safetensors"))
    tensors["extra.weight"] = torch.zeros(2)
    save_file(tensors, str(weights))
    with pytest.raises(
        CheckpointError, match=r"tensor 'extra\.weight': expected no such tensor in config 'tiny'"
    ):
        checkpoint.load(path)
    weights.write_bytes(b"\x00" * 16)
    with pytest.raises(CheckpointError, match=r"model\.safetensors: header length: expected 2 to 8 bytes"):
        checkpoint.load(path)


def test_bad_norm_stats(saved, tmp_path):
    path = copy_of(saved[1], tmp_path)
    doc = json.loads((path / "norm_stats.json").read_text())
    doc["state"]["q01"] = [0.0, 0.0]
    (path / "norm_stats.json").write_text(json.dumps(doc))
    with pytest.raises(
        CheckpointError, match=r"norm_stats\.json: norm stats: .*state\.q01: expected 5 values, got 2"
    ):
        checkpoint.load(path)
    del doc["state"]["q01"]
    (path / "norm_stats.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"state\.q01: missing \(required by mode 'quantile'\)"):
        checkpoint.load(path)


def test_no_pickle_in_the_package():
    """Checkpoints and everything else are JSON + safetensors: no torch.load / pickle in t2mem."""
    root = Path(checkpoint.__file__).parent
    banned = ("torch" + ".load(", "import " + "pickle", "from " + "pickle")
    for src in root.glob("*.py"):
        text = src.read_text()
        for word in banned:
            assert word not in text, (src.name, word)
