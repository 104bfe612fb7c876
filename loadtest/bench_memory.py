"""Benchmark of the fast-weight memory at reference size: ``make bench-memory``.

Per episode (all 18 memory layers), FP32, 2 threads, B = 1, 8, 32, medians over repeats:

- read: R = f_W(Q) at every layer;
- served write: the write the server commits in place (``t2mem.kernels.dispatch``): the path a
  ``WritePlan`` measured at start-up serves at this B, the fused kernel or the torch form;
- fused: the fused CPU kernel (``t2mem.kernels.cpu_write``, all layers in one call); and the
  served write preceded by the K/V projections (biased 1024 -> 1024 projections, per-head
  RMSNorm, RoPE on K) of the policy's memory layer;
- torch: the closed form in torch (``t2mem.memory.write``, one call per layer), the reference
  and training path, in place;
- autograd: a plain per-head implementation of the same rule (a Python loop over heads,
  ``torch.autograd.grad`` for g, forward-mode AD for J_f g, the probe at a materialised
  W - q g, W - W0 formed explicitly), checked against the closed form before it is timed;
- copy: one copy of the 36.35 MiB episode state into a preallocated buffer.

Two sets are timed in alternating blocks of back-to-back calls within each B, so a change in
the machine's load moves their members alike and their ratios hold: the copy and the served
write (4 rounds of 10 calls, the first 5 of a block not counted: each timed warm, as in a loop
of its own), and the served write, the fused kernel and the torch form (3 rounds of 3 calls,
the first not counted). The other columns are timed one after another.

The floor (``t2mem.kernels.floor``): the write's FLOPs and bytes per episode, the FMA peak of
the threads measured by a register-only FMA probe at the kernel's vector width right after each
B's write (same load), and the copy bandwidth from the copy column; the floor is the larger of
compute and memory time.

It prints the CPU, the load average, the table, the floor and the targets: served write no
slower than the faster path at every B, within 10x of the copy (8x on AVX-512), the fused
kernel at least 2x faster than the torch form at B = 1, and the write within 3x of the floor.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable

import torch
import torch.autograd.forward_ad as fwad
import torch.nn.functional as F

from t2mem import memory
from t2mem.config import MemoryConfig, get_config
from t2mem.interface import MemoryLayer
from t2mem.kernels import cpu_write, dispatch, floor
from t2mem.kernels.machine import cpu_info
from t2mem.memory import FastState
from t2mem.runtime import tune_allocator


def autograd_write(state: FastState, init: FastState, k: torch.Tensor, v: torch.Tensor, rho: torch.Tensor):
    """The write rule done plainly with autograd, one head at a time (batched over episodes).

    Args: state fields [B,H,...], init [1,H,...], k, v [B,H,N,d], rho scalar.
    Returns: the new state (fields [B,H,...]) and beta [B,H].
    """
    bsz, heads, tokens, width = k.shape
    scale = 1.0 / (heads * tokens * width)
    new_heads, betas = [], []
    for h in range(heads):
        p = [t[:, h].detach().requires_grad_(True) for t in state]  # w1 [B,d,hid] ...
        p0 = [t[:, h] for t in init]
        kh, vh = k[:, h], v[:, h]  # [B,N,d]

        def f(w1, b1, w2, b2, x=kh):
            return F.gelu(x @ w1 + b1[:, None]) @ w2 + b2[:, None]  # [B,N,d]

        def head_loss(params, x=kh, y=vh):
            return ((f(*params, x=x) - y) ** 2).sum(dim=(-2, -1)) * scale  # [B]

        loss = head_loss(p)
        g = torch.autograd.grad(loss.sum(), p)
        with torch.no_grad():
            gsq = sum((t * t).flatten(1).sum(-1) for t in g)  # [B]
            with fwad.dual_level():
                duals = [fwad.make_dual(t.detach(), gt) for t, gt in zip(p, g)]
                jg = fwad.unpack_dual(f(*duals)).tangent  # J_f g [B,N,d]
            curv = 2.0 * (jg * jg).sum(dim=(-2, -1)) * scale
            q = (gsq / curv.clamp_min(1e-30)).clamp(1e-12, 1e3)
            shifted = [t - _rows(q, t) * gt for t, gt in zip(p, g)]
            b = (head_loss(shifted) - loss + gsq * q) / (q * q)
            ell = torch.where(b > 0, gsq / (2 * b).clamp_min(1e-30), q).clamp_max(1e3)
            eta = 0.5 * F.softplus(rho) * ell
            delta = [t - t0 for t, t0 in zip(p, p0)]
            dsq = sum((t * t).flatten(1).sum(-1) for t in delta)
            dot = sum((-gt * dt).flatten(1).sum(-1) for gt, dt in zip(g, delta))
            align = dot / (gsq.sqrt() * dsq.sqrt()).clamp_min(1e-12)
            err = f(*p) - vh
            rms_v = vh.pow(2).mean((-2, -1)).sqrt()
            r = (err.pow(2).mean((-2, -1)).sqrt() / rms_v.clamp_min(1e-8)).clamp(0, 1)
            n = 1 - align.clamp(0, 1)
            n = torch.where(dsq <= 1e-24, torch.ones_like(n), n)
            n = torch.where(gsq <= 1e-24, torch.zeros_like(n), n)
            z = n * (1 + r) / 2
            beta = 0.1 + 0.9 * (3 * z**2 - 2 * z**3)
            new_heads.append([t - _rows(beta * eta, t) * gt for t, gt in zip(p, g)])
            betas.append(beta)
    fields = [torch.stack([nh[i] for nh in new_heads], dim=1) for i in range(4)]
    return FastState(*fields), torch.stack(betas, dim=1)


def _rows(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """[B] -> [B,1,...] matching ``like``."""
    return x.reshape(-1, *([1] * (like.dim() - 1)))


def interleaved_medians_ms(
    fns: dict[str, Callable[[], object]], rounds: int, block: int = 10, settle: int = 5
) -> dict[str, float]:
    """Median ms of each function, timed in alternating blocks of ``block`` back-to-back calls.

    The first ``settle`` calls of a block are not counted: after the other function ran, a
    state-sized copy takes several repeats to reach its fastest (the caches fill back up), so
    each function is timed at its warm best, as in a loop of its own. Alternating the blocks
    means a change in the machine's load during the run moves both alike, and the ratio holds.
    """
    if not 0 <= settle < block:
        raise ValueError(f"settle: expected 0 <= settle < block ({block}), got {settle}")
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            for i in range(block):
                t0 = time.perf_counter()
                fn()
                if i >= settle:
                    times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(ts) * 1e3 for name, ts in times.items()}


def median_ms(fn: Callable[[], object], warmup: int, repeats: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def drifted_states(init: list[FastState], batch: int, gen: torch.Generator) -> list[FastState]:
    """Episode states that have moved away from W0, as after a few writes."""
    return [
        memory.expand_state(w0, batch).map(lambda t: t.add_(0.01 * torch.randn(t.shape, generator=gen)))
        for w0 in init
    ]


def run(batches: list[int], repeats: int, autograd_repeats: int, plan: dispatch.WritePlan) -> list[dict]:
    cfg, depth = _reference_memory()
    gen = torch.Generator().manual_seed(0)
    layers = [MemoryLayer(cfg) for _ in range(depth)]
    for layer in layers:
        layer.init_weights(gen)
    init = [layer.init_state().map(torch.Tensor.detach) for layer in layers]
    rhos = [layer.rho.detach() for layer in layers]
    mults = torch.stack([0.5 * F.softplus(r) for r in rhos])
    fused = cpu_write.available()
    pos = torch.arange(cfg.num_tokens)
    cos, sin = _rope(pos, cfg)
    episode_bytes = memory.state_nbytes(cfg.heads, cfg.head_dim, cfg.hidden, depth)
    src = torch.randn(episode_bytes // 4, generator=gen)
    dst = torch.empty_like(src)
    rows = []
    for batch in batches:
        states = drifted_states(init, batch, gen)
        u = torch.randn(batch, cfg.num_tokens, cfg.width, generator=gen)  # interface summary U
        with torch.no_grad():
            kv = [layer.bindings(u, cos, sin) for layer in layers]
        q = [torch.randn(batch, cfg.heads, cfg.num_tokens, cfg.head_dim, generator=gen) for _ in layers]
        _check_agreement(states[0], init[0], *kv[0], rhos[0])
        ks, vs = [k for k, _ in kv], [v for _, v in kv]

        def read_all(states=states, q=q):
            for st, qq in zip(states, q):
                memory.read(st, qq)

        def torch_write_all(states=states, kv=kv):
            for st, w0, (k, v), rho in zip(states, init, kv, rhos):
                memory.write(st, w0, k, v, rho, out=st)

        def fused_write_all(states=states, kv=kv):
            cpu_write.write_layers(states, init, [k for k, _ in kv], [v for _, v in kv], mults)

        def served_write_all(states=states, kv=kv):
            ks, vs = [k for k, _ in kv], [v for _, v in kv]
            dispatch.write_in_place(plan, states, init, ks, vs, rhos, adaptive=True, mask=None)

        def project_and_write_all(states=states, u=u):
            served_write_all(states, [layer.bindings(u, cos, sin) for layer in layers])

        def autograd_all(states=states, kv=kv):
            for st, w0, (k, v), rho in zip(states, init, kv, rhos):
                autograd_write(st, w0, k, v, rho)

        with torch.no_grad():
            if fused:
                _check_fused(states, init, ks, vs, rhos, mults)
            pair = interleaved_medians_ms(
                {"copy": lambda: dst.copy_(src), "served": served_write_all}, rounds=4
            )
            paths = {"served": served_write_all, "torch": torch_write_all}
            if fused:
                paths["fused"] = fused_write_all
            trio = interleaved_medians_ms(paths, rounds=3, block=3, settle=1)
            gflops = floor.fma_gflops(torch.get_num_threads())  # beside the write: same load
            row = {
                "batch": batch,
                "path": plan.path_for(batch),
                "read_ms": median_ms(read_all, 3, repeats) / batch,
                "write_ms": pair["served"] / batch,
                "served_ms": trio["served"] / batch,
                "fused_ms": trio["fused"] / batch if fused else None,
                "torch_write_ms": trio["torch"] / batch,
                "write_with_kv_ms": median_ms(project_and_write_all, 3, repeats) / batch,
                "copy_ms": pair["copy"],
                "fma_gflops": gflops,
            }
        row["autograd_write_ms"] = median_ms(autograd_all, 1, autograd_repeats) / batch
        row["autograd_over_write"] = row["autograd_write_ms"] / row["write_ms"]
        row["write_over_copy"] = row["write_ms"] / row["copy_ms"]
        row["torch_write_over_copy"] = row["torch_write_ms"] / row["copy_ms"]
        best = min(x for x in (row["fused_ms"], row["torch_write_ms"]) if x is not None)
        row["served_over_best"] = row["served_ms"] / best
        row["torch_over_fused"] = row["torch_write_ms"] / row["fused_ms"] if fused else None
        rows.append(row)
        print(_format_row(row), flush=True)
    return rows


def _reference_memory() -> tuple[MemoryConfig, int]:
    """The reference memory (16 heads of 64 -> 256 -> 64) and its number of layers (18)."""
    ref = get_config("reference")
    return ref.memory, ref.expert.depth


def _rope(pos: torch.Tensor, cfg: MemoryConfig) -> tuple[torch.Tensor, torch.Tensor]:
    from t2mem.blocks import rope_angles

    return rope_angles(pos, cfg.head_dim, cfg.rope_base)


def _check_agreement(state: FastState, init: FastState, k, v, rho) -> None:
    """The autograd baseline computes the same write as the closed form (FP32 tolerance)."""
    with torch.no_grad():
        want, stats = memory.write(state, init, k, v, rho)
    got, beta = autograd_write(state, init, k, v, rho)
    for name, a, b in zip(FastState._fields, got, want):
        err = ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()
        if not err < 1e-4:
            raise AssertionError(f"autograd baseline disagrees on {name}: relative error {err:.2e}")
    if not torch.allclose(beta, stats.beta, rtol=1e-3, atol=1e-4):
        raise AssertionError("autograd baseline disagrees on beta")


def _check_fused(states, init, ks, vs, rhos, mults) -> None:
    """The fused kernel commits the same write as the torch closed form (FP32 tolerance)."""
    want = [st.map(torch.clone) for st in states]
    for st, w0, k, v, rho in zip(want, init, ks, vs, rhos):
        memory.write(st, w0, k, v, rho, out=st)
    got = [st.map(torch.clone) for st in states]
    cpu_write.write_layers(got, init, ks, vs, mults)
    for before, a, b in zip(states, got, want):
        for name, x, y, x0 in zip(FastState._fields, a, b, before):
            err = (((x - x0) - (y - x0)).abs().max() / (y - x0).abs().max().clamp_min(1e-30)).item()
            if not err < 1e-3:
                raise AssertionError(f"fused write disagrees on {name}: relative error {err:.2e}")


HEADER = (
    f"{'B':>3} | {'served':>7} | {'path':>5} | {'fused':>7} | {'torch':>7} | {'copy':>6} | {'read':>7} |"
    f" {'served+K/V':>10} | {'autograd':>9} | {'served/copy':>11} | {'torch/fused':>11} |"
    f" {'autograd/served':>15}"
)


def _x(v: float | None, width: int) -> str:
    return f"{'-':>{width}}" if v is None else f"{v:>{width - 1}.2f}x"


def _format_row(r: dict) -> str:
    fused = f"{'-':>7}" if r["fused_ms"] is None else f"{r['fused_ms']:>7.2f}"
    return (
        f"{r['batch']:>3} | {r['write_ms']:>7.2f} | {r['path']:>5} | {fused} | {r['torch_write_ms']:>7.2f} |"
        f" {r['copy_ms']:>6.2f} | {r['read_ms']:>7.2f} | {r['write_with_kv_ms']:>10.2f} |"
        f" {r['autograd_write_ms']:>9.2f} | {_x(r['write_over_copy'], 11)} |"
        f" {_x(r['torch_over_fused'], 11)} |"
        f" {_x(r['autograd_over_write'], 15)}"
    )


def floor_rows(rows: list[dict], state_bytes: int, flops: int) -> list[dict]:
    """Per B: the floor (per episode, from the row's copy and FMA peak, both measured beside
    its write) and the served write's multiple of it."""
    out = []
    for r in rows:
        gflops = r["fma_gflops"]
        gbps = 2 * state_bytes / (r["copy_ms"] * 1e-3) / 1e9  # the copy reads and writes the state
        f = floor.Floor(flops, floor.write_bytes(state_bytes, r["batch"]), gflops, gbps)
        out.append(
            {
                "batch": r["batch"],
                "compute_ms": f.compute_ms,
                "memory_ms": f.memory_ms,
                "floor_ms": f.ms,
                "copy_gbps": gbps,
                "fma_gflops": gflops,
                "write_over_floor": r["write_ms"] / f.ms,
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--autograd-repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fused-write", default=None, help="auto|on|off (default $T2MEM_FUSED_WRITE, else auto)")
    ap.add_argument("--json", type=str, default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    try:
        mode = dispatch.parse_mode(args.fused_write, "--fused-write") if args.fused_write else None
    except ValueError as err:
        ap.error(str(err))
    torch.set_num_threads(args.threads)
    allocator = tune_allocator()
    cfg, depth = _reference_memory()
    state_bytes = memory.state_nbytes(cfg.heads, cfg.head_dim, cfg.hidden, depth)
    flops = floor.write_flops(depth, cfg.heads, cfg.num_tokens, cfg.head_dim, cfg.hidden)
    load_before = os.getloadavg()
    print(f"CPU: {cpu_info().summary()}; load average {_load(load_before)}")
    print(
        f"fast-weight memory, reference size: {depth} layers x {cfg.heads} heads x "
        f"{cfg.head_dim}->{cfg.hidden}->{cfg.head_dim}, {cfg.num_tokens} tokens, FP32, "
        f"{state_bytes / 2**20:.2f} MiB per episode; threads={torch.get_num_threads()}; "
        f"allocator: {allocator}"
    )
    gen = torch.Generator().manual_seed(1)
    plan_layers = [MemoryLayer(cfg) for _ in range(depth)]
    for layer in plan_layers:
        layer.init_weights(gen)
    init = [layer.init_state().map(torch.Tensor.detach) for layer in plan_layers]
    rho = torch.stack([layer.rho.detach() for layer in plan_layers])
    t0 = time.perf_counter()
    with torch.no_grad():
        plan = dispatch.plan_writes(
            init, rho, cfg.num_tokens, mode=mode, max_batch=max(args.batches), budget_s=30.0
        )
    print(f"served write (plan measured in {time.perf_counter() - t0:.1f} s): {plan.summary()}")
    print("median ms per episode (all layers)")
    print(HEADER)
    rows = run(args.batches, args.repeats, args.autograd_repeats, plan)
    floors = floor_rows(rows, state_bytes, flops)
    lanes = cpu_write.native().lanes if cpu_write.available() else "?"
    print(
        f"floor: {flops / 1e9:.3f} GFLOP and {state_bytes / 2**20:.2f} MiB of state per episode; "
        f"FMA peak on {torch.get_num_threads()} threads measured beside each B's write (fma_probe.c: 12 "
        f"register-only FMA chains per thread at {lanes} lanes, best of 3); bytes per episode "
        f"(2 + 1/B) x state at the copy's bandwidth"
    )
    for f in floors:
        print(
            f"  B={f['batch']:<3} compute {f['compute_ms']:.2f} ms ({f['fma_gflops']:.1f} GFLOP/s), "
            f"memory {f['memory_ms']:.2f} ms "
            f"(copy {f['copy_gbps']:.1f} GB/s) -> floor {f['floor_ms']:.2f} ms; "
            f"served write {f['write_over_floor']:.2f}x the floor"
        )
    avx512 = cpu_info().isa == "avx512f"
    by_b = {r["batch"]: r for r in rows}
    print("targets:")
    for r in rows:
        print(
            f"  B={r['batch']:<3} served {r['served_ms']:.2f} ms vs the faster path: "
            f"{r['served_over_best']:.2f}x (target <= 1x, noise aside)"
        )
    worst = max(r["write_over_copy"] for r in rows)
    print(f"  served write/copy, worst over B = {worst:.2f}x (target <= {8 if avx512 else 10}x)")
    if 1 in by_b and by_b[1]["torch_over_fused"] is not None:
        print(f"  B=1  torch/fused = {by_b[1]['torch_over_fused']:.2f}x (target >= 2x)")
    print(
        f"  served write/floor, worst over B = {max(f['write_over_floor'] for f in floors):.2f}x "
        "(target <= 3x)"
    )
    load_after = os.getloadavg()
    print(f"load average at the end {_load(load_after)}")
    if args.json:
        with open(args.json, "w") as fh:
            report = {
                "rows": rows,
                "floor": floors,
                "flops_per_episode": flops,
                "state_bytes": state_bytes,
                "allocator": allocator,
                "threads": torch.get_num_threads(),
                "plan": plan.as_dict(),
                "cpu": cpu_info().summary(),
                "load_average": [load_before, load_after],
            }
            json.dump(report, fh, indent=2)
    return 0


def _load(avg: tuple[float, float, float]) -> str:
    return " ".join(f"{x:.2f}" for x in avg)


if __name__ == "__main__":
    raise SystemExit(main())
