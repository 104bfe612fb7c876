"""What the serving benchmarks need to run at a named scale on a named device.

    scale_checkpoint(scale, root, ...)       -> a randomly initialized checkpoint directory of that scale
    reference_state_checkpoint(root)         -> a small backbone with the reference memory (36.35 MiB
                                                of state per episode): the fleet at the real state size

(The ``--device`` rule, ``require_device`` / ``resolve_device``, is ``t2mem.runtime``'s.)

``scale_checkpoint`` builds the policy directly on ``device`` (``t2mem.runtime.build_policy``: meta,
then empty, then random init; fast on a GPU), and writes it once under ``root/<scale>-<dtype>``
with ``t2mem.checkpoint.save``: weights in ``dtype`` (BF16 by default: 2 bytes per weight, about
6.6 GB at reference scale), W0 and rho in FP32. A directory whose config.json already names that
config and dtype is reused as it is. Random weights serve the timing benchmarks, which do not
depend on the weights' values.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch

from t2mem.checkpoint import CONFIG_FILE, WEIGHT_DTYPES, WEIGHTS_FILE, save
from t2mem.config import PolicyConfig, get_config
from t2mem.policy import T2MemPolicy
from t2mem.runtime import build_policy

DTYPES = WEIGHT_DTYPES  # the weight dtypes a checkpoint stores


def scale_checkpoint(
    scale: str,
    root: Path,
    *,
    device: torch.device | str = "cpu",
    dtype: str = "bfloat16",
    seed: int = 0,
) -> Path:
    """``root/<scale>-<dtype>``: a random checkpoint of config ``scale`` (written once, then reused).

    ``KeyError`` for an unknown scale, ``ValueError`` for a dtype other than float32 / bfloat16.
    """
    cfg = get_config(scale)
    if dtype not in DTYPES:
        raise ValueError(f"dtype: expected one of {sorted(DTYPES)}, got {dtype!r}")
    out = Path(root) / f"{scale}-{dtype}"
    config = out / CONFIG_FILE
    if config.is_file() and (out / WEIGHTS_FILE).is_file():
        doc = json.loads(config.read_text())
        if doc.get("config") == json.loads(json.dumps(cfg.to_dict())) and doc.get("weights_dtype") == dtype:
            return out
    policy = build_policy(scale, torch.device(device), DTYPES[dtype], seed)
    save(policy, out, weights_dtype=DTYPES[dtype])
    del policy
    if torch.device(device).type == "cuda":
        torch.cuda.empty_cache()
    return out


def reference_state_config() -> PolicyConfig:
    """The tiny backbone (64-px ViT, 128-wide VLM) at the reference depth (18 layers) with the
    reference memory (16 heads of 64 -> 256 -> 64: 36.35 MiB of FP32 fast state per episode) and
    its action expert at the memory's width (1024, the expert's MLP 1024 wide), and a short chunk
    (8 actions, 2 Euler steps): a checkpoint whose episodes carry the reference state and make the
    reference memory write, served on a CPU core at about a tenth of a second per Act."""
    tiny, ref = get_config("tiny"), get_config("reference")
    return dataclasses.replace(
        tiny,
        name="reference-state",
        vlm=dataclasses.replace(tiny.vlm, depth=ref.expert.depth),
        expert=dataclasses.replace(tiny.expert, width=ref.memory.width, depth=ref.expert.depth, mlp_dim=1024),
        memory=ref.memory,
        horizon=8,
        num_steps=2,
    )


def reference_state_checkpoint(root: Path, seed: int = 0) -> Path:
    """``root/reference-state-float32``: a random FP32 checkpoint of ``reference_state_config()``
    (about 1 GB; written once, then reused)."""
    cfg = reference_state_config()
    out = Path(root) / f"{cfg.name}-float32"
    config = out / CONFIG_FILE
    if config.is_file() and (out / WEIGHTS_FILE).is_file():
        if json.loads(config.read_text()).get("config") == json.loads(json.dumps(cfg.to_dict())):
            return out
    policy = T2MemPolicy(cfg, device="meta").to_empty(device="cpu")
    policy.initialize(seed)
    save(policy.eval(), out)
    return out
