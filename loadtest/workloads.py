"""The three workloads of the latency comparison, built at one scale on one device, ready to time.

``build_workloads(scale, device, dtype)`` allocates once, directly on the device (meta ->
empty -> random init): the ``T2MemPolicy`` of the variant (whose weights are also the pi0.5
backbone of both baselines), the FrameSamp+Modul blocks, MemER's high-level model, and every
input of a call (prepared observation, fixed noise, a fast state after one write, a frame bank
holding earlier frames, MemER's 8 + 8 images and instruction). Each ``Workloads`` method is one
measured call at batch 1; inputs are never rebuilt inside a call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from t2mem.baselines.backbone import backbone_act
from t2mem.baselines.framesamp import FrameBank, FrameSampModul, framesamp_act
from t2mem.baselines.memer import QwenVL
from t2mem.baselines.scaling import MemERConfig, ModulConfig, scaled_baselines
from t2mem.config import PolicyConfig, get_config
from t2mem.initialization import initialize_module
from t2mem.memory import FastState
from t2mem.observation import Observation
from t2mem.policy import T2MemPolicy
from t2mem.runtime import build_policy
from t2mem.testing import random_observation

PROMPT = "put the red cube in the drawer"
SUBGOAL = "open the top drawer, then pick up the red cube"  # the low-level policy's instruction


def initialize(module: nn.Module, seed: int) -> nn.Module:
    """Random init in place with the policy's rule (``t2mem.initialization``)."""
    device = next(module.parameters()).device
    return initialize_module(module, torch.Generator(device=device).manual_seed(seed))


def _materialize(module: nn.Module, device: torch.device, dtype: torch.dtype, seed: int) -> nn.Module:
    """A meta-built module allocated on ``device``, initialized, cast, in eval mode."""
    return initialize(module.to_empty(device=device), seed).to(dtype).eval().requires_grad_(False)


def model_bytes(cfg: PolicyConfig, dtype: torch.dtype) -> int:
    """Weight bytes of all three workloads' modules at ``dtype`` (from meta modules)."""
    mcfg, ecfg = scaled_baselines(cfg)
    mods = (T2MemPolicy(cfg, device="meta"), FrameSampModul(mcfg, device="meta"), QwenVL(ecfg, device="meta"))
    size = torch.empty((), dtype=dtype).element_size()
    return sum(p.numel() for m in mods for p in m.parameters()) * size


@dataclass
class Workloads:
    cfg: PolicyConfig
    modul_cfg: ModulConfig
    memer_cfg: MemERConfig
    policy: T2MemPolicy
    modul: FrameSampModul
    memer: QwenVL
    obs: Observation  # the policy's observation (batch 1)
    low_obs: Observation  # the same with MemER's subgoal as instruction
    noise: torch.Tensor  # [1,H,action_pad_dim] FP32
    states: list[FastState]  # after one write (not W0)
    bank: FrameBank
    images: torch.Tensor  # [1,16,S,S,3] uint8: 8 recent images, 8 keyframes
    prompt: torch.Tensor  # [1,T] int64

    def t2mem(self) -> dict[str, float]:
        """One act with its scheduled write committed after it, in place as the server commits it
        (the state evolves from call to call); stage ms (device-synchronized)."""
        r = self.policy.act(self.obs, self.states, noise=self.noise, write=True, sync=True)
        assert r.pending is not None
        w = self.policy.commit_write(r.pending, in_place=True, sync=True)
        return {**r.timings, **w.timings}

    def framesamp(self) -> None:
        framesamp_act(self.policy, self.modul, self.bank, self.obs, self.noise)

    def backbone(self) -> None:
        backbone_act(self.policy, self.obs, self.noise)

    def memer_high(self) -> None:
        self.memer.generate(self.images, self.prompt)

    def memer_low(self) -> None:
        backbone_act(self.policy, self.low_obs, self.noise)


def build_workloads(scale: str, device: torch.device, dtype: torch.dtype, seed: int = 0) -> Workloads:
    """Every model and input of the comparison at ``scale`` ("reference", "small", "tiny")."""
    cfg = get_config(scale)
    mcfg, ecfg = scaled_baselines(cfg)
    policy = build_policy(scale, device, dtype, seed)
    policy.requires_grad_(False)
    policy.plan_writes(max_batch=1)  # the serving write, chosen as t2mem-serve chooses it (batch 1)
    modul = _materialize(FrameSampModul(mcfg, cfg.norm_eps, device="meta"), device, dtype, seed + 1)
    memer = _materialize(QwenVL(ecfg, cfg.norm_eps, device="meta"), device, dtype, seed + 2)

    rng = np.random.default_rng(seed)
    raw = random_observation(cfg, rng, PROMPT)
    obs = policy.prepare([raw])
    low_obs = policy.prepare([{**raw, "prompt": SUBGOAL}])
    noise = policy.make_noise(1, torch.Generator(device="cpu").manual_seed(seed))
    with torch.no_grad():
        states = policy.observe(obs, policy.new_state(1)).states

    g = torch.Generator(device="cpu").manual_seed(seed)
    bank = FrameBank(mcfg.frames)
    for _ in range(2 * mcfg.frames):  # frames kept from earlier observations of the episode
        bank.add(torch.randn(1, mcfg.tokens_per_frame, mcfg.memory_width, generator=g).to(device, dtype))
    s = ecfg.vision.image_size
    images = torch.randint(0, 256, (1, ecfg.images, s, s, 3), generator=g, dtype=torch.uint8).to(device)
    prompt = torch.randint(0, ecfg.decoder.vocab_size, (1, ecfg.prompt_tokens), generator=g).to(device)
    return Workloads(cfg, mcfg, ecfg, policy, modul, memer, obs, low_obs, noise, states, bank, images, prompt)
