"""Per-stage latency of the policy at batch 1: ``python -m t2mem_loadtest.bench_policy``
(``make bench-policy``).

For each config (tiny, small, reference where it fits) it times one ``act`` with its write
committed afterwards and one ``observe``, stage by stage (prefix, interface + reads, denoise,
write; device-synchronized), after warm-up, and prints medians in ms, the share of the memory
(interface + reads + write) in an act's latency, and the memory reads and writes alone
(the 18 / depth ``t2mem.memory`` calls timed in isolation on the same states).

CPU: FP32 with ``torch.set_num_threads(--threads)`` (2 by default). GPU (when available):
FP32 for tiny/small and BF16 weights for reference (W0 stays FP32). ``reference`` is skipped
with a printed reason when its weights do not fit in the available memory.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

from t2mem import memory
from t2mem.config import get_config
from t2mem.policy import T2MemPolicy
from t2mem.runtime import available_bytes, build_policy, tune_allocator
from t2mem.testing import random_observation
from t2mem.timing import synchronize

ACT_STAGES = ("prefix", "interface", "denoise", "write")
OBSERVE_STAGES = ("prefix", "interface", "write")


def _name(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def _median_stages(runs: list[dict[str, float]], stages: tuple[str, ...]) -> dict[str, float]:
    return {s: statistics.median(r[s] for r in runs) for s in stages}


def bench_config(name: str, device: torch.device, dtype: torch.dtype, warmup: int, iters: int) -> str:
    cfg = get_config(name)
    t0 = time.perf_counter()
    policy = build_policy(name, device, dtype)
    build_s = time.perf_counter() - t0
    n_params = sum(p.numel() for p in policy.parameters())
    rng = np.random.default_rng(0)
    obs = policy.prepare([random_observation(cfg, rng, "put the red cube in the drawer")])
    noise = policy.make_noise(1, torch.Generator(device=device).manual_seed(0))
    states = policy.new_state(1)
    states = policy.observe(obs, states).states  # not W0: a realistic state

    acts, observes, act_wall = [], [], []
    for i in range(warmup + iters):
        synchronize(device)
        t = time.perf_counter()
        r = policy.act(obs, states, noise=noise, write=True, sync=True)
        synchronize(device)
        wall = (time.perf_counter() - t) * 1e3
        w = policy.commit_write(r.pending, sync=True)
        o = policy.observe(obs, states, sync=True)
        if i >= warmup:
            acts.append({**r.timings, **w.timings})
            act_wall.append(wall)
            observes.append(o.timings)

    # The memory calls alone: reads and writes of every layer with bindings of the right shape.
    m = cfg.memory
    g = torch.Generator(device=device).manual_seed(1)
    q, k, v = (
        torch.randn(1, m.heads, m.num_tokens, m.head_dim, generator=g, device=device) for _ in range(3)
    )
    reads, writes = [], []
    with torch.no_grad():
        for i in range(warmup + iters):
            synchronize(device)
            t = time.perf_counter()
            for s in states:
                memory.read(s, q)
            synchronize(device)
            t1 = time.perf_counter()
            policy.apply_write(states, [k] * cfg.depth, [v] * cfg.depth, None)
            synchronize(device)
            if i >= warmup:
                reads.append((t1 - t) * 1e3)
                writes.append((time.perf_counter() - t1) * 1e3)

    a = _median_stages(acts, ACT_STAGES)
    ob = _median_stages(observes, OBSERVE_STAGES)
    act_total = a["prefix"] + a["interface"] + a["denoise"]
    with_write = act_total + a["write"]
    read_ms, write_ms = statistics.median(reads), statistics.median(writes)
    share = 100 * a["interface"] / act_total
    share_w = 100 * (a["interface"] + a["write"]) / with_write
    lines = [
        f"== {name}: {n_params / 1e6:,.1f}M parameters, {_name(dtype)} weights on {device}, "
        f"{cfg.image_tokens} image tokens ({len(cfg.cameras)} cameras x {cfg.vision.tokens_per_image}), "
        f"prefix {cfg.prefix_len} tokens, {cfg.depth} layers, {cfg.num_steps} Euler steps",
        f"   (built in {build_s:.1f} s; medians of {iters} after {warmup} warm-up)",
        f"  {'ms':<10}" + "".join(f"{s:>12}" for s in ACT_STAGES) + f"{'total':>12}",
        f"  {'act':<10}" + "".join(f"{a[s]:>12.2f}" for s in ACT_STAGES) + f"{with_write:>12.2f}",
        f"  {'observe':<10}"
        + "".join(f"{ob[s]:>12.2f}" if s in ob else f"{'-':>12}" for s in ACT_STAGES)
        + f"{sum(ob.values()):>12.2f}",
        f"  act without its write: {act_total:.2f} ms (wall {statistics.median(act_wall):.2f} ms); "
        f"the write, committed after the reply: {a['write']:.2f} ms",
        f"  memory share of an act: interface + reads {share:.1f}% of the reply; "
        f"interface + reads + write {share_w:.1f}% of act + write",
        f"  memory calls alone: {cfg.depth} reads {read_ms:.2f} ms ({100 * read_ms / with_write:.2f}%), "
        f"{cfg.depth} writes {write_ms:.2f} ms ({100 * write_ms / with_write:.2f}%) of act + write",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.bench_policy", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--configs", default="tiny,small,reference")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--reference-warmup", type=int, default=1)
    parser.add_argument("--reference-iters", type=int, default=3)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    allocator = tune_allocator()
    device = torch.device(args.device)
    where = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"CPU, {torch.get_num_threads()} threads"
    )
    print(f"t2mem policy latency at batch 1 on {where} (torch {torch.__version__}; {allocator})")
    for name in args.configs.split(","):
        dtype = torch.bfloat16 if (name == "reference" and device.type == "cuda") else torch.float32
        warmup, iters = (
            (args.reference_warmup, args.reference_iters)
            if name == "reference"
            else (args.warmup, args.iters)
        )
        if name == "reference":
            cfg = get_config(name)
            n = sum(p.numel() for p in T2MemPolicy(cfg, device="meta").parameters())
            need = int(n * (2 if dtype == torch.bfloat16 else 4) * 1.15) + (2 << 30)
            free = available_bytes(device)
            if need > free:
                print(
                    f"== reference: skipped: its {n / 1e9:.2f}B {_name(dtype)} weights need about "
                    f"{need / 2**30:.1f} GiB with activations; {free / 2**30:.1f} GiB available on {device}"
                )
                continue
        print(bench_config(name, device, dtype, warmup, iters), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
