"""Analytic FLOPs and bytes moved of the three workloads, counted from the shapes (batch 1).

FLOPs are 2 x the multiply-adds of every matrix product, convolution and attention product
(QK^T and AV over every key the implementation computes, masked ones included, as SDPA does);
elementwise work, norms, softmax, RoPE and GELU are not counted. A linear layer from a to b on
n rows costs n a b multiply-adds, attention of s queries over t keys with H query heads of dim D
costs 2 s t H D. With the policy's sizes (P prefix tokens = C cameras x n_img + prompt, N = 16
interface tokens, S = proprio + 64 action tokens, widths W (VLM) / We (expert), L layers,
H/K heads of dim D, MLP M / Me, memory heads Hm of dim d and hidden h):

    ViT, per image     n (3 p^2 Wv) + L_v [n (3 Wv^2 + Wv^2 + 2 Wv M_v) + 2 n^2 Wv] + n Wv W
    VLM prefix         (L-1) [P W (HD + 2KD) + 2 P^2 H D + P HD W + 3 P W M] + 2 P W K D  (last: K/V)
    interface, /layer  N We (HD + 2KD) + adapters N r [(We + HD) + 2 (We + KD)] + 2 N P H D
                       + N HD We + 3 N We^2 (memory Q/K/V) + 2 N Hm d h (read) + 3 N We Me
    denoise, /step     2 We^2 (time MLP) + 64 A We (action in) + L [6 We^2 (two adaptive norms)
                       + S We (HD + 2KD) + 2 S (P + N + S) H D + S HD We + 3 S We Me]
                       + 3 We^2 (final norm) + 64 We A (action out); plus state_pad We once
    write, /layer      Hm [9 N d h + 4 N^2 (d + h)]: forward at K (2Ndh), the gradient through w2
                       (Ndh), the JVP (Ndh), the line probe (Ndh), the displacement terms (2Ndh),
                       the factored update (2Ndh) and the N x N Gram products of the closed form
                       (the GPU path; on the CPU the fused kernel, t2mem/kernels/cpu_write.c, does
                       Hm [7 N d h + 3 N^2 (d + h)] and moves W once each way, W0 once)

    FrameSamp+Modul    the backbone (denoise with N = 0) + memory K/V once: L 2 T_m Wv K_m D_m;
                       per step and layer: 64 We H_m D_m (q) + 2 64 T_m H_m D_m + 64 H_m D_m We (o)
                       + 64 We 2We (modulation), T_m = 512 memory tokens
    MemER, high level  vision per image: g^2 (6 p^2) Wq + L_q [...ViT block...] + (g^2/4)(16 Wq^2
                       + 4 Wq Wd); prefill of P_q tokens: L_d [P_q Wd (Hq Dq + 2 Kq Dq) + P_q Hq Dq Wd
                       + 3 P_q Wd Mq + LoRA + 2 P_q^2 Hq Dq] + Wd V (last position's logits);
                       decode step i: the same with one token over T_i = P_q + i + 1 keys;
                       LoRA of a -> b on n rows: n r (a + b)
    MemER, low level   the backbone

Bytes moved are the minimal traffic of a pass: every weight it uses read once, at the weights'
dtype (parameter counts from the modules' shapes on the meta device); the KV caches written once
and read once per pass that attends to them; the FP32 fast state read once per layer by the
reads, and by the write 5 times (the forward at K, W and W0 for the displacement, W read and
W' written by the update) plus 3 more reads of w2 (gradient, JVP and probe products). Not
counted: activations, copies an implementation makes (e.g. concatenating cached keys),
embedding lookups.

The roofline estimate of a phase is max(FLOPs / peak, bytes / bandwidth) on a nominal RTX A5000
(111 TFLOP/s dense BF16 tensor throughput, 768 GB/s); it ignores kernel launch overheads,
which dominate small batch-1 kernels, so it is a lower bound and its ratios are indicative only.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from t2mem.baselines.framesamp import FrameSampModul
from t2mem.baselines.memer import QwenVL
from t2mem.baselines.scaling import MemERConfig, ModulConfig, QwenVisionConfig, scaled_baselines
from t2mem.config import PolicyConfig
from t2mem.policy import T2MemPolicy

A5000_FLOPS = 111.1e12  # dense BF16 tensor FLOP/s (222.2 with structured sparsity)
A5000_BYTES_S = 768e9  # GDDR6 bandwidth


@dataclass(frozen=True)
class Phase:
    """One part of a workload's call: its FLOPs and bytes, and whether it is memory cost."""

    name: str
    flops: float
    bytes: float
    memory: bool

    def roofline_s(self, flops_s: float = A5000_FLOPS, bytes_s: float = A5000_BYTES_S) -> float:
        return max(self.flops / flops_s, self.bytes / bytes_s)


@dataclass(frozen=True)
class Analytic:
    """A workload's phases; ``memory_only`` and ``end_to_end`` sum them as the measured figures do."""

    name: str
    phases: tuple[Phase, ...]

    def total(self, memory_only: bool) -> tuple[float, float, float]:
        """(FLOPs, bytes, roofline seconds) of the memory phases or of every phase."""
        ps = [p for p in self.phases if p.memory or not memory_only]
        return sum(p.flops for p in ps), sum(p.bytes for p in ps), sum(p.roofline_s() for p in ps)


def numel(*modules: nn.Module) -> int:
    return sum(p.numel() for m in modules for p in m.parameters())


# ---------------------------------------------------------------------------------------------
# Multiply-add counts of the building blocks


def vit_block_macs(tokens: int, width: int, mlp: int) -> int:
    """One pre-LN ViT block (``t2mem.vit.VisionBlock``) on ``tokens`` tokens of one image."""
    return tokens * (4 * width * width + 2 * width * mlp) + 2 * tokens * tokens * width


def decoder_layer_macs(
    q_rows: int, keys: int, width: int, heads: int, kv_heads: int, head_dim: int, mlp: int
) -> int:
    """A Gemma/Qwen-shaped layer: q/k/v/o projections, attention over ``keys`` keys, 3-matrix MLP."""
    hd, kd = heads * head_dim, kv_heads * head_dim
    return (
        q_rows * width * (hd + 2 * kd)
        + 2 * q_rows * keys * hd
        + q_rows * hd * width
        + 3 * q_rows * width * mlp
    )


def lowrank_macs(rows: int, a: int, b: int, rank: int) -> int:
    return rows * rank * (a + b)


def write_macs(n: int, d: int, h: int, heads: int) -> int:
    """One layer's closed-form adaptive write (``t2mem.memory.write``), one episode."""
    return heads * (9 * n * d * h + 4 * n * n * (d + h))


# ---------------------------------------------------------------------------------------------
# Workloads


def _prefix(cfg: PolicyConfig, policy: T2MemPolicy, wb: int) -> Phase:
    v, vis = cfg.vlm, cfg.vision
    n, p = vis.tokens_per_image, cfg.prefix_len
    vit = n * 3 * vis.patch_size**2 * vis.width + vis.depth * vit_block_macs(n, vis.width, vis.mlp_dim)
    vit += n * vis.width * v.width
    kd = v.num_kv_heads * v.head_dim
    vlm = (v.depth - 1) * decoder_layer_macs(
        p, p, v.width, v.num_heads, v.num_kv_heads, v.head_dim, v.mlp_dim
    )
    vlm += 2 * p * v.width * kd
    last = policy.vlm[-1]
    weights = numel(policy.vision, *policy.vlm[:-1], last.pre_attn_norm, last.attn.k, last.attn.v)
    kv_written = v.depth * 2 * p * kd * wb
    return Phase("prefix", 2 * (len(cfg.cameras) * vit + vlm), weights * wb + kv_written, False)


def _denoise(cfg: PolicyConfig, policy: T2MemPolicy, wb: int, interface_tokens: int) -> Phase:
    e, v = cfg.expert, cfg.vlm
    we, a, hz, s = e.width, cfg.action_pad_dim, cfg.horizon, cfg.stream_len
    keys = cfg.prefix_len + interface_tokens + s
    layer = 6 * we * we + decoder_layer_macs(s, keys, we, e.num_heads, e.num_kv_heads, e.head_dim, e.mlp_dim)
    step = 2 * we * we + hz * a * we + e.depth * layer + 3 * we * we + hz * we * a
    macs = cfg.num_steps * step + cfg.state_pad_dim * cfg.proprio_tokens * we
    weights = numel(*policy.expert, policy.final_norm, policy.action_in, policy.action_out)
    weights += numel(policy.time_mlp_in, policy.time_mlp_out)
    kv_read = e.depth * 2 * (cfg.prefix_len + interface_tokens) * v.num_kv_heads * v.head_dim * wb
    once = numel(policy.state_proj) * wb
    return Phase("denoise", 2 * macs, cfg.num_steps * (weights * wb + kv_read) + once, False)


def _state_bytes(cfg: PolicyConfig) -> tuple[int, int]:
    """(bytes of one layer's FP32 fast state, bytes of its w2)."""
    m = cfg.memory
    return 4 * m.heads * (
        2 * m.head_dim * m.hidden + m.hidden + m.head_dim
    ), 4 * m.heads * m.hidden * m.head_dim


def t2mem_analytic(cfg: PolicyConfig, policy: T2MemPolicy, wb: int) -> Analytic:
    """T2Mem: prefix, interface (+ reads), denoise (+ interface keys), write; memory: interface, write."""
    e, v, m = cfg.expert, cfg.vlm, cfg.memory
    n, p, we = m.num_tokens, cfg.prefix_len, e.width
    hd, kd = e.num_heads * e.head_dim, e.num_kv_heads * e.head_dim
    per_layer = (
        n * we * (hd + 2 * kd)
        + lowrank_macs(n, we, hd, m.adapter_rank)
        + 2 * lowrank_macs(n, we, kd, m.adapter_rank)
        + 2 * n * p * hd
        + n * hd * we
        + 3 * n * we * m.width
        + 2 * n * m.heads * m.head_dim * m.hidden
        + 3 * n * we * e.mlp_dim
    )
    state, w2 = _state_bytes(cfg)
    iface_weights = sum(numel(layer.attn, layer.mlp) for layer in policy.expert)
    iface_weights += numel(policy.interface.adapters)
    iface_weights += sum(
        numel(mem.q_proj, mem.k_proj, mem.v_proj) + mem.alpha.numel() for mem in policy.interface.memory
    )
    iface_weights += policy.interface.embeddings.numel()
    kv = e.depth * 2 * (p + n) * v.num_kv_heads * v.head_dim * wb  # prefix read, interface written
    interface = Phase("interface", 2 * e.depth * per_layer, iface_weights * wb + e.depth * state + kv, True)
    write = Phase(
        "write",
        2 * e.depth * write_macs(n, m.head_dim, m.hidden, m.heads),
        e.depth * (5 * state + 3 * w2),
        True,
    )
    phases = (_prefix(cfg, policy, wb), interface, _denoise(cfg, policy, wb, n), write)
    return Analytic("T2Mem", phases)


def backbone_analytic(cfg: PolicyConfig, policy: T2MemPolicy, wb: int) -> Analytic:
    """The memory-free pi0.5 (``t2mem.baselines.backbone``): prefix and denoise without interface keys."""
    return Analytic("pi0.5", (_prefix(cfg, policy, wb), _denoise(cfg, policy, wb, 0)))


def framesamp_analytic(
    cfg: PolicyConfig, mcfg: ModulConfig, policy: T2MemPolicy, modul: FrameSampModul, wb: int
) -> Analytic:
    """FrameSamp+Modul: the backbone + memory K/V (once) + the modulation at every step (memory)."""
    t, hd, kd = mcfg.memory_tokens, mcfg.heads * mcfg.head_dim, mcfg.kv_heads * mcfg.head_dim
    hz, we = cfg.horizon, mcfg.width
    kv_macs = mcfg.depth * 2 * t * mcfg.memory_width * kd
    kv_weights = sum(numel(layer.memory_norm, layer.k, layer.v) for layer in modul.layers)
    kv_cache = mcfg.depth * 2 * t * kd * wb
    memory_kv = Phase(
        "memory K/V", 2 * kv_macs, kv_weights * wb + mcfg.depth * t * mcfg.memory_width * wb + kv_cache, True
    )
    layer = hz * we * hd + 2 * hz * t * hd + hz * hd * we + hz * we * 2 * we
    step_weights = sum(numel(layer.q, layer.o, layer.modulation) for layer in modul.layers)
    modulation = Phase(
        "modulation",
        2 * cfg.num_steps * mcfg.depth * layer,
        cfg.num_steps * (step_weights * wb + kv_cache),
        True,
    )
    base = backbone_analytic(cfg, policy, wb).phases
    return Analytic("FrameSamp+Modul", (*base, memory_kv, modulation))


def qwen_vision_macs(vcfg: QwenVisionConfig, out_width: int) -> int:
    """One image through ``t2mem.baselines.memer.QwenVision``."""
    n, w = vcfg.patches_per_image, vcfg.width
    merged = vcfg.merge**2 * w
    patch = n * vcfg.temporal_patch * 3 * vcfg.patch_size**2 * w
    merger = vcfg.tokens_per_image * (merged * merged + merged * out_width)
    return patch + vcfg.depth * vit_block_macs(n, w, vcfg.mlp_dim) + merger


def memer_analytic(
    cfg: PolicyConfig, ecfg: MemERConfig, policy: T2MemPolicy, memer: QwenVL, wb: int
) -> Analytic:
    """MemER: vision, prefill and greedy decode of the high-level model (memory), then the backbone."""
    d, r = ecfg.decoder, ecfg.lora_rank
    hd, kd = d.num_heads * d.head_dim, d.num_kv_heads * d.head_dim
    w, p = d.width, ecfg.prompt_len

    def layer(rows: int, keys: int) -> int:
        lora = (
            lowrank_macs(rows, w, hd, r)
            + 2 * lowrank_macs(rows, w, kd, r)
            + lowrank_macs(rows, hd, w, r)
            + lowrank_macs(rows, w, 2 * d.mlp_dim, r)
            + lowrank_macs(rows, d.mlp_dim, w, r)
        )
        return decoder_layer_macs(rows, keys, w, d.num_heads, d.num_kv_heads, d.head_dim, d.mlp_dim) + lora

    head = w * d.vocab_size  # the tied LM head on the last position
    layer_weights = numel(*memer.layers, memer.norm) + memer.embed.weight.numel()  # decoder + LM head
    kv_entry = d.depth * 2 * kd * wb  # bytes of one position's keys and values, all layers
    vision = Phase(
        "vision", 2 * ecfg.images * qwen_vision_macs(ecfg.vision, w), numel(memer.vision) * wb, True
    )
    prefill = Phase("prefill", 2 * (d.depth * layer(p, p) + head), layer_weights * wb + p * kv_entry, True)
    steps = range(ecfg.new_tokens - 1)
    decode = Phase(
        "decode",
        2 * sum(d.depth * layer(1, p + i + 1) + head for i in steps),
        sum(layer_weights * wb + (p + i + 1) * kv_entry for i in steps),
        True,
    )
    low = tuple(
        Phase(f"low-level {ph.name}", ph.flops, ph.bytes, False)
        for ph in backbone_analytic(cfg, policy, wb).phases
    )
    return Analytic("MemER", (vision, prefill, decode, *low))


def analytic_workloads(cfg: PolicyConfig, weight_bytes: int = 2) -> dict[str, Analytic]:
    """The three workloads' (and the backbone's) phases at ``cfg``'s scale, modules on meta."""
    mcfg, ecfg = scaled_baselines(cfg)
    policy = T2MemPolicy(cfg, device="meta")
    modul = FrameSampModul(mcfg, cfg.norm_eps, device="meta")
    memer = QwenVL(ecfg, cfg.norm_eps, device="meta")
    wb = weight_bytes
    return {
        "t2mem": t2mem_analytic(cfg, policy, wb),
        "framesamp_modul": framesamp_analytic(cfg, mcfg, policy, modul, wb),
        "memer": memer_analytic(cfg, ecfg, policy, memer, wb),
        "backbone": backbone_analytic(cfg, policy, wb),
    }
