"""The baselines' shapes at reference scale (meta device: nothing is allocated) and their scaling."""

from __future__ import annotations

import pytest
import torch

from t2mem.baselines.framesamp import FrameBank, FrameSampModul
from t2mem.baselines.memer import QwenVL
from t2mem.baselines.scaling import qwen_image_size, scaled_baselines
from t2mem.config import get_config

META = torch.device("meta")


def test_framesamp_modul_reference_shapes():
    cfg = get_config("reference")
    mcfg, _ = scaled_baselines(cfg)
    assert (mcfg.frames, mcfg.tokens_per_frame, mcfg.memory_tokens) == (32, 16, 512)
    assert (mcfg.heads, mcfg.kv_heads, mcfg.head_dim, mcfg.width) == (4, 1, 256, 1024)
    modul = FrameSampModul(mcfg, device=META)
    assert len(modul.layers) == cfg.expert.depth == 18
    layer = modul.layers[0]
    assert layer.q.weight.shape == (4 * 256, 1024)  # queries from the action tokens
    assert (
        layer.k.weight.shape == layer.v.weight.shape == (1 * 256, 2048)
    )  # one KV head over VLM-width tokens
    assert layer.o.weight.shape == (1024, 4 * 256)
    assert layer.modulation.weight.shape == (2 * 1024, 1024)  # scale and shift of the pre-FFN norm

    # A frame: the first camera's 16 x 16 image tokens pooled to 16; the memory: 32 frames of them.
    frame = modul.frame_tokens(torch.empty(1, cfg.vision.tokens_per_image, 2048, device=META))
    assert frame.shape == (1, 16, 2048)
    bank = FrameBank(mcfg.frames)
    for _ in range(100):
        bank.add(frame)
    memory = bank.sample()
    assert memory.shape == (1, 512, 2048)
    k, v = layer.memory_kv(memory)
    assert k.shape == v.shape == (1, 1, 512, 256)
    scale, shift = layer(torch.empty(1, 64, 1024, device=META), k, v, modul.memory_mask(memory, 64))
    assert scale.shape == shift.shape == (1, 64, 1024)


def test_memer_reference_shapes():
    cfg = get_config("reference")
    _, ecfg = scaled_baselines(cfg)
    d, vis = ecfg.decoder, ecfg.vision
    assert (d.depth, d.width, d.num_heads, d.num_kv_heads, d.head_dim, d.mlp_dim) == (
        36,
        2560,
        32,
        8,
        128,
        9728,
    )
    assert (ecfg.recent_images, ecfg.keyframes, ecfg.images, ecfg.new_tokens) == (8, 8, 16, 64)
    assert (vis.image_size, vis.patch_size, vis.tokens_per_image) == (224, 16, 49)
    assert ecfg.prompt_len == 16 * 49 + cfg.max_prompt_tokens
    assert ecfg.max_len == ecfg.prompt_len + 63
    memer = QwenVL(ecfg, device=META)
    assert len(memer.layers) == 36
    layer = memer.layers[0]
    assert layer.attn.q.weight.shape == (32 * 128, 2560)
    assert layer.attn.k.weight.shape == layer.attn.v.weight.shape == (8 * 128, 2560)
    assert layer.attn.o.weight.shape == (2560, 32 * 128)
    assert layer.mlp.gate_up.weight.shape == (2 * 9728, 2560)
    assert layer.mlp.down.weight.shape == (2560, 9728)
    assert layer.lora.q.down.weight.shape == (16, 2560)
    # Qwen3-4B's text decoder (tied embeddings): 4,022,468,096 parameters.
    text = sum(
        p.numel() for n, p in memer.named_parameters() if not n.startswith("vision.") and ".lora." not in n
    )
    assert text == 4_022_468_096
    vision = sum(p.numel() for p in memer.vision.parameters())
    # Qwen3-VL-4B's ~0.41B vision encoder less DeepStack's three extra mergers (3 x 27.3M)
    assert 0.32e9 < vision < 0.34e9
    images = torch.empty(1, 16, 224, 224, 3, dtype=torch.uint8, device=META)
    assert memer.vision(images.flatten(0, 1)).shape == (16, 49, 2560)


@pytest.mark.parametrize("scale", ["small", "tiny"])
def test_baselines_scale_with_the_policy(scale):
    cfg, ref = get_config(scale), get_config("reference")
    mcfg, ecfg = scaled_baselines(cfg)
    assert mcfg.width == cfg.expert.width and mcfg.memory_width == cfg.vlm.width
    assert mcfg.heads * mcfg.head_dim == cfg.expert.width and mcfg.memory_tokens == 512
    assert mcfg.depth == cfg.expert.depth
    d = ecfg.decoder
    assert d.width / 2560 == pytest.approx(cfg.vlm.width / ref.vlm.width)
    assert d.mlp_dim / 9728 == pytest.approx(cfg.vlm.mlp_dim / ref.vlm.mlp_dim, rel=0.01)
    assert d.depth == round(36 * cfg.vlm.depth / ref.vlm.depth)
    assert d.head_dim == round(128 * cfg.vlm.head_dim / ref.vlm.head_dim)
    assert d.num_heads % d.num_kv_heads == 0
    assert ecfg.vision.width % ecfg.vision.num_heads == 0
    assert ecfg.images == 16 and ecfg.new_tokens == 64


def test_qwen_image_size_rounds_to_the_merge_factor():
    assert [qwen_image_size(s, 32) for s in (224, 112, 64, 10, 47, 48)] == [224, 128, 64, 32, 32, 64]
