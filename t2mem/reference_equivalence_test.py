"""T2Mem's vision tower and VLM prefix equal transformers' PaliGemma (SigLIP + Gemma), FP32.

A tiny random ``PaliGemmaForConditionalGeneration`` is exported in openpi's checkpoint layout
(its state dict under ``paligemma_with_expert.paligemma.``, plus a random action expert and
projections), imported with ``t2mem.openpi_import``, and the two are run on the same images and
prompts: the image tokens, the prompt token ids (openpi's PaliGemma tokenizer format on a
SentencePiece model trained here), the VLM's hidden states after every layer and its per-layer
keys and values (what T2Mem's prefix cache serves) must agree to 1e-5.

transformers is a test-only dependency (the ``dev`` extra). transformers 5 names SigLIP's
modules without the ``vision_model.`` level that openpi's pinned 4.53 has; the export inserts it.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import sentencepiece
import torch
from safetensors.torch import save_file
from transformers import GemmaConfig, PaliGemmaConfig, SiglipVisionConfig
from transformers.models.paligemma.modeling_paligemma import PaliGemmaForConditionalGeneration

from t2mem.blocks import fold_mask, mq_attention
from t2mem.config import MemoryConfig, PolicyConfig, TransformerConfig, VisionConfig
from t2mem.openpi_import import import_openpi
from t2mem.openpi_layout import P, openpi_config_doc, openpi_shapes, random_tensors, tiny_sentencepiece
from t2mem.testing import torch_threads

TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def spm() -> bytes:
    return tiny_sentencepiece(200)


def t2mem_config() -> PolicyConfig:
    return PolicyConfig(
        name="paligemma-tiny",
        vision=VisionConfig(image_size=32, patch_size=8, width=32, depth=2, mlp_dim=64, num_heads=4),
        vlm=TransformerConfig(width=48, depth=3, mlp_dim=96, num_heads=4, num_kv_heads=1, head_dim=12),
        expert=TransformerConfig(width=24, depth=3, mlp_dim=48, num_heads=4, num_kv_heads=1, head_dim=12),
        memory=MemoryConfig(num_tokens=4, heads=2, head_dim=12, hidden=16, adapter_rank=2),
        cameras=("base_0_rgb", "left_wrist_0_rgb"),
        vocab_size=200,
        max_prompt_tokens=12,
        proprio_dim=5,
        action_dim=5,
        horizon=8,
        num_steps=2,
    )


def hf_paligemma(cfg: PolicyConfig, seed: int = 0) -> PaliGemmaForConditionalGeneration:
    """A random transformers PaliGemma of ``cfg``'s vision and VLM sizes (eager attention, FP32)."""
    v, t = cfg.vision, cfg.vlm
    vc = SiglipVisionConfig(
        hidden_size=v.width,
        intermediate_size=v.mlp_dim,
        num_hidden_layers=v.depth,
        num_attention_heads=v.num_heads,
        image_size=v.image_size,
        patch_size=v.patch_size,
        vision_use_head=False,
        layer_norm_eps=1e-6,
    )
    tc = GemmaConfig(
        hidden_size=t.width,
        intermediate_size=t.mlp_dim,
        num_hidden_layers=t.depth,
        num_attention_heads=t.num_heads,
        num_key_value_heads=t.num_kv_heads,
        head_dim=t.head_dim,
        vocab_size=cfg.vocab_size,
        rms_norm_eps=cfg.norm_eps,
    )
    pc = PaliGemmaConfig(
        vision_config=vc.to_dict(), text_config=tc.to_dict(), projection_dim=t.width, image_token_index=3
    )
    pc._attn_implementation = "eager"
    torch.manual_seed(seed)
    model = PaliGemmaForConditionalGeneration(pc).eval()
    with torch.no_grad():  # Gemma norm weights start at 0 (scale 1): make them matter
        for n, p in model.named_parameters():
            if n.endswith("layernorm.weight") or n.endswith("norm.weight"):
                p.normal_(0.0, 0.3)
    return model


def export_openpi(model: PaliGemmaForConditionalGeneration, cfg: PolicyConfig, directory, spm: bytes) -> None:
    """``model`` in openpi's layout (transformers 4.53 names), a random expert and projections."""
    tensors = {}
    for name, t in model.state_dict().items():
        name = name.replace("model.vision_tower.", "model.vision_tower.vision_model.", 1)
        tensors[P + "paligemma." + name] = t.detach().clone().contiguous()
    rest = {n: s for n, s in openpi_shapes(cfg).items() if not n.startswith(P + "paligemma.")}
    tensors.update(random_tensors(rest, seed=1))
    save_file(tensors, str(directory / "model.safetensors"))
    (directory / "tokenizer.model").write_bytes(spm)
    doc = {**openpi_config_doc(cfg), "max_token_len": cfg.max_prompt_tokens, "discrete_state_input": False}
    (directory / "config.json").write_text(json.dumps(doc))


@pytest.fixture(scope="module")
def pair(tmp_path_factory, spm):
    cfg = t2mem_config()
    hf = hf_paligemma(cfg)
    d = tmp_path_factory.mktemp("openpi")
    export_openpi(hf, cfg, d, spm)
    return hf, import_openpi(d, cfg).policy


def images(n: int, size: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def test_vision_tower_equals_siglip_and_projector(pair):
    hf, policy = pair
    img = torch.from_numpy(images(3, policy.cfg.vision.image_size))  # [N,S,S,3] uint8
    pixels = img.permute(0, 3, 1, 2).float() / 127.5 - 1.0  # openpi's [-1, 1] input
    with torch.no_grad():
        want = hf.model.multi_modal_projector(hf.model.vision_tower(pixel_values=pixels).last_hidden_state)
        got = policy.vision(img)
    assert got.shape == want.shape == (3, policy.cfg.vision.tokens_per_image, policy.cfg.vlm.width)
    torch.testing.assert_close(got, want, **TOL)


def test_prompt_tokens_follow_openpi(pair, spm):
    """openpi's PaligemmaTokenizer (pi0 format): encode(cleaned, add_bos) + encode("\\n")."""
    _, policy = pair
    sp = sentencepiece.SentencePieceProcessor(model_proto=spm)
    for prompt in ("pick up the red cube", "  open_the drawer\nnow ", "stack the blue cube on top"):
        cleaned = prompt.strip().replace("_", " ").replace("\n", " ")
        assert policy.tokenizer.encode(prompt) == sp.encode(cleaned, add_bos=True) + sp.encode("\n")
    obs = policy.prepare(
        {
            "images": {c: images(1, 32)[0] for c in policy.cfg.cameras},
            "state": np.zeros(5),
            "prompt": "pick up",
        }
    )
    ids = sp.encode("pick up", add_bos=True) + sp.encode("\n")
    assert obs.tokens[0, : len(ids)].tolist() == ids and int(obs.token_mask[0].sum()) == len(ids)
    assert obs.tokens[0, 0].item() == sp.bos_id() == 2


def hf_prefix(hf, policy, obs):
    """transformers' Gemma on T2Mem's prefix embedding: bidirectional over valid tokens, the
    same positions. Returns (hidden states after each layer, per-layer keys, values)."""
    b, c = obs.image_mask.shape
    n = policy.cfg.vision.tokens_per_image
    pixels = obs.images.flatten(0, 1).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    img = hf.model.multi_modal_projector(hf.model.vision_tower(pixel_values=pixels).last_hidden_state)
    img = img.reshape(b, c * n, -1)
    lm = hf.model.language_model
    width = policy.cfg.vlm.width
    # transformers 5's Gemma embedding scales by sqrt(width) itself (openpi scales the text
    # embedding in embed_prefix); image tokens enter unscaled in both.
    text = lm.embed_tokens(obs.tokens)  # [B,T,W]
    torch.testing.assert_close(text, lm.embed_tokens.weight[obs.tokens] * math.sqrt(width))
    x = torch.cat([img, text], dim=1)  # [B,P,W]
    valid = torch.cat([obs.image_mask.repeat_interleave(n, 1), obs.token_mask], dim=1)  # [B,P]
    p = x.shape[1]
    mask = torch.zeros(b, 1, p, p).masked_fill(~valid[:, None, None, :], torch.finfo(torch.float32).min)
    pos = (valid.cumsum(-1) - 1).clamp_min(0)
    out = lm(
        inputs_embeds=x, attention_mask=mask, position_ids=pos, use_cache=True, output_hidden_states=True
    )
    cache = out.past_key_values
    keys = [cache.layers[l].keys for l in range(policy.cfg.depth)]
    values = [cache.layers[l].values for l in range(policy.cfg.depth)]
    return out.hidden_states, keys, values, valid


def t2mem_hidden(policy, obs):
    """Hidden states after each VLM layer but the last, through T2Mem's blocks (encode_prefix's
    loop, keeping the activations it discards)."""
    from t2mem import masks

    x, valid = policy.embed_prefix(obs)
    cos, sin = policy._rope((valid.cumsum(-1) - 1).clamp_min(0))
    t = masks.types(x.shape[1], masks.PREFIX, x.device)
    mask = fold_mask(masks.block_mask(t, t, valid), policy._groups(), policy.dtype)
    states = [x]
    for layer in list(policy.vlm)[:-1]:
        h, _ = layer.attn_input(x)
        q, k, v = layer.attn.qkv(h, cos, sin)
        x = layer.ffw_residual(layer.attn_residual(x, mq_attention(q, k, v, mask), None))
        states.append(x)
    return states


def test_vlm_prefix_hidden_states_and_cache_equal_gemma(pair):
    hf, policy = pair
    cams = policy.cfg.cameras
    obs_dicts = [
        {
            "images": {c: images(1, 32, seed=i * 7 + j)[0] for j, c in enumerate(cams)},
            "state": np.zeros(5),
            "prompt": prompt,
        }
        for i, prompt in enumerate(["pick up the red cube and place it in the bowl", "open the drawer"])
    ]
    obs = policy.prepare(obs_dicts)
    assert not bool(obs.token_mask.all()), "one prompt is padded"
    with torch.no_grad():
        hidden, keys, values, valid = hf_prefix(hf, policy, obs)
        cache = policy.encode_prefix(obs)
        ours = t2mem_hidden(policy, obs)
    torch.testing.assert_close(cache.valid, valid)
    for l in range(policy.cfg.depth):
        torch.testing.assert_close(cache.k[l], keys[l], **TOL, msg=lambda m, l=l: f"layer {l} keys: {m}")
        torch.testing.assert_close(cache.v[l], values[l], **TOL, msg=lambda m, l=l: f"layer {l} values: {m}")
    # transformers' hidden_states: the (scaled) input, then each layer's output (the last normed)
    for l, h in enumerate(ours):
        torch.testing.assert_close(h, hidden[l], **TOL, msg=lambda m, l=l: f"hidden state {l}: {m}")
