"""openpi pi0.5 import: every tensor by name and shape, refusals by name, norm stats, the CLI.

The scaled-down checkpoints are written in openpi's exact key layout (``t2mem.openpi_layout``)
at the tiny config's sizes; the reference layout is checked on the meta device against the
module structure transformers builds (names and shapes only, nothing allocated).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict

import numpy as np
import pytest
import torch
from transformers import GemmaConfig, GemmaForCausalLM, PaliGemmaConfig, SiglipVisionConfig
from transformers.models.paligemma.modeling_paligemma import PaliGemmaForConditionalGeneration

from t2mem import checkpoint
from t2mem.config import LoRAConfig, get_config
from t2mem.openpi_import import (
    EMBED,
    LM_HEAD,
    OpenpiImportError,
    import_openpi,
    main,
    plan_import,
    read_layout,
)
from t2mem.openpi_layout import P, openpi_shapes, tiny_sentencepiece, write_openpi_checkpoint
from t2mem.testing import torch_threads

STATS = {
    "state": {"mean": [0.1] * 4, "std": [2.0] * 4, "q01": [-1.0] * 4, "q99": [3.0] * 4},
    "actions": {"mean": [0.0] * 6, "std": [1.0] * 6, "q01": [-2.0] * 6, "q99": [2.0] * 6},
}
# what openpi's converter leaves out of config.json (its training config sets them)
PROMPT = {"max_token_len": 48, "discrete_state_input": False}
VISION = P + "paligemma.model.vision_tower.vision_model.encoder.layers."
LM = P + "paligemma.model.language_model.layers."
EXPERT = P + "gemma_expert.model.layers."


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def spm() -> bytes:
    return tiny_sentencepiece(200)


@pytest.fixture(scope="module")
def openpi_dir(tmp_path_factory, spm):
    d = tmp_path_factory.mktemp("pi05")
    tensors = write_openpi_checkpoint(
        d, get_config("tiny"), seed=3, norm_stats=STATS, tokenizer_model=spm, config_extra=PROMPT
    )
    return d, tensors


def test_every_tensor_is_mapped_by_name_and_shape(openpi_dir):
    d, src = openpi_dir
    got = import_openpi(d, get_config("tiny"), seed=5)
    w = dict(got.policy.named_parameters())
    # vision: separate q/k/v -> fused qkv (rows q, k, v), biases too
    for i in range(2):
        s = f"{VISION}{i}.self_attn."
        qkv = torch.cat([src[f"{s}{p}_proj.weight"] for p in "qkv"])
        torch.testing.assert_close(w[f"vision.blocks.{i}.qkv.weight"], qkv, rtol=0, atol=0)
        torch.testing.assert_close(
            w[f"vision.blocks.{i}.qkv.bias"],
            torch.cat([src[f"{s}{p}_proj.bias"] for p in "qkv"]),
            rtol=0,
            atol=0,
        )
    # VLM: gate/up -> gate_up (gate rows first); Gemma norm weights -> scale (same 1 + w convention)
    l = 3
    gate, up = src[f"{LM}{l}.mlp.gate_proj.weight"], src[f"{LM}{l}.mlp.up_proj.weight"]
    assert torch.equal(w[f"vlm.{l}.mlp.gate_up.weight"], torch.cat([gate, up]))
    assert torch.equal(w[f"vlm.{l}.pre_ffw_norm.scale"], src[f"{LM}{l}.post_attention_layernorm.weight"])
    assert torch.equal(w[f"vlm.{l}.attn.o.weight"], src[f"{LM}{l}.self_attn.o_proj.weight"])
    # the embedding from lm_head (save_model kept that name of the tied pair)
    assert torch.equal(w["embed.weight"], src[LM_HEAD])
    # action expert: adaptive norms' dense maps -> modulation; final norm; projections
    assert torch.equal(
        w["expert.2.pre_attn_norm.modulation.weight"], src[f"{EXPERT}2.input_layernorm.dense.weight"]
    )
    assert torch.equal(
        w["expert.2.pre_attn_norm.modulation.bias"], src[f"{EXPERT}2.input_layernorm.dense.bias"]
    )
    assert torch.equal(w["final_norm.modulation.weight"], src[P + "gemma_expert.model.norm.dense.weight"])
    for ours, theirs in (
        ("action_in", "action_in_proj"),
        ("action_out", "action_out_proj"),
        ("time_mlp_in", "time_mlp_in"),
    ):
        assert torch.equal(w[f"{ours}.weight"], src[f"{theirs}.weight"])
        assert torch.equal(w[f"{ours}.bias"], src[f"{theirs}.bias"])
    # every non-fresh T2Mem tensor equals (a concatenation of) openpi tensors
    flat = {n: t for n, t in src.items()}
    for r in got.plan.rules:
        want = torch.cat([flat[s] for s in r.sources]) if len(r.sources) > 1 else flat[r.sources[0]]
        assert torch.equal(w[r.target], want), r.target
    assert set(got.plan.skipped) == {
        P + "gemma_expert.lm_head.weight",
        P + "paligemma.model.language_model.norm.weight",
    }


def test_memory_interface_starts_at_its_init(openpi_dir):
    d, _ = openpi_dir
    policy = import_openpi(d, get_config("tiny"), seed=5).policy
    m = get_config("tiny").memory
    for mem in policy.interface.memory:
        torch.testing.assert_close(torch.tanh(mem.alpha), torch.full_like(mem.alpha, m.gate_init))
        torch.testing.assert_close(mem.rho, torch.tensor(m.rho_init))
        assert float(mem.b1.detach().abs().max()) == 0.0 and 0.015 < float(mem.w1.detach().std()) < 0.025
    for a in policy.interface.adapters:
        assert float(a.q.up.weight.detach().abs().max()) == 0.0  # adapters start as no change
    assert float(policy.state_proj.bias.detach().abs().max()) == 0.0


def test_norm_stats_and_tokenizer_come_along(openpi_dir, tmp_path, spm):
    d, _ = openpi_dir
    got = import_openpi(d, get_config("tiny"))
    cfg = got.policy.cfg
    assert (cfg.proprio_dim, cfg.action_dim, cfg.tokenizer) == (4, 6, "gemma")
    assert got.norm_mode == "quantile" and got.policy.norm_stats.state.q99 == (3.0,) * 4
    # quantile normalization as openpi's: 2 (x - q01) / (q99 - q01 + 1e-6) - 1
    x = torch.tensor([[0.5, 1.0, -1.0, 3.0]])
    want = 2 * (x - -1.0) / (3.0 - -1.0 + 1e-6) - 1
    torch.testing.assert_close(got.policy.norm_stats.normalize_state(x), want)
    assert import_openpi(d, get_config("tiny"), norm_mode="mean_std").policy.norm_stats.mode == "mean_std"
    out = checkpoint.save(got.policy, tmp_path / "ckpt")
    assert (out / "tokenizer.model").read_bytes() == spm
    doc = json.loads((out / "config.json").read_text())
    assert doc["version"] == 2 and doc["config"]["tokenizer"] == "gemma"
    back = checkpoint.load(out)
    assert back.tokenizer.encode("pick up the cube") == got.policy.tokenizer.encode("pick up the cube")


@pytest.mark.parametrize("tied", ["embed_tokens", "both"])
def test_either_name_of_the_tied_embedding(tmp_path, spm, tied):
    write_openpi_checkpoint(tmp_path, get_config("tiny"), tied=tied, tokenizer_model=spm, config_extra=PROMPT)
    got = import_openpi(tmp_path, get_config("tiny"))
    assert EMBED in {s for r in got.plan.rules for s in r.sources}
    assert (LM_HEAD in got.plan.skipped) == (tied == "both")


def layout(**kw) -> dict[str, tuple[int, ...]]:
    return openpi_shapes(get_config("tiny"), **kw)


def test_refuses_unmapped_missing_and_mis_shaped_tensors_by_name():
    cfg = get_config("tiny")
    bad = layout()
    gone = f"{LM}1.self_attn.k_proj.weight"
    del bad[gone]
    bad["paligemma_with_expert.extra.weight"] = (3,)
    bad[f"{EXPERT}0.mlp.down_proj.weight"] = (128, 255)
    bad["action_out_proj.bias"] = (31,)
    with pytest.raises(OpenpiImportError) as e:
        plan_import(bad, cfg, "x/model.safetensors")
    err = e.value
    assert err.missing == [gone]
    assert err.unmapped == ["paligemma_with_expert.extra.weight"]
    assert err.mis_shaped == [
        ("action_out_proj.bias", (32,), (31,)),
        (f"{EXPERT}0.mlp.down_proj.weight", (128, 256), (128, 255)),
    ]
    assert gone in str(err) and "expected [32], got [31]" in str(err)
    # a config that does not fit the file names every tensor that differs
    with pytest.raises(OpenpiImportError, match="mis-shaped") as e:
        plan_import(layout(), get_config("tiny", vocab_size=300))
    assert {n for n, _, _ in e.value.mis_shaped} == {LM_HEAD, P + "gemma_expert.lm_head.weight"}


def test_refuses_a_config_with_lora():
    with pytest.raises(OpenpiImportError, match="config.vlm_lora: expected rank 0"):
        plan_import(layout(), get_config("tiny", vlm_lora=LoRAConfig(4)))


def test_refuses_a_pi0_checkpoint():
    cfg = get_config("tiny")
    pi0 = layout()
    for name in ("time_mlp_in", "time_mlp_out"):
        del pi0[name + ".weight"], pi0[name + ".bias"]
    pi0.update({"state_proj.weight": (128, 32), "action_time_mlp_in.weight": (128, 256)})
    with pytest.raises(OpenpiImportError, match="a pi0 checkpoint .*state_proj.weight"):
        plan_import(pi0, cfg)


def test_file_errors_change_nothing(tmp_path, spm):
    with pytest.raises(OpenpiImportError, match="no such file"):
        read_layout(tmp_path / "model.safetensors")
    (tmp_path / "model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(OpenpiImportError, match="readable safetensors"):
        read_layout(tmp_path / "model.safetensors")
    d = tmp_path / "x"
    write_openpi_checkpoint(d, get_config("tiny"), norm_stats=STATS, config_extra=PROMPT)
    with pytest.raises(OpenpiImportError, match="tokenizer: .*--tokenizer"):
        import_openpi(d, get_config("tiny"))
    (d / "tokenizer.model").write_bytes(spm)
    (d / "assets" / "other").mkdir()
    (d / "assets" / "other" / "norm_stats.json").write_text(json.dumps({"norm_stats": STATS}))
    with pytest.raises(OpenpiImportError, match="several norm stats .*--asset-id"):
        import_openpi(d, get_config("tiny"))
    assert import_openpi(d, get_config("tiny"), asset_id="other").norm_stats_from.parent.name == "other"
    (d / "assets" / "other" / "norm_stats.json").write_text(json.dumps({"state": {}}))
    with pytest.raises(OpenpiImportError, match='norm stats: expected {"norm_stats"'):
        import_openpi(d, get_config("tiny"), asset_id="other")


def reference_layout_from_transformers() -> dict[str, tuple[int, ...]]:
    """openpi's pi0.5 file at reference sizes, from the modules transformers builds (meta device):
    PaliGemma (3B layout) + Gemma 300M as the expert with openpi's adaptive norms (``dense``
    [3W, W] + bias instead of ``weight``; no token embedding), the projections, and
    save_model's choice of one name per tied pair. transformers 5 drops SigLIP's
    ``vision_model.`` level, which openpi's transformers 4.53 has."""
    vc = SiglipVisionConfig(
        hidden_size=1152,
        intermediate_size=4304,
        num_hidden_layers=27,
        num_attention_heads=16,
        image_size=224,
        patch_size=14,
        vision_use_head=False,
    )
    tc = GemmaConfig(
        hidden_size=2048,
        intermediate_size=16384,
        num_hidden_layers=18,
        num_attention_heads=8,
        num_key_value_heads=1,
        head_dim=256,
        vocab_size=257152,
    )
    ec = GemmaConfig(
        hidden_size=1024,
        intermediate_size=4096,
        num_hidden_layers=18,
        num_attention_heads=8,
        num_key_value_heads=1,
        head_dim=256,
        vocab_size=257152,
    )
    with torch.device("meta"):
        vlm = PaliGemmaForConditionalGeneration(
            PaliGemmaConfig(vision_config=vc.to_dict(), text_config=tc.to_dict(), projection_dim=2048)
        )
        expert = GemmaForCausalLM(ec)
    out: dict[str, tuple[int, ...]] = {}
    tied: dict[int, list[str]] = defaultdict(list)
    for n, p in vlm.named_parameters(remove_duplicate=False):
        n = P + "paligemma." + n.replace("model.vision_tower.", "model.vision_tower.vision_model.", 1)
        tied[id(p)].append(n)
        out[n] = tuple(p.shape)
    for names in tied.values():  # save_model keeps the first name in sorted order
        for n in sorted(names)[1:]:
            del out[n]
    for n, p in expert.named_parameters(remove_duplicate=False):
        if n == "model.embed_tokens.weight":
            continue  # openpi sets the expert's embed_tokens to None (its lm_head stays)
        if n.endswith("norm.weight"):
            w = p.shape[0]
            base = P + "gemma_expert." + n[: -len("weight")]
            out[base + "dense.weight"], out[base + "dense.bias"] = (3 * w, w), (3 * w,)
            continue
        out[P + "gemma_expert." + n] = tuple(p.shape)
    for n, (o, i) in {
        "action_in_proj": (1024, 32),
        "action_out_proj": (32, 1024),
        "time_mlp_in": (1024, 1024),
        "time_mlp_out": (1024, 1024),
    }.items():
        out[n + ".weight"], out[n + ".bias"] = (o, i), (o,)
    return out


def test_reference_shapes_on_the_meta_device():
    ref = reference_layout_from_transformers()
    assert ref == openpi_shapes(get_config("reference"))  # the generator's layout is transformers'
    plan = plan_import(ref, get_config("reference"))
    mapped = sum(math.prod(ref[s]) for r in plan.rules for s in r.sources)
    assert mapped == sum(math.prod(s) for n, s in ref.items() if n not in plan.skipped)
    assert len(plan.rules) == 3 + 27 * 12 + 4 + 1 + 18 * 8 + 18 * 10 + 2 + 8


def test_cli_import_then_load_and_act(openpi_dir, tmp_path, capsys):
    d, _ = openpi_dir
    out = tmp_path / "t2mem"
    assert main(["--openpi", str(d), "--config", "tiny", "--out", str(out)]) == 0
    assert "tensors mapped" in capsys.readouterr().out
    policy = checkpoint.load(out)
    obs = {
        "images": {c: np.zeros((64, 64, 3), np.uint8) for c in policy.cfg.cameras},
        "state": np.zeros(4, np.float32),
        "prompt": "pick up the red cube",
    }
    noise = torch.randn(
        1, policy.cfg.horizon, policy.cfg.action_pad_dim, generator=torch.Generator().manual_seed(0)
    )
    r = policy.act(obs, policy.new_state(1), noise=noise)
    assert r.actions.shape == (1, policy.cfg.horizon, 6) and bool(torch.isfinite(r.actions).all())
    with pytest.raises(SystemExit):  # an existing checkpoint is not overwritten without --force
        main(["--openpi", str(d), "--config", "tiny", "--out", str(out)])
    bad = tmp_path / "bad"
    write_openpi_checkpoint(
        bad,
        get_config("tiny", vocab_size=300),
        tokenizer_model=(d / "tokenizer.model").read_bytes(),
        config_extra=PROMPT,
    )
    assert main(["--openpi", str(bad), "--config", "tiny", "--out", str(tmp_path / "never")]) == 2
    assert (
        "paligemma_with_expert.paligemma.lm_head.weight (expected [259, 128], got [300, 128])"
        in capsys.readouterr().err
    )
    assert not (tmp_path / "never").exists()


def _config_error(d, **kw) -> str:
    with pytest.raises(OpenpiImportError) as e:
        import_openpi(d, get_config("tiny"), **kw)
    return str(e.value)


def test_openpis_config_is_read_and_what_cannot_be_mapped_is_refused_by_field(tmp_path, spm):
    d = tmp_path / "pi05"
    write_openpi_checkpoint(d, get_config("tiny"), norm_stats=STATS, tokenizer_model=spm)
    doc = json.loads((d / "config.json").read_text())
    assert doc == {"action_dim": 32, "action_horizon": 64, "precision": "float32"}  # the converter's fields
    assert "field 'max_token_len': not in config.json; name the training config with --openpi-config" in (
        _config_error(d)
    )
    got = import_openpi(d, get_config("tiny"), overrides=PROMPT)
    assert (got.policy.cfg.horizon, got.policy.cfg.max_prompt_tokens) == (64, 48)
    assert got.openpi_config.sources[0] == ("action_dim", str(d / "config.json"))
    # a training config whose horizon is not the file's
    assert "field 'action_horizon': " in _config_error(d, train_config="pi05_libero")
    (d / "config.json").write_text(json.dumps({**doc, "action_horizon": 10}))
    cfg = import_openpi(d, get_config("tiny"), train_config="pi05_libero").policy.cfg
    assert (cfg.horizon, cfg.max_prompt_tokens, cfg.state_in_prompt) == (10, 200, False)
    cfg = import_openpi(
        d, get_config("tiny"), overrides={"max_token_len": 64, "discrete_state_input": True}
    ).policy.cfg
    assert (cfg.horizon, cfg.max_prompt_tokens, cfg.state_in_prompt) == (10, 64, True)
    for bad, field in (
        ({**doc, "pi05": False}, "field 'pi05': expected true, got false (a pi0 checkpoint"),
        ({**doc, "paligemma_variant": "gemma_2b"}, "field 'paligemma_variant': gemma_2b has"),
        ({**doc, "paligemma_variant": "gemma_7b"}, "field 'paligemma_variant': expected one of"),
        ({**doc, "action_expert": 3}, "field 'action_expert': expected one of openpi's Pi0Config fields"),
        ({**doc, "action_horizon": "10"}, "field 'action_horizon': expected int, got '10'"),
        ({"format": "t2mem-checkpoint"}, "a T2Mem checkpoint, not openpi's"),
    ):
        (d / "config.json").write_text(json.dumps(bad))
        assert field in _config_error(d, overrides=PROMPT), bad
    (d / "config.json").unlink()
    assert "expected openpi's config.json" in _config_error(d, overrides=PROMPT)


def test_cli_refuses_before_allocating_and_names_the_field(tmp_path, spm, capsys):
    d = tmp_path / "pi05"
    write_openpi_checkpoint(d, get_config("tiny"), tokenizer_model=spm)
    out = tmp_path / "never"
    assert main(["--openpi", str(d), "--config", "tiny", "--out", str(out)]) == 2
    assert "field 'max_token_len'" in capsys.readouterr().err and not out.exists()
    (d / "model.safetensors").unlink()
    assert main(["--openpi", str(d), "--config", "tiny", "--out", str(out), "--max-token-len", "48"]) == 2
    assert "model.safetensors" in capsys.readouterr().err and not out.exists()
