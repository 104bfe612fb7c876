"""Make the pi0.5 golden figures with openpi's own PyTorch pi0.5 (``PI0Pytorch(pi05=True)``).

Run once, by hand, in a separate environment; never part of the test run (CI has no network
and the project copies no openpi code). It writes ``t2mem/testdata/pi05_golden/``:

    openpi/model.safetensors     a tiny random pi0.5 in openpi's PyTorch layout, written with
                                 ``safetensors.torch.save_model`` as openpi's converter does, in
                                 bfloat16 (its default precision; the values are bfloat16 numbers
                                 and the reference computes with them in float32)
    openpi/config.json           the converter's config.json (action_dim, action_horizon, precision)
    openpi/assets/robot/norm_stats.json   quantile stats in openpi's format
    openpi/tokenizer.model       a small SentencePiece model with Gemma's special ids
    golden.safetensors           per case: the raw inputs (uint8 images, image masks, state),
                                 openpi's token ids and mask, the noise, openpi's prefix K/V of
                                 every layer, the velocity at the first Euler step (tau = 1),
                                 the normalized actions after the 10 steps, and the actions in
                                 robot units
    golden.json                  prompts, sizes, versions, how it was made

Cases: "state" (openpi's discrete state input: "Task: ..., State: ...;\\nAction: ", pi05_droid
and the base model) and "plain" (pi05_libero's prompt), each a batch of two observations with
prompts of different lengths and, in the second row, the third camera sent as a zero image with
its image mask False (LIBERO and DROID's padding camera).

Setting up the reference environment (Python 3.11, CPU), under ~/.cache, never a project
dependency::

    python3.11 -m venv ~/.cache/openpi-ref
    ~/.cache/openpi-ref/bin/pip install torch==2.13.0 "transformers==4.53.2" safetensors \\
        sentencepiece "numpy<2.3" "jax[cpu]==0.5.3" "flax==0.10.2" jaxtyping beartype einops \\
        numpydantic pydantic fsspec
    # openpi's source (Physical-Intelligence/openpi, commit 15a9616) unpacked at SRC, then its
    # transformers patch copied over the installed transformers, as openpi's README says:
    cp -r SRC/src/openpi/models_pytorch/transformers_replace/* \\
        ~/.cache/openpi-ref/lib/python3.11/site-packages/transformers/
    PYTHONPATH=SRC/src:SRC/packages/openpi-client/src:. \\
        ~/.cache/openpi-ref/bin/python t2mem/testdata/make_pi05_golden.py

openpi's model is built at scaled-down sizes: its ``gemma.get_config`` is replaced by one that
returns the tiny Gemma sizes below, and transformers' PaliGemma / Gemma constructors are given
the tiny SigLIP sizes and vocabulary (openpi hard-codes So400m and 257,152); its preprocessing
is told the images' size (it resizes to 224 otherwise). Nothing else of openpi is changed. The
prompt tokens come from openpi's ``PaligemmaTokenizer.tokenize`` (its model file swapped for the
small one), the normalization from openpi's ``Normalize`` transform (quantile, as pi0.5), and
the noise is standard normal from a fixed generator. Only the random values of the inputs and
the SentencePiece training come from this project (``t2mem.openpi_layout``).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import torch

OUT = Path(__file__).resolve().parent / "pi05_golden"
CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
SIZES = dict(  # the tiny pi0.5 (every other size as openpi's pi0.5)
    image_size=32,
    patch_size=8,
    vision_width=32,
    vision_depth=2,
    vision_mlp=64,
    vision_heads=4,
    vlm=dict(width=48, depth=2, mlp_dim=96, num_heads=4, num_kv_heads=1, head_dim=16),
    expert=dict(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16),
    vocab_size=256,
    action_dim=8,  # openpi's padded action dim
    robot_action_dim=6,
    robot_state_dim=7,
    action_horizon=10,
    max_token_len=48,
    num_steps=10,
)
PROMPTS = ("pick up the red cube and place it in the bowl", "open the drawer")


def tiny_gemma(variant: str):
    """openpi's gemma.get_config, at the tiny sizes ("gemma_2b" -> the VLM, "gemma_300m" -> the expert)."""
    sizes = SIZES["vlm"] if variant == "gemma_2b" else SIZES["expert"]
    return types.SimpleNamespace(**sizes, lora_configs={})


def patch_openpi_sizes() -> None:
    """Scale openpi's model construction down (see the module docstring)."""
    from openpi.models_pytorch import gemma_pytorch

    full_paligemma = gemma_pytorch.PaliGemmaForConditionalGeneration
    full_gemma = gemma_pytorch.GemmaForCausalLM

    def paligemma(config):
        v = config.vision_config
        v.hidden_size, v.intermediate_size = SIZES["vision_width"], SIZES["vision_mlp"]
        v.num_hidden_layers, v.num_attention_heads = SIZES["vision_depth"], SIZES["vision_heads"]
        v.image_size, v.patch_size = SIZES["image_size"], SIZES["patch_size"]
        v.projection_dim = SIZES["vlm"]["width"]
        config.projection_dim = SIZES["vlm"]["width"]
        config.text_config.vocab_size = SIZES["vocab_size"]
        config._vocab_size = SIZES["vocab_size"]
        config.image_token_index = SIZES["vocab_size"] - 1
        return full_paligemma(config=config)

    def gemma(config):
        config.vocab_size = SIZES["vocab_size"]
        return full_gemma(config=config)

    gemma_pytorch.PaliGemmaForConditionalGeneration = paligemma
    gemma_pytorch.GemmaForCausalLM = gemma


def build_model():
    from openpi.models_pytorch import pi0_pytorch, preprocessing_pytorch

    pi0_pytorch._gemma.get_config = tiny_gemma
    patch_openpi_sizes()
    size = (SIZES["image_size"], SIZES["image_size"])
    full_pre = preprocessing_pytorch.preprocess_observation_pytorch

    def preprocess(observation, *, train=False):
        return full_pre(observation, train=train, image_resolution=size)

    pi0_pytorch._preprocessing.preprocess_observation_pytorch = preprocess
    config = types.SimpleNamespace(
        pi05=True,
        paligemma_variant="gemma_2b",
        action_expert_variant="gemma_300m",
        dtype="float32",
        action_dim=SIZES["action_dim"],
        action_horizon=SIZES["action_horizon"],
        pytorch_compile_mode=None,
    )
    model = pi0_pytorch.PI0Pytorch(config).eval()
    randomize(model)
    return model, pi0_pytorch


def randomize(model: torch.nn.Module, seed: int = 0) -> None:
    """Random values every tensor matters for: matrices N(0, 1/fan_in), biases N(0, 0.1^2),
    LayerNorm weights 1 + N(0, 0.1^2), Gemma norm weights (used as 1 + w) N(0, 0.1^2); each
    rounded to the nearest bfloat16 (held in float32)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            if p.dim() > 1:
                p.copy_(torch.randn(p.shape, generator=g) / math.sqrt(math.prod(p.shape[1:])))
            elif "layer_norm" in name or "post_layernorm" in name:
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
            p.copy_(p.to(torch.bfloat16).to(torch.float32))


def norm_stats() -> dict:
    rng = np.random.default_rng(7)
    d, a = SIZES["robot_state_dim"], SIZES["robot_action_dim"]
    q01s, q01a = rng.uniform(-2, -0.5, d), rng.uniform(-1.5, -0.2, a)
    q99s, q99a = q01s + rng.uniform(1, 3, d), q01a + rng.uniform(0.5, 2, a)
    return {
        "state": {"mean": list((q01s + q99s) / 2), "std": [1.0] * d, "q01": list(q01s), "q99": list(q99s)},
        "actions": {"mean": list((q01a + q99a) / 2), "std": [1.0] * a, "q01": list(q01a), "q99": list(q99a)},
    }


def stand_in_modules(names: tuple[str, ...]) -> None:
    """Empty modules for imports of openpi's tokenizer module that only its FAST tokenizer and
    its downloads use (chex, orbax, the FSQ tokenizer), where they are not installed."""
    import importlib

    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            sys.modules[name] = types.ModuleType(name)


def openpi_tokenizer(model_proto: bytes, max_len: int):
    """openpi's PaligemmaTokenizer with the small SentencePiece model (its __init__ downloads
    PaliGemma's; the tokenize method is openpi's, unchanged)."""
    import sentencepiece

    stand_in_modules(
        ("orbax", "orbax.checkpoint", "openpi.models.utils.fsq_tokenizer", "openpi.shared.download")
    )

    from openpi.models.tokenizer import PaligemmaTokenizer

    tok = object.__new__(PaligemmaTokenizer)
    tok._max_len = max_len
    tok._tokenizer = sentencepiece.SentencePieceProcessor(model_proto=model_proto)
    return tok


def openpi_normalize(stats: dict, state: np.ndarray) -> np.ndarray:
    """openpi's Normalize transform (quantile) on the state."""
    from openpi import transforms
    from openpi.shared.normalize import NormStats

    ns = {k: NormStats(**{q: np.asarray(v) for q, v in s.items()}) for k, s in stats.items()}
    return transforms.Normalize({"state": ns["state"]}, use_quantiles=True)({"state": state})["state"]


def inputs(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    b, s = len(PROMPTS), SIZES["image_size"]
    images = rng.integers(0, 256, (b, len(CAMERAS), s, s, 3), dtype=np.uint8)
    mask = np.ones((b, len(CAMERAS)), dtype=bool)
    images[1, 2] = 0  # the padding camera: a zero image, its mask False
    mask[1, 2] = False
    state = rng.uniform(-2.5, 2.5, (b, SIZES["robot_state_dim"])).astype(np.float32)
    return {"images": images, "image_mask": mask, "state": state}


def observation(raw: dict, tokens: np.ndarray, token_mask: np.ndarray, state: np.ndarray):
    """openpi's Observation as its from_dict makes it from uint8 torch images ([B,3,S,S] in [-1, 1])."""
    images = {
        c: torch.from_numpy(raw["images"][:, i]).to(torch.float32).permute(0, 3, 1, 2) / 255.0 * 2.0 - 1.0
        for i, c in enumerate(CAMERAS)
    }
    masks = {c: torch.from_numpy(raw["image_mask"][:, i].copy()) for i, c in enumerate(CAMERAS)}
    return types.SimpleNamespace(
        images=images,
        image_masks=masks,
        state=torch.from_numpy(state),
        tokenized_prompt=torch.from_numpy(tokens),
        tokenized_prompt_mask=torch.from_numpy(token_mask),
        token_ar_mask=None,
        token_loss_mask=None,
    )


@torch.no_grad()
def run_case(model, pi0_pytorch, obs, noise: torch.Tensor) -> dict[str, torch.Tensor]:
    """openpi's prefix K/V (sample_actions' prefix pass), its velocity at tau = 1 (denoise_step)
    and its actions (sample_actions)."""
    images, img_masks, lang, lang_masks, state = model._preprocess_observation(obs, train=False)
    embs, pad, att = model.embed_prefix(images, img_masks, lang, lang_masks)
    att_4d = model._prepare_attention_masks_4d(pi0_pytorch.make_att_2d_masks(pad, att))
    model.paligemma_with_expert.paligemma.language_model.config._attn_implementation = "eager"
    _, cache = model.paligemma_with_expert.forward(
        attention_mask=att_4d,
        position_ids=torch.cumsum(pad, dim=1) - 1,
        past_key_values=None,
        inputs_embeds=[embs, None],
        use_cache=True,
    )
    out: dict[str, torch.Tensor] = {"prefix_valid": pad.clone()}
    for layer in range(SIZES["vlm"]["depth"]):
        out[f"prefix_k.{layer}"] = cache.key_cache[layer].clone()  # [B,K,P,D]
        out[f"prefix_v.{layer}"] = cache.value_cache[layer].clone()
    tau = torch.ones(noise.shape[0], dtype=torch.float32)
    out["velocity_tau1"] = model.denoise_step(state, pad, cache, noise.clone(), tau).clone()
    out["actions_normalized"] = model.sample_actions(
        "cpu", obs, noise=noise.clone(), num_steps=SIZES["num_steps"]
    )
    return out


def main() -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from safetensors.torch import save_file, save_model

    from t2mem.openpi_layout import tiny_sentencepiece

    torch.manual_seed(0)
    model, pi0_pytorch = build_model()
    root = OUT / "openpi"
    (root / "assets" / "robot").mkdir(parents=True, exist_ok=True)
    (root / "config.json").write_text(
        json.dumps(
            {
                "action_dim": SIZES["action_dim"],
                "action_horizon": SIZES["action_horizon"],
                "precision": "bfloat16",
            },
            indent=2,
        )
        + "\n"
    )
    stats = norm_stats()
    (root / "assets" / "robot" / "norm_stats.json").write_text(
        json.dumps({"norm_stats": stats}, indent=1) + "\n"
    )
    spm = tiny_sentencepiece(SIZES["vocab_size"], normalization="identity")
    (root / "tokenizer.model").write_bytes(spm)
    tokenizer = openpi_tokenizer(spm, SIZES["max_token_len"])
    tensors: dict[str, torch.Tensor] = {}
    for case, seed in (("state", 1), ("plain", 2)):
        raw = inputs(seed)
        normed = np.stack([openpi_normalize(stats, s.astype(np.float64)) for s in raw["state"]])
        toks = [tokenizer.tokenize(p, normed[i] if case == "state" else None) for i, p in enumerate(PROMPTS)]
        tokens = np.stack([t for t, _ in toks]).astype(np.int64)
        token_mask = np.stack([m for _, m in toks]).astype(bool)
        padded = np.zeros((len(PROMPTS), SIZES["action_dim"]), dtype=np.float32)
        padded[:, : normed.shape[1]] = normed
        noise = torch.randn(
            len(PROMPTS),
            SIZES["action_horizon"],
            SIZES["action_dim"],
            generator=torch.Generator().manual_seed(seed),
        )
        got = run_case(model, pi0_pytorch, observation(raw, tokens, token_mask, padded), noise)
        q01, q99 = (np.asarray(stats["actions"][k]) for k in ("q01", "q99"))
        a = got["actions_normalized"].numpy()[..., : SIZES["robot_action_dim"]].astype(np.float64)
        robot = (a + 1.0) / 2.0 * (q99 - q01 + 1e-6) + q01  # openpi's Unnormalize (quantile)
        fields = {
            "images": torch.from_numpy(raw["images"]),
            "image_mask": torch.from_numpy(raw["image_mask"]),
            "state": torch.from_numpy(raw["state"]),
            "tokens": torch.from_numpy(tokens),
            "token_mask": torch.from_numpy(token_mask),
            "noise": noise,
            "actions": torch.from_numpy(robot.astype(np.float32)),
            **got,
        }
        tensors.update({f"{case}.{k}": v.contiguous() for k, v in fields.items()})
    save_file(tensors, str(OUT / "golden.safetensors"))
    save_model(model.to(torch.bfloat16), str(root / "model.safetensors"))  # as the converter's bfloat16
    src = Path(pi0_pytorch.__file__).resolve().parents[3]
    try:
        commit = subprocess.run(
            ["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "15a9616 (Physical-Intelligence/openpi HEAD when made)"
    import transformers

    meta = {
        "made_by": "t2mem/testdata/make_pi05_golden.py with openpi's PI0Pytorch(pi05=True)",
        "openpi_commit": commit,
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "python": sys.version.split()[0],
        "cameras": list(CAMERAS),
        "prompts": list(PROMPTS),
        "cases": {"state": {"discrete_state_input": True}, "plain": {"discrete_state_input": False}},
        "sizes": SIZES,
    }
    (OUT / "golden.json").write_text(json.dumps(meta, indent=1) + "\n")
    total = sum(p.stat().st_size for p in OUT.rglob("*") if p.is_file())
    print(f"wrote {OUT} ({total / 1024:.0f} KiB)")
    for case in ("state", "plain"):
        print(
            case,
            "tokens",
            tensors[f"{case}.token_mask"].sum(-1).tolist(),
            "actions[0,0]",
            tensors[f"{case}.actions"][0, 0],
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
