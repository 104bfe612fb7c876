"""openpi's own pi0.5 on a tiny random model (``testdata/pi05_golden``), and T2Mem beside it.

``testdata/make_pi05_golden.py`` made the data once with openpi's ``PI0Pytorch(pi05=True)`` (see
its docstring for the environment): a tiny random pi0.5 in openpi's PyTorch layout
(``openpi/``: bfloat16 weights, openpi's converter config.json, quantile norm stats, a small
SentencePiece model) and, per case, the inputs, noise and what openpi computed. Cases:

    state   openpi's discrete state input (pi05_droid, the base model): "Task: ..., State: ...;\\nAction: "
    plain   the prompt alone (pi05_libero)

each a batch of two observations, the second with its third camera a padding camera (mask
False). ``golden_figures`` imports the checkpoint with ``t2mem.openpi_import`` (float32) and
runs the policy on the same inputs and noise: max abs differences of the prefix K/V (where
openpi's pad mask is true), the velocity at tau = 1, the normalized actions and the robot-unit
actions, and whether the prompt token ids are openpi's. ``python -m t2mem.pi05_golden`` prints
them (``t2mem/pi05_golden_test.py`` holds memory "off" to them).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from t2mem.config import MemoryConfig, PolicyConfig, TransformerConfig, VisionConfig
from t2mem.openpi_import import import_openpi
from t2mem.policy import T2MemPolicy

GOLDEN_DIR = Path(__file__).resolve().parent / "testdata" / "pi05_golden"
GOLDEN_CASES = ("state", "plain")
INTERFACE_TOKENS = 16  # the paper's count


@dataclass(frozen=True)
class Golden:
    tensors: dict[str, torch.Tensor]
    meta: dict[str, Any]
    directory: Path

    def case(self, case: str) -> dict[str, torch.Tensor]:
        """The tensors of one case, without the case prefix."""
        head = case + "."
        return {k[len(head) :]: v for k, v in self.tensors.items() if k.startswith(head)}


def load_golden(directory: Path | str = GOLDEN_DIR) -> Golden:
    root = Path(directory)
    meta = json.loads((root / "golden.json").read_text())
    return Golden(load_file(str(root / "golden.safetensors")), meta, root)


def base_config(golden: Golden) -> PolicyConfig:
    """The T2Mem config of the golden model's sizes (import then applies openpi's config)."""
    s = golden.meta["sizes"]
    vlm, expert = TransformerConfig(**s["vlm"]), TransformerConfig(**s["expert"])
    heads = 2
    return PolicyConfig(
        name="pi05-golden",
        vision=VisionConfig(
            image_size=s["image_size"],
            patch_size=s["patch_size"],
            width=s["vision_width"],
            depth=s["vision_depth"],
            mlp_dim=s["vision_mlp"],
            num_heads=s["vision_heads"],
        ),
        vlm=vlm,
        expert=expert,
        memory=MemoryConfig(
            num_tokens=INTERFACE_TOKENS,
            heads=heads,
            head_dim=expert.width // heads,
            hidden=32,
            adapter_rank=4,
        ),
        cameras=tuple(golden.meta["cameras"]),
        vocab_size=s["vocab_size"],
        num_steps=s["num_steps"],
    )


def import_golden(
    golden: Golden, *, discrete_state_input: bool, memory: str = "off", seed: int = 0
) -> T2MemPolicy:
    """The golden openpi checkpoint through the importer (FP32), with openpi's prompt budget and
    the given state format (openpi's converter records neither)."""
    overrides = {
        "max_token_len": golden.meta["sizes"]["max_token_len"],
        "discrete_state_input": discrete_state_input,
    }
    return import_openpi(
        golden.directory / "openpi", base_config(golden), overrides=overrides, memory=memory, seed=seed
    ).policy


def golden_config(golden: Golden, *, discrete_state_input: bool) -> PolicyConfig:
    return import_golden(golden, discrete_state_input=discrete_state_input).cfg


def observations(golden: Golden, case: str) -> list[dict[str, Any]]:
    """The case's observations as T2Mem's dicts (raw uint8 images, image masks, raw state)."""
    t = golden.case(case)
    cams = golden.meta["cameras"]
    out = []
    for i, prompt in enumerate(golden.meta["prompts"]):
        out.append(
            {
                "images": {c: t["images"][i, j].numpy() for j, c in enumerate(cams)},
                "image_mask": {c: bool(t["image_mask"][i, j]) for j, c in enumerate(cams)},
                "state": t["state"][i].numpy(),
                "prompt": prompt,
            }
        )
    return out


@dataclass(frozen=True)
class Figures:
    """Max abs differences from openpi's pi0.5 (FP32)."""

    tokens_equal: bool
    prefix_kv: float
    velocity: float
    actions: float  # normalized (the model's output space)
    robot_actions: float
    largest_action: float  # max |action| of openpi's normalized actions (for relative figures)

    def line(self) -> str:
        return (
            f"tokens {'equal' if self.tokens_equal else 'DIFFER'}; prefix K/V {self.prefix_kv:.1e}; "
            f"velocity at tau=1 {self.velocity:.1e}; actions {self.actions:.1e} normalized "
            f"({self.actions / self.largest_action:.1e} of the largest), {self.robot_actions:.1e} robot units"
        )


def _max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max())


@torch.no_grad()
def policy_figures(policy: T2MemPolicy, golden: Golden, case: str) -> Figures:
    """``policy`` (an import of the golden checkpoint) on ``case``'s inputs and noise."""
    t = golden.case(case)
    obs = policy.prepare(observations(golden, case))
    states = policy.new_state(obs.batch)
    n = t["tokens"].shape[1]
    tokens_equal = obs.tokens.shape[1] == n and bool(
        torch.equal(obs.tokens, t["tokens"]) and torch.equal(obs.token_mask, t["token_mask"])
    )
    prefix = policy.encode_prefix(obs)
    kv = 0.0
    if prefix.valid.shape == t["prefix_valid"].shape and torch.equal(prefix.valid, t["prefix_valid"]):
        sel = t["prefix_valid"][:, None, :, None]  # [B,1,P,1]
        for layer in range(policy.cfg.depth):
            for ours, theirs in (
                (prefix.k[layer], t[f"prefix_k.{layer}"]),
                (prefix.v[layer], t[f"prefix_v.{layer}"]),
            ):
                kv = max(kv, _max_abs(ours * sel, theirs * sel))
    else:
        kv = float("inf")
    ctx = policy.denoise_context(prefix, policy.interface_pass(prefix, states), obs.state)
    tau = torch.ones(obs.batch)
    v = policy.velocity(ctx, t["noise"].clone(), tau)
    res = policy.act(obs, states, noise=t["noise"].clone())
    return Figures(
        tokens_equal,
        kv,
        _max_abs(v, t["velocity_tau1"]),
        _max_abs(res.normalized, t["actions_normalized"]),
        _max_abs(res.actions, t["actions"]),
        float(t["actions_normalized"].abs().max()),
    )


def golden_figures(
    golden: Golden, case: str, *, memory: str = "off", discrete_state_input: bool | None = None
) -> Figures:
    """The figures of the golden checkpoint imported with ``memory`` and the case's state format
    (or ``discrete_state_input`` where given)."""
    fmt = (
        golden.meta["cases"][case]["discrete_state_input"]
        if discrete_state_input is None
        else discrete_state_input
    )
    return policy_figures(import_golden(golden, discrete_state_input=fmt, memory=memory), golden, case)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m t2mem.pi05_golden", description=__doc__.split("\n")[0])
    p.add_argument("--golden", type=Path, default=GOLDEN_DIR)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    golden = load_golden(args.golden)
    print(f"golden: {golden.meta['made_by']} (openpi {golden.meta['openpi_commit']}, "
          f"transformers {golden.meta['transformers']}, torch {golden.meta['torch']})")  # fmt: skip
    for case in GOLDEN_CASES:
        for memory in ("off", "on"):
            print(f"{case:5s} memory {memory:3s}: {golden_figures(golden, case, memory=memory).line()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
