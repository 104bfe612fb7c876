"""Configs: named variants, validation, serialization, and the reference parameter accounting."""

from __future__ import annotations

import dataclasses

import pytest

from t2mem import params
from t2mem.config import PolicyConfig, get_config, names
from t2mem.plan import main


def test_reference_parameter_counts_match_the_paper():
    """Counted on the meta device (nothing allocated). Appendix A figures."""
    cfg = get_config("reference")
    groups = params.count_config(cfg)
    assert groups["memory Q/K/V projections"] == 3 * 18 * (1024 * 1024 + 1024) == 56_678_400
    assert groups["fast-state init W0"] == 18 * 16 * (2 * 64 * 256 + 256 + 64) == 9_529_344
    assert groups["interface q/k/v adapters"] == 18 * 16 * ((1024 + 2048) + 2 * (1024 + 256)) == 1_622_016
    # 16 x 1024 embeddings + 18 x 1024 gates + 18 rho + (32 x 1024 + 1024) proprio projection
    small = groups["interface embeddings + gates + step multipliers + proprio projection"]
    assert small == 16 * 1024 + 18 * 1024 + 18 + 32 * 1024 + 1024 == 68_626
    added = sum(groups[g] for g in params.ADDED)
    assert added == 67_898_386 and round(added / 1e6, 2) == 67.90


def test_reference_sizes():
    cfg = get_config("reference")
    assert (cfg.vlm.width, cfg.vlm.depth, cfg.vlm.mlp_dim) == (2048, 18, 16_384)
    assert (cfg.expert.width, cfg.expert.depth, cfg.expert.mlp_dim) == (1024, 18, 4096)
    assert (cfg.vlm.num_heads, cfg.vlm.num_kv_heads, cfg.vlm.head_dim) == (8, 1, 256)
    assert cfg.vision.tokens_per_image == 256
    assert (cfg.memory.num_tokens, cfg.memory.width, cfg.memory.heads, cfg.memory.hidden) == (
        16,
        1024,
        16,
        256,
    )
    assert (cfg.horizon, cfg.action_pad_dim, cfg.num_steps) == (64, 32, 10)


def test_every_variant_round_trips_through_json_dicts():
    for name in names():
        cfg = get_config(name)
        assert PolicyConfig.from_dict(cfg.to_dict()) == cfg
    tiny = get_config("tiny")
    assert (tiny.proprio_dim, tiny.action_dim, len(tiny.cameras)) == (5, 5, 2)


def test_overrides_and_errors():
    assert get_config("tiny", horizon=32).horizon == 32
    with pytest.raises(KeyError, match="unknown config 'huge'"):
        get_config("huge")
    with pytest.raises(ValueError, match="vlm.depth .* must equal expert.depth"):
        dataclasses.replace(get_config("tiny"), vlm=dataclasses.replace(get_config("tiny").vlm, depth=3))
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['bogus'\]"):
        PolicyConfig.from_dict({**get_config("tiny").to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="config.horizon: expected int"):
        PolicyConfig.from_dict({**get_config("tiny").to_dict(), "horizon": "64"})


def test_cli_prints_the_table(capsys):
    assert main(["reference"]) == 0
    out = capsys.readouterr().out
    assert "56,678,400" in out and "9,529,344" in out and "1,622,016" in out and "67,898,386" in out
