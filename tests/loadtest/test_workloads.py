"""The workloads compute what they claim: FLOP formulas against torch's counter, the KV-cached
decode against a full recompute, FrameSamp+Modul against the backbone it modulates."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from t2mem.baselines.backbone import backbone_act
from t2mem.baselines.framesamp import FrameBank, FrameSampModul, framesamp_act
from t2mem.baselines.memer import QwenVL
from t2mem.baselines.scaling import scaled_baselines
from t2mem.config import get_config
from t2mem.memory import FastState
from t2mem.observation import Observation
from t2mem.policy import T2MemPolicy
from t2mem.testing import perturb, random_observation, torch_threads
from t2mem_loadtest.flops import analytic_workloads
from t2mem_loadtest.workloads import build_workloads, initialize


def counted(fn: Callable[[], object]) -> int:
    """FLOPs torch counts for ``fn()``; SDPA through its math backend, whose matmuls are counted
    (CPU's fused kernel is not)."""
    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter, torch.no_grad():
        fn()
    return counter.get_total_flops()


def test_analytic_flops_match_the_counted_flops():
    """The documented formulas (written for every scale) equal what the implementations execute,
    counted by torch at ``tiny``. A failure after a change to a model's code means
    ``t2mem_loadtest.flops`` no longer describes it."""
    cfg = get_config("tiny")
    mcfg, ecfg = scaled_baselines(cfg)
    policy = T2MemPolicy(cfg).requires_grad_(False)
    modul = FrameSampModul(mcfg).requires_grad_(False)
    memer = QwenVL(ecfg).requires_grad_(False)
    obs = policy.prepare([random_observation(cfg, np.random.default_rng(0))])
    states = policy.new_state(1)
    noise = torch.zeros(1, cfg.horizon, cfg.action_pad_dim)
    bank = FrameBank(mcfg.frames)
    for _ in range(40):
        bank.add(torch.zeros(1, mcfg.tokens_per_frame, mcfg.memory_width))
    s = ecfg.vision.image_size
    images = torch.zeros(1, ecfg.images, s, s, 3, dtype=torch.uint8)
    prompt = torch.zeros(1, ecfg.prompt_tokens, dtype=torch.int64)

    with torch_threads(1):
        measured = _count_workloads(policy, modul, memer, obs, states, noise, bank, images, prompt)
    analytic = analytic_workloads(cfg)
    assert analytic["backbone"].total(False)[0] == measured.pop("backbone")[1]
    for name, (memory_only, end_to_end) in measured.items():
        assert analytic[name].total(True)[0] == memory_only, name
        assert analytic[name].total(False)[0] == end_to_end, name


def _count_workloads(
    policy: T2MemPolicy,
    modul: FrameSampModul,
    memer: QwenVL,
    obs: Observation,
    states: list[FastState],
    noise: torch.Tensor,
    bank: FrameBank,
    images: torch.Tensor,
    prompt: torch.Tensor,
) -> dict[str, tuple[int, int]]:
    """(memory-only, end-to-end) FLOPs of each workload as torch counts them."""

    # The write out of place: torch's counter does not see the in-place ``baddbmm_`` of the
    # serving path (``in_place=True``), which computes the same products.
    def t2mem() -> None:
        r = policy.act(obs, states, noise=noise, write=True)
        policy.commit_write(r.pending)

    def t2mem_memory() -> None:
        iface = policy.run_interface(policy.encode_prefix(obs), states)
        policy.apply_write(states, iface.mem_k, iface.mem_v, None)

    prefix_flops = counted(lambda: policy.encode_prefix(obs))
    backbone = counted(lambda: backbone_act(policy, obs, noise))
    framesamp = counted(lambda: framesamp_act(policy, modul, bank, obs, noise))
    high = counted(lambda: memer.generate(images, prompt))
    return {
        "t2mem": (counted(t2mem_memory) - prefix_flops, counted(t2mem)),
        "framesamp_modul": (framesamp - backbone, framesamp),
        "memer": (high, high + backbone),
        "backbone": (0, backbone),
    }


def test_analytic_reference_orders_of_magnitude():
    a = analytic_workloads(get_config("reference"))
    t2 = a["t2mem"].total(True)
    # MemER's high level decodes 63 tokens through ~4B BF16 weights: > 500 GB moved.
    assert a["memer"].total(True)[1] > 500e9 > 100 * t2[1]
    # T2Mem's memory reads the 36 MiB fast state at every layer and writes it once.
    assert t2[1] > 36.35 * 2**20 * 6
    assert a["framesamp_modul"].total(True)[0] > t2[0]
    for w in a.values():
        assert all(p.flops > 0 and p.bytes > 0 for p in w.phases)


def _perturb(module: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            if p.is_floating_point():
                p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.1)


def _memer(new_tokens: int, dtype: torch.dtype) -> QwenVL:
    _, ecfg = scaled_baselines(get_config("tiny"))
    memer = QwenVL(dataclasses.replace(ecfg, new_tokens=new_tokens), device="meta").to_empty(device="cpu")
    initialize(memer, 0).to(dtype).eval()
    _perturb(memer, 1)  # LoRA ups and norm scales are zero at init
    return memer


def _memer_inputs(memer: QwenVL) -> tuple[torch.Tensor, torch.Tensor]:
    c, g = memer.cfg, torch.Generator().manual_seed(0)
    s = c.vision.image_size
    images = torch.randint(0, 256, (1, c.images, s, s, 3), generator=g, dtype=torch.uint8)
    return images, torch.randint(0, c.decoder.vocab_size, (1, c.prompt_tokens), generator=g)


def test_memer_generates_its_token_budget():
    memer = _memer(64, torch.float32)
    with torch_threads(1):
        assert memer.generate(*_memer_inputs(memer)).shape == (1, 64)


def test_cached_greedy_decode_equals_recomputing_the_sequence():
    memer = _memer(12, torch.float64)
    images, prompt = _memer_inputs(memer)
    with torch_threads(1):
        tokens = memer.generate(images, prompt)
        reference = memer.generate_uncached(images, prompt)
    assert tokens.shape == (1, 12)
    assert torch.equal(tokens, reference)
    assert tokens.unique().numel() > 1


def test_framesamp_modul_is_the_backbone_plus_its_modulation():
    with torch_threads(1):
        w = build_workloads("tiny", torch.device("cpu"), torch.float32)
        perturb(w.policy, 1)  # adaLN-Zero gates: the expert's FFN residual is zero at init
        plain = backbone_act(w.policy, w.obs, w.noise)
        zero = framesamp_act(w.policy, w.modul, w.bank, w.obs, w.noise)
        assert torch.equal(zero, plain)  # zero-initialized modulation: the backbone exactly
        _perturb(w.modul, 2)
        modulated = framesamp_act(w.policy, w.modul, w.bank, w.obs, w.noise)
        assert not torch.allclose(modulated, plain, atol=1e-3)
        t2 = w.policy.act(w.obs, w.states, noise=w.noise).normalized
        assert not torch.allclose(t2, plain, atol=1e-6)  # T2Mem reads its memory; the backbone does not


def test_frame_bank_samples_uniformly():
    bank = FrameBank(4)
    for i in range(10):
        bank.add(torch.full((1, 2, 1), float(i)))
    assert bank.sample()[0, ::2, 0].tolist() == [0.0, 3.0, 6.0, 9.0]
    small = FrameBank(4)
    small.add(torch.zeros(1, 2, 1))
    assert small.sample().shape == (1, 2, 1)
