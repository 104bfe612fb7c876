"""Checkpoints: a directory of ``config.json``, ``model.safetensors`` and ``norm_stats.json``.

    config.json        {"format": "t2mem-checkpoint", "version": 2, "weights_dtype": "float32"
                        | "bfloat16", "config": PolicyConfig.to_dict()}
    model.safetensors  every parameter by name; weights in ``weights_dtype``, except the fast-state
                       initialization W0 and the step multipliers rho, which are always FP32
    norm_stats.json    see t2mem.normalize
    tokenizer.model    only for a file-backed tokenizer (config ``tokenizer: "gemma"``): the
                       SentencePiece model the prompts are encoded with

Versions: 1 (no LoRA, built-in tokenizers only) still loads; its config has no ``vlm_lora``
(rank 0). Version 2 adds ``config.vlm_lora`` (LoRA adapters on the VLM, stored as
``vlm.L.attn.q.lora_a`` / ``lora_b`` ... beside the base weights) and ``tokenizer.model``.

No pickle anywhere: JSON and safetensors only. ``load`` validates everything before any weight
is used and raises ``CheckpointError`` naming the file, the field and what was expected: a
missing file, malformed or oversized JSON, an unknown key, a config field of the wrong type or
out of its bounds (``t2mem.checkpoint_check``: the limits, the parameter count), norm stats that
are not finite, a weights header that does not match the config (a tensor missing or unknown, a
shape, a dtype, offsets), a weight that is not finite.

CLI: ``t2mem-init --config tiny --seed 0 --out DIR`` writes a randomly initialized checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from t2mem import checkpoint_check
from t2mem.checkpoint_check import CheckpointError
from t2mem.config import PolicyConfig, get_config, names
from t2mem.normalize import NormStats, NormStatsError
from t2mem.policy import MEMORY_MODES, T2MemPolicy
from t2mem.tokenizer import FILE_TOKENIZERS, TOKENIZER_FILE, TokenizerError, load_tokenizer

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
NORM_FILE = "norm_stats.json"
FORMAT = "t2mem-checkpoint"
VERSION = 2
READABLE_VERSIONS = (1, 2)
WEIGHT_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def _dtype_name(dtype: torch.dtype) -> str:
    for k, v in WEIGHT_DTYPES.items():
        if v == dtype:
            return k
    raise ValueError(f"weights_dtype: expected one of {list(WEIGHT_DTYPES)}, got {dtype}")


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save(
    policy: T2MemPolicy,
    directory: str | Path,
    *,
    weights_dtype: torch.dtype = torch.float32,
    norm_stats: NormStats | None = None,
) -> Path:
    """Write ``policy`` (and its norm stats, or ``norm_stats``) to ``directory``. Returns the path.

    ``weights_dtype`` is float32 or bfloat16; W0 and rho are stored in FP32 regardless.
    Each file is written to a temporary name and renamed into place.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    name = _dtype_name(weights_dtype)
    keep = policy.fp32_names()
    tensors = {
        n: p.detach().to("cpu", torch.float32 if n in keep else weights_dtype).contiguous()
        for n, p in policy.named_parameters()
    }
    meta = {"format": FORMAT, "version": str(VERSION), "config_name": policy.cfg.name, "weights_dtype": name}
    _write_atomic(out / WEIGHTS_FILE, lambda p: save_file(tensors, str(p), metadata=meta))
    os.chmod(out / WEIGHTS_FILE, 0o644)  # readable like the JSON files (a serving user may differ)
    doc = {"format": FORMAT, "version": VERSION, "weights_dtype": name, "config": policy.cfg.to_dict()}
    _write_atomic(out / CONFIG_FILE, lambda p: p.write_text(json.dumps(doc, indent=2) + "\n"))
    stats = (norm_stats or policy.norm_stats).to_dict()
    _write_atomic(out / NORM_FILE, lambda p: p.write_text(json.dumps(stats, indent=2) + "\n"))
    if policy.cfg.tokenizer in FILE_TOKENIZERS:
        proto = getattr(policy.tokenizer, "model_proto", None)
        if proto is None:
            raise ValueError(
                f"tokenizer: config names {policy.cfg.tokenizer!r} but the policy's has no model file"
            )
        _write_atomic(out / TOKENIZER_FILE, lambda p: p.write_bytes(proto))
        os.chmod(out / TOKENIZER_FILE, 0o644)
    return out


def _read_json(path: Path) -> Any:
    return checkpoint_check.read_json(path)


def read_config(directory: str | Path) -> tuple[PolicyConfig, str]:
    """The checkpoint's config and weights dtype name, validated."""
    path = Path(directory) / CONFIG_FILE
    doc = _read_json(path)
    if not isinstance(doc, dict):
        raise CheckpointError(path, "document", "an object", type(doc).__name__)
    if doc.get("format") != FORMAT:
        raise CheckpointError(path, "format", repr(FORMAT), repr(doc.get("format")))
    if doc.get("version") not in READABLE_VERSIONS:
        raise CheckpointError(path, "version", f"one of {list(READABLE_VERSIONS)}", repr(doc.get("version")))
    wd = doc.get("weights_dtype")
    if wd not in WEIGHT_DTYPES:
        raise CheckpointError(path, "weights_dtype", f"one of {list(WEIGHT_DTYPES)}", repr(wd))
    if "config" not in doc:
        raise CheckpointError(path, "config", "an object", "missing")
    checkpoint_check.refuse_unknown_keys(doc, path, ("format", "version", "weights_dtype", "config"), "")
    cfg = checkpoint_check.check_config(doc["config"], path)
    if doc["version"] == 1 and (cfg.vlm_lora.enabled or cfg.tokenizer in FILE_TOKENIZERS):
        raise CheckpointError(path, "version", "2 (the config uses LoRA or a tokenizer file)", "1")
    return cfg, wd


def read_norm_stats(directory: str | Path, cfg: PolicyConfig) -> NormStats:
    path = Path(directory) / NORM_FILE
    try:
        return NormStats.from_dict(_read_json(path), cfg.proprio_dim, cfg.action_dim)
    except NormStatsError as err:
        raise CheckpointError(path, "norm stats", "fields matching the config", str(err)) from None


def load(
    directory: str | Path,
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype | None = None,
    memory: str = "on",
) -> T2MemPolicy:
    """Load a checkpoint into a new policy in eval mode.

    ``dtype`` None keeps the stored weights dtype; float32 / bfloat16 casts the weights
    (W0 and rho stay FP32). ``memory`` "on" serves T2Mem, "off" pi0.5 from the same weights
    (``t2mem.policy.MEMORY_MODES``: no interface, no proprio token). Raises ``CheckpointError``
    on any mismatch.
    """
    if memory not in MEMORY_MODES:
        raise CheckpointError(directory, "memory", f"one of {list(MEMORY_MODES)}", repr(memory))
    root = Path(directory)
    if not root.is_dir():
        raise CheckpointError(root, "directory", "an existing checkpoint directory", "missing")
    cfg, wd = read_config(root)
    norm = read_norm_stats(root, cfg)
    path = root / WEIGHTS_FILE
    if not path.is_file():
        raise CheckpointError(path, "file", "an existing file", "missing")
    checkpoint_check.check_tokenizer_file(root, cfg.tokenizer)
    try:
        tokenizer = load_tokenizer(cfg.tokenizer, root)
    except TokenizerError as err:
        raise CheckpointError(
            root / TOKENIZER_FILE, "tokenizer", f"the {cfg.tokenizer!r} model", str(err)
        ) from None
    if tokenizer.vocab_size > cfg.vocab_size:
        raise CheckpointError(
            root / CONFIG_FILE,
            "config.vocab_size",
            f">= {tokenizer.vocab_size} (the tokenizer's)",
            str(cfg.vocab_size),
        )
    model = T2MemPolicy(cfg, device="meta", norm_stats=norm, tokenizer=tokenizer, memory=memory)
    checkpoint_check.check_parameters(model, root / CONFIG_FILE)
    keep = model.fp32_names()
    expected = {
        n: (
            tuple(p.shape),
            checkpoint_check.safetensors_dtype(torch.float32 if n in keep else WEIGHT_DTYPES[wd]),
        )
        for n, p in model.named_parameters()
    }
    checkpoint_check.check_weights(path, expected, cfg.name)  # the header, before any weight is read
    state: dict[str, torch.Tensor] = {}
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            for n in expected:
                t = f.get_tensor(n)
                checkpoint_check.check_finite(path, n, t)
                target = torch.float32 if n in keep else (dtype if dtype is not None else t.dtype)
                state[n] = t.to(device=device, dtype=target)
    except SafetensorError as err:
        raise CheckpointError(path, "safetensors", "a readable safetensors file", str(err)) from None
    model.load_state_dict(state, strict=True, assign=True)
    return model.eval()


def main(argv: list[str] | None = None) -> int:
    """``t2mem-init``: write a randomly initialized checkpoint."""
    parser = argparse.ArgumentParser(
        prog="t2mem-init", description="Write a randomly initialized T2Mem checkpoint."
    )
    parser.add_argument("--config", required=True, choices=names(), help="named config variant")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="checkpoint directory to create")
    parser.add_argument("--bf16", action="store_true", help="store weights in bfloat16 (W0, rho stay FP32)")
    parser.add_argument("--norm-stats", help="a norm_stats.json to include (default: identity stats)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing checkpoint")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if (out / WEIGHTS_FILE).exists() and not args.force:
        parser.error(f"{out} already holds a checkpoint (use --force to overwrite)")
    cfg = get_config(args.config)
    norm = None
    if args.norm_stats:
        try:
            norm = NormStats.from_dict(
                json.loads(Path(args.norm_stats).read_text()), cfg.proprio_dim, cfg.action_dim
            )
        except (OSError, json.JSONDecodeError, NormStatsError) as err:
            parser.error(f"--norm-stats {args.norm_stats}: {err}")
    policy = T2MemPolicy(cfg, norm_stats=norm, seed=args.seed)
    save(policy, out, weights_dtype=torch.bfloat16 if args.bf16 else torch.float32)
    n = sum(p.numel() for p in policy.parameters())
    print(
        f"wrote {out} (config {cfg.name!r}, seed {args.seed}, {n:,} parameters, "
        f"weights {'bfloat16' if args.bf16 else 'float32'})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
