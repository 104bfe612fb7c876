"""openpi's PyTorch pi0.5 checkpoint layout, generated from its module structure (for tests).

``PI0Pytorch(pi05=True)`` holds ``paligemma_with_expert`` = {``paligemma``: transformers'
``PaliGemmaForConditionalGeneration`` (``model.vision_tower.vision_model`` SigLIP,
``model.multi_modal_projector.linear``, ``model.language_model`` Gemma, ``lm_head`` tied to the
token embedding), ``gemma_expert``: a ``GemmaForCausalLM`` without token embedding whose
RMSNorms are adaptive (``dense``: cond -> 3 x width, biased)} and the top-level projections
``action_in_proj``, ``action_out_proj``, ``time_mlp_in``, ``time_mlp_out``. openpi saves it with
``safetensors.torch.save_model``, which keeps one name of a tied pair (the first in sorted
order: ``lm_head.weight``, dropping ``embed_tokens.weight``).

``openpi_shapes(cfg)`` lists every tensor name and shape of that file for a T2Mem config's
sizes (``tied="lm_head"`` as save_model writes it, ``"embed_tokens"`` or ``"both"``);
``write_openpi_checkpoint`` writes such a file with random values (scaled-down shapes only),
with optional ``assets/<id>/norm_stats.json`` in openpi's format.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from safetensors.torch import save_file

from t2mem.config import PolicyConfig

P = "paligemma_with_expert."


def _vision(cfg: PolicyConfig) -> dict[str, tuple[int, ...]]:
    v = cfg.vision
    w = v.width
    base = P + "paligemma.model.vision_tower.vision_model."
    out = {
        base + "embeddings.patch_embedding.weight": (w, 3, v.patch_size, v.patch_size),
        base + "embeddings.patch_embedding.bias": (w,),
        base + "embeddings.position_embedding.weight": (v.tokens_per_image, w),
    }
    for i in range(v.depth):
        layer = f"{base}encoder.layers.{i}."
        for norm in ("layer_norm1", "layer_norm2"):
            out[layer + norm + ".weight"] = (w,)
            out[layer + norm + ".bias"] = (w,)
        for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
            out[f"{layer}self_attn.{proj}.weight"] = (w, w)
            out[f"{layer}self_attn.{proj}.bias"] = (w,)
        out[layer + "mlp.fc1.weight"] = (v.mlp_dim, w)
        out[layer + "mlp.fc1.bias"] = (v.mlp_dim,)
        out[layer + "mlp.fc2.weight"] = (w, v.mlp_dim)
        out[layer + "mlp.fc2.bias"] = (w,)
    out[base + "post_layernorm.weight"] = (w,)
    out[base + "post_layernorm.bias"] = (w,)
    proj = P + "paligemma.model.multi_modal_projector.linear."
    out[proj + "weight"] = (cfg.vlm.width, w)
    out[proj + "bias"] = (cfg.vlm.width,)
    return out


def _gemma(base: str, width: int, mlp: int, heads: int, kv: int, head_dim: int, depth: int, adaptive: bool):
    out: dict[str, tuple[int, ...]] = {}
    for i in range(depth):
        layer = f"{base}layers.{i}."
        out[layer + "self_attn.q_proj.weight"] = (heads * head_dim, width)
        out[layer + "self_attn.k_proj.weight"] = (kv * head_dim, width)
        out[layer + "self_attn.v_proj.weight"] = (kv * head_dim, width)
        out[layer + "self_attn.o_proj.weight"] = (width, heads * head_dim)
        out[layer + "mlp.gate_proj.weight"] = (mlp, width)
        out[layer + "mlp.up_proj.weight"] = (mlp, width)
        out[layer + "mlp.down_proj.weight"] = (width, mlp)
        for norm in ("input_layernorm", "post_attention_layernorm"):
            if adaptive:
                out[f"{layer}{norm}.dense.weight"] = (3 * width, width)
                out[f"{layer}{norm}.dense.bias"] = (3 * width,)
            else:
                out[f"{layer}{norm}.weight"] = (width,)
    if adaptive:
        out[base + "norm.dense.weight"] = (3 * width, width)
        out[base + "norm.dense.bias"] = (3 * width,)
    else:
        out[base + "norm.weight"] = (width,)
    return out


def openpi_shapes(cfg: PolicyConfig, *, tied: str = "lm_head") -> dict[str, tuple[int, ...]]:
    """Every tensor of openpi's pi0.5 ``model.safetensors`` at ``cfg``'s sizes: name -> shape."""
    v, e = cfg.vlm, cfg.expert
    out = _vision(cfg)
    lm = P + "paligemma.model.language_model."
    if tied in ("embed_tokens", "both"):
        out[lm + "embed_tokens.weight"] = (cfg.vocab_size, v.width)
    if tied in ("lm_head", "both"):
        out[P + "paligemma.lm_head.weight"] = (cfg.vocab_size, v.width)
    out.update(_gemma(lm, v.width, v.mlp_dim, v.num_heads, v.num_kv_heads, v.head_dim, v.depth, False))
    out.update(
        _gemma(
            P + "gemma_expert.model.",
            e.width,
            e.mlp_dim,
            e.num_heads,
            e.num_kv_heads,
            e.head_dim,
            e.depth,
            True,
        )
    )
    out[P + "gemma_expert.lm_head.weight"] = (cfg.vocab_size, e.width)
    a = cfg.action_pad_dim
    for name, (o, i) in {
        "action_in_proj": (e.width, a),
        "action_out_proj": (a, e.width),
        "time_mlp_in": (e.width, e.width),
        "time_mlp_out": (e.width, e.width),
    }.items():
        out[name + ".weight"] = (o, i)
        out[name + ".bias"] = (o,)
    return out


def random_tensors(shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    """Random FP32 values of plausible scale: matrices N(0, 1/fan_in), vectors N(0, 0.1^2)
    (norm weights, biases), so every tensor matters to the outputs."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name, shape in sorted(shapes.items()):
        std = 1.0 / math.sqrt(math.prod(shape[1:])) if len(shape) > 1 else 0.1
        out[name] = torch.randn(shape, generator=g) * std
    return out


_VARIANTS = {  # openpi's Gemma variants: (width, depth, mlp_dim, num_heads, num_kv_heads, head_dim)
    (2048, 18, 16_384, 8, 1, 256): "gemma_2b",
    (1024, 18, 4096, 8, 1, 256): "gemma_300m",
    (64, 4, 128, 8, 1, 16): "dummy",
}


def openpi_config_doc(cfg: PolicyConfig, dtype: torch.dtype = torch.float32) -> dict:
    """``config.json`` as openpi's converter writes it for a model of ``cfg``'s sizes: the action
    dim and horizon, the precision, and the Gemma variant names where the sizes are a variant's
    (scaled-down sizes have none, and the field is left out)."""
    doc: dict = {"action_dim": cfg.action_pad_dim, "action_horizon": cfg.horizon}
    for name, t in (("paligemma_variant", cfg.vlm), ("action_expert_variant", cfg.expert)):
        variant = _VARIANTS.get((t.width, t.depth, t.mlp_dim, t.num_heads, t.num_kv_heads, t.head_dim))
        if variant is not None:
            doc[name] = variant
    doc["precision"] = "float32" if dtype == torch.float32 else "bfloat16"
    return doc


def write_openpi_checkpoint(
    directory: str | Path,
    cfg: PolicyConfig,
    *,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    tied: str = "lm_head",
    norm_stats: dict | None = None,
    asset_id: str = "robot",
    tokenizer_model: bytes | None = None,
    config_extra: dict | None = None,
) -> dict[str, torch.Tensor]:
    """Write ``model.safetensors`` (random, openpi layout), ``config.json`` as openpi's converter
    writes it (``openpi_config_doc``, plus ``config_extra``'s fields), and optionally
    ``assets/<asset_id>/norm_stats.json`` (``{"norm_stats": ...}``) and ``tokenizer.model``.
    Returns the tensors written."""
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    tensors = {
        n: t.to(dtype).contiguous() for n, t in random_tensors(openpi_shapes(cfg, tied=tied), seed).items()
    }
    save_file(tensors, str(root / "model.safetensors"))
    doc = {**openpi_config_doc(cfg, dtype), **(config_extra or {})}
    (root / "config.json").write_text(json.dumps(doc, indent=2))
    if norm_stats is not None:
        d = root / "assets" / asset_id
        d.mkdir(parents=True, exist_ok=True)
        (d / "norm_stats.json").write_text(json.dumps({"norm_stats": norm_stats}))
    if tokenizer_model is not None:
        (root / "tokenizer.model").write_bytes(tokenizer_model)
    return tensors


_CORPUS = (
    "pick up the red cube and place it in the bowl",
    "open the top drawer of the cabinet",
    "put the green block under the cup that hides it",
    "move the peg into the hole, then lift the lid",
    "stack the blue cube on top of the yellow one",
    "route the stick around the post and push the button",
    "Task: fold the towel; State: 12 200 31;\nAction: ",
)


def tiny_sentencepiece(vocab_size: int = 200, normalization: str = "nmt_nfkc") -> bytes:
    """A small SentencePiece model trained here from a few robot prompts (seconds, no download),
    with Gemma's special ids: pad 0, eos 1, bos 2, unk 3. ``normalization`` "identity" leaves out
    the Unicode normalization table (about 240 KB of the file). Returns the serialized model."""
    import io

    import sentencepiece

    buf = io.BytesIO()
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(_CORPUS * 20),
        model_writer=buf,
        vocab_size=vocab_size,
        model_type="bpe",
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        hard_vocab_limit=False,
        character_coverage=1.0,
        normalization_rule_name=normalization,
        minloglevel=2,
    )
    return buf.getvalue()
