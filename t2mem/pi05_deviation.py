"""What T2Mem adds to pi0.5 at import, measured: memory on against memory off on one checkpoint.

``python -m t2mem.pi05_deviation`` imports the golden openpi pi0.5 (``t2mem.pi05_golden``: a tiny
random pi0.5 in openpi's layout, the checkpoint openpi's own implementation made the golden
figures with) with a fresh memory interface (16 interface tokens), and on the golden inputs and
noise prints, as max abs differences of the normalized actions (and relative to the largest
action):

  * memory off against openpi's pi0.5 (the proof of the import);
  * memory on (T2Mem at import: W0, gates tanh(alpha) = 0.01) against memory off, and each cause
    alone: the action tokens attending to the interface keys, their positions starting
    N + n_proprio later, the proprio token as a key;
  * the memory read itself: gates at 0.01 against gates closed (alpha = 0), and after writes of
    the observations against W0;
  * what Stage 1 trains to absorb this (``t2mem.plan`` of the reference config, paper recipe).

The causes alone are built from the policy's own pieces (``variant_context``: the same KV
cache, mask rule and RoPE as ``T2MemPolicy.denoise_context``, with parts left out or shifted);
``full`` with every part equals the memory-on policy's ``act`` (checked when run).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from t2mem import masks
from t2mem.blocks import fold_mask, kv_buffer
from t2mem.kernels.machine import cpu_info
from t2mem.memory import FastState
from t2mem.pi05_golden import GOLDEN_CASES, Golden, golden_figures, import_golden, load_golden, observations
from t2mem.policy import DenoiseContext, PrefixCache, T2MemPolicy


def variant_context(
    policy: T2MemPolicy,
    prefix: PrefixCache,
    iface_k: Sequence[torch.Tensor] | None,
    iface_v: Sequence[torch.Tensor] | None,
    state: torch.Tensor,
    *,
    proprio: bool,
    shift: int,
) -> DenoiseContext:
    """A denoise context with the interface keys (``iface_k``/``iface_v`` per layer, or None),
    the proprio token(s) or not, and the stream at positions length + shift + 0..S-1 (T2Mem:
    keys, proprio, shift N; pi0.5: none, none, 0)."""
    c = policy.cfg
    dev = prefix.valid.device
    b, p = prefix.valid.shape
    n = iface_k[0].shape[2] if iface_k is not None else 0
    n_proprio = c.proprio_tokens if proprio else 0
    stream = torch.cat(
        [masks.types(n_proprio, masks.PROPRIO, dev), masks.types(c.horizon, masks.ACTION, dev)]
    )
    s = stream.shape[0]
    k_types = torch.cat([masks.types(p, masks.PREFIX, dev), masks.types(n, masks.INTERFACE, dev), stream])
    k_valid = torch.cat([prefix.valid, prefix.valid.new_ones(b, n + s)], dim=1)
    mask = fold_mask(masks.block_mask(stream, k_types, k_valid), policy._groups(), policy.dtype)
    cos, sin = policy._rope(prefix.length[:, None] + shift + torch.arange(s, device=dev))
    extra_k = list(iface_k) if iface_k is not None else [None] * c.depth
    extra_v = list(iface_v) if iface_v is not None else [None] * c.depth
    k = [kv_buffer([pk] + ([ik] if ik is not None else []), s) for pk, ik in zip(prefix.k, extra_k)]
    v = [kv_buffer([pv] + ([iv] if iv is not None else []), s) for pv, iv in zip(prefix.v, extra_v)]
    tokens = policy.proprio_tokens(state) if proprio else prefix.k[0].new_zeros(b, 0, c.expert.width)
    return DenoiseContext(k, v, mask, cos, sin, tokens)


@dataclass(frozen=True)
class Deviation:
    name: str
    max_abs: float
    largest: float  # max |action| of the baseline it is measured against

    def line(self) -> str:
        return (
            f"{self.name:58s} {self.max_abs:.1e}  ({self.max_abs / self.largest:.1e} of the largest action)"
        )


def _dev(name: str, a: torch.Tensor, b: torch.Tensor) -> Deviation:
    return Deviation(name, float((a - b).abs().max()), float(b.abs().max()))


@torch.no_grad()
def deviations(golden: Golden, case: str, writes: int = 8, seed: int = 0) -> list[Deviation]:
    """Memory on against memory off and each cause alone, on the golden case's inputs and noise."""
    fmt = golden.meta["cases"][case]["discrete_state_input"]
    policy = import_golden(golden, discrete_state_input=fmt, memory="on", seed=seed)
    noise = golden.case(case)["noise"]
    obs = policy.prepare(observations(golden, case))
    b, n, n_proprio = obs.batch, policy.cfg.memory.num_tokens, policy.cfg.proprio_tokens
    w0 = policy.new_state(b)
    prefix = policy.encode_prefix(obs)
    iface = policy.run_interface(prefix, w0)

    def act(iface_kv, proprio: bool, shift: int) -> torch.Tensor:
        k, v = iface_kv if iface_kv is not None else (None, None)
        ctx = variant_context(policy, prefix, k, v, obs.state, proprio=proprio, shift=shift)
        return policy.sample(ctx, noise.clone())

    pi05 = act(None, False, 0)
    full = act((iface.k, iface.v), True, n)
    served_on = policy.act(obs, w0, noise=noise.clone()).normalized
    if not torch.equal(full, served_on):
        raise AssertionError(
            f"variant_context: T2Mem's context differs from act's ({(full - served_on).abs().max()})"
        )
    out = [
        _dev("T2Mem at import (memory on) vs pi0.5 (memory off)", full, pi05),
        _dev(
            f"  alone: action tokens attend to the {n} interface keys",
            act((iface.k, iface.v), False, 0),
            pi05,
        ),
        _dev(f"  alone: action positions start {n + n_proprio} later", act(None, False, n + n_proprio), pi05),
        _dev("  alone: the proprio token as a key", act(None, True, -n_proprio), pi05),
    ]
    alphas = [mem.alpha.detach().clone() for mem in policy.interface.memory]
    for mem in policy.interface.memory:
        mem.alpha.zero_()
    closed = policy.run_interface(prefix, w0)
    for mem, a in zip(policy.interface.memory, alphas):
        mem.alpha.copy_(a)
    out.append(
        _dev("memory read: gates tanh(alpha) 0.01 vs closed (W0)", full, act((closed.k, closed.v), True, n))
    )
    states: list[FastState] = w0
    for _ in range(writes):
        states = policy.observe(obs, states).states
    written = policy.act(obs, states, noise=noise.clone()).normalized
    out.append(_dev(f"memory read: after {writes} writes vs W0 (gates 0.01)", written, full))
    return out


def stage1_lines() -> list[str]:
    """What Stage 1 of the paper's recipe trains, at the reference size (meta device)."""
    from t2mem.config import get_config
    from t2mem.plan import plan
    from t2mem.train.groups import LABELS
    from t2mem.train.recipe import get_recipe

    stage = plan(get_config("reference"), get_recipe("paper"), ("1",))[0]
    lines = [f"Stage 1 (paper recipe, reference size) trains {stage.trainable_total:,} parameters:"]
    lines += [f"  {LABELS[g]}: {n:,}" for g, n in stage.trainable.items() if n]
    lines.append(f"  frozen: {stage.frozen:,} (the memory side trains in Stage 2A)")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m t2mem.pi05_deviation", description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--writes", type=int, default=8)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    golden = load_golden()
    s = golden.meta["sizes"]
    print(f"CPU: {cpu_info().summary()}; FP32, {args.threads} thread(s)")
    print(
        f"model: the golden tiny random pi0.5 (SigLIP {s['vision_width']} x {s['vision_depth']}, VLM "
        f"{s['vlm']['width']} x {s['vlm']['depth']}, expert {s['expert']['width']} x {s['expert']['depth']}, "
        f"horizon {s['action_horizon']}), imported with a fresh memory interface (seed 0); golden "
        f"inputs and noise, 2 observations per case; max abs difference of the normalized actions"
    )
    for case in GOLDEN_CASES:
        print(f"case {case!r}:")
        print(f"  {'memory off vs openpi pi0.5':58s} {golden_figures(golden, case).actions:.1e}")
        for d in deviations(golden, case, args.writes):
            print("  " + d.line())
    print("\n".join(stage1_lines()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
