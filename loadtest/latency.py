"""The paper's latency comparison (Inference Efficiency, Appendix E), in process at batch 1.

    python loadtest/profile.py [--scale small] [--device cpu|cuda] [--dtype auto|float32|bfloat16]
                               [--quick] [--out out/profile] [--threads 1] [--denoise-graphs off]

Three workloads at the same scale, precision and backbone sizes (``t2mem_loadtest.workloads``; shapes
and their scaling in ``t2mem.baselines.scaling``), random weights:

    T2Mem            ``T2MemPolicy.act`` with its scheduled write, then ``commit_write`` (in place,
                     as the server commits it)
    FrameSamp+Modul  the pi0.5 backbone + 512 memory tokens read by a memory cross-attention
                     that modulates the pre-FFN norm of every action-expert layer at every
                     Euler step (``t2mem.baselines.framesamp``)
    MemER            a Qwen3-VL-4B-shaped high-level model over 8 recent images + 8 keyframes,
                     64 greedy tokens with a KV cache (``t2mem.baselines.memer``), then the pi0.5
                     low-level policy (``t2mem.baselines.backbone``)

Protocol (Appendix E): T2Mem and FrameSamp+Modul 3 warm-up calls and 30 measurements, MemER's
high-level model 3 and 20, its low-level policy 4 and 30; the memory-free backbone that
FrameSamp+Modul is set against 3 and 30. The calls run round-robin (one call of each workload
per round), so that every workload sees the same machine load; the device is synchronized
before and after every call. Initialization, compilation (none), RPC, simulation and action
execution are outside the timed calls: inputs are prepared once beforehand.

Memory-only latency, the latency the memory adds over the memory-free policy:

    T2Mem            interface + reads + write: the policy's device-synchronized ``interface``
                     stage (interface tokens through the expert layers, memory reads, fusion,
                     write bindings) + its ``write`` stage, per call
    FrameSamp+Modul  end-to-end minus the memory-free backbone (the same weights without the
                     modulation) timed in the same round, per round
    MemER            the high-level model's call (vision encoder, prefill, 64-token decode)

End-to-end latency: T2Mem act + write; FrameSamp+Modul one call; MemER high level + low level
(their sum's distribution is that of every pair of a high-level and a low-level measurement).
Medians with p10-p90; ratios are baseline / T2Mem of the medians. Beside the measurements it
prints the analytic FLOPs and bytes of each workload (``t2mem_loadtest.flops``) at reference scale
(BF16 weights, as MemER ran in the paper; FP32 fast state) and at the run's scale and dtype.

``--dtype auto`` (the default): BF16 weights on CUDA (the paper's reference setting; W0, rho and
the fast state stay FP32), FP32 on a CPU. ``--denoise-graphs`` sets T²Mem's denoise loop
(``t2mem.graphs``); the default, off, runs it as the baselines run theirs (no CUDA graphs), so
that the comparison is like for like.

Outputs in ``--out``: profile.md (the printed tables), profile.json, profile.png (memory-only
and end-to-end, log scale). On a CPU ``--threads`` defaults to 1: on a shared machine a
descheduled second OpenMP thread stalls every op at its barrier (see ``t2mem.testing``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from t2mem.config import get_config, names
from t2mem.graphs import install as install_denoiser
from t2mem.runtime import available_bytes, require_device, tune_allocator
from t2mem.timing import synchronize
from t2mem_loadtest.flops import A5000_BYTES_S, A5000_FLOPS, Analytic, analytic_workloads
from t2mem_loadtest.stats import format_load, load_average, pairwise_sums, summary
from t2mem_loadtest.workloads import build_workloads, model_bytes

WORKLOADS = ("t2mem", "framesamp_modul", "memer")
LABELS = {
    "t2mem": "T²Mem",
    "framesamp_modul": "FrameSamp+Modul",
    "memer": "MemER",
    "backbone": "π0.5 (no memory)",
}
PAPER = {"framesamp_modul": 3.0, "memer": 69.2}  # T2Mem's speed-up in the paper (RTX A5000)
DEFINITIONS = {
    "t2mem": (
        "interface + reads + write stages (device-synchronized stage timings of act and commit_write)",
        "act (prefix, interface, denoise) + the committed write",
    ),
    "framesamp_modul": (
        "end-to-end minus the memory-free backbone timed in the same round "
        "(memory tokens, their K/V, the modulation at every Euler step)",
        "one call: prefix, memory, modulated Euler steps",
    ),
    "memer": (
        "the high-level model: vision encoder on 8 + 8 images, prefill, 64 greedy tokens (KV cache)",
        "high level + low-level pi0.5 (all pairs of a high-level and a low-level measurement)",
    ),
}
# (warm-up, measurements) of the paper's protocol and of --quick
PROTOCOL = {
    "t2mem": (3, 30),
    "framesamp": (3, 30),
    "backbone": (3, 30),
    "memer_high": (3, 20),
    "memer_low": (4, 30),
}
QUICK = {name: (1, 3) for name in PROTOCOL}


@dataclass
class Timed:
    """One workload's call and its measurements (ms)."""

    name: str
    warmup: int
    iters: int
    call: Callable[[], dict[str, float] | None]
    wall_ms: list[float] = field(default_factory=list)
    stages: list[dict[str, float]] = field(default_factory=list)


def run_round_robin(tasks: list[Timed], device: torch.device, progress: bool = True) -> None:
    """Round r runs one call of every task that still has calls left; calls past the task's
    warm-up are recorded. The device is synchronized before and after each call."""
    rounds = max(t.warmup + t.iters for t in tasks)
    total = sum(t.warmup + t.iters for t in tasks)
    disable = None if progress else True  # None: shown when stderr is a terminal
    with tqdm(total=total, desc="profile", unit="call", disable=disable, file=sys.stderr) as bar:
        for r in range(rounds):
            for t in tasks:
                if r >= t.warmup + t.iters:
                    continue
                bar.set_postfix_str(t.name)
                synchronize(device)
                t0 = time.perf_counter()
                stages = t.call()
                synchronize(device)
                ms = (time.perf_counter() - t0) * 1e3
                if r >= t.warmup:
                    t.wall_ms.append(ms)
                    if stages is not None:
                        t.stages.append(stages)
                bar.update(1)


def _paired_differences(a: list[float], b: list[float]) -> list[float]:
    return [x - y for x, y in zip(a, b)]


def results(tasks: dict[str, Timed]) -> dict[str, Any]:
    """The measured figures of every workload: summaries, stage splits, definitions."""
    t2, fs, bb = tasks["t2mem"], tasks["framesamp"], tasks["backbone"]
    high, low = tasks["memer_high"], tasks["memer_low"]
    t2_memory = [s["interface"] + s["write"] for s in t2.stages]
    out: dict[str, Any] = {
        "t2mem": {
            "memory_only": summary(t2_memory),
            "end_to_end": summary(t2.wall_ms),
            "stages": {k: summary([s[k] for s in t2.stages]) for k in t2.stages[0]},
            "end_to_end_minus_backbone": summary(_paired_differences(t2.wall_ms, bb.wall_ms)),
        },
        "framesamp_modul": {
            "memory_only": summary(_paired_differences(fs.wall_ms, bb.wall_ms)),
            "end_to_end": summary(fs.wall_ms),
            "backbone": summary(bb.wall_ms),
        },
        "memer": {
            "memory_only": summary(high.wall_ms),
            "end_to_end": summary(pairwise_sums(high.wall_ms, low.wall_ms)),
            "high_level": summary(high.wall_ms),
            "low_level": summary(low.wall_ms),
        },
    }
    for name, (mem, e2e) in DEFINITIONS.items():
        out[name]["definition"] = {"memory_only": mem, "end_to_end": e2e}
    return out


def ratios(measured: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Baseline median / T2Mem median, memory-only and end-to-end."""
    out: dict[str, dict[str, float]] = {}
    for kind in ("memory_only", "end_to_end"):
        base = measured["t2mem"][kind]["median_ms"]
        out[kind] = {w: measured[w][kind]["median_ms"] / base for w in WORKLOADS[1:]}
    return out


def analytic_dict(workloads: dict[str, Analytic]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, a in workloads.items():
        entry: dict[str, Any] = {}
        for kind, memory_only in (("memory_only", True), ("end_to_end", False)):
            f, b, s = a.total(memory_only)
            entry[kind] = {"gflop": f / 1e9, "gbytes": b / 1e9, "roofline_ms": s * 1e3}
        entry["phases"] = [
            {"name": p.name, "gflop": p.flops / 1e9, "gbytes": p.bytes / 1e9, "memory": p.memory}
            for p in a.phases
        ]
        out[name] = entry
    t2 = out["t2mem"]
    out["ratios"] = {
        kind: {
            w: {q: out[w][kind][q] / t2[kind][q] for q in ("gflop", "gbytes", "roofline_ms")}
            for w in WORKLOADS[1:]
        }
        for kind in ("memory_only", "end_to_end")
    }
    return out


# ---------------------------------------------------------------------------------------------
# Report


def _cell(s: dict[str, float]) -> str:
    return f"{s['median_ms']:,.2f} [{s['p10_ms']:,.2f} – {s['p90_ms']:,.2f}]"


def measured_table(measured: dict[str, Any], rat: dict[str, dict[str, float]]) -> list[str]:
    lines = [
        "| workload | memory-only ms, median [p10 – p90] | end-to-end ms, median [p10 – p90] "
        "| memory share |",
        "|---|---:|---:|---:|",
    ]
    for w in WORKLOADS:
        m, e = measured[w]["memory_only"], measured[w]["end_to_end"]
        share = 100 * m["median_ms"] / e["median_ms"]
        lines.append(f"| {LABELS[w]} | {_cell(m)} | {_cell(e)} | {share:.1f}% |")
    lines += [
        "",
        "| T²Mem speed-up (baseline / T²Mem, medians) | memory-only | end-to-end | paper, RTX A5000 |",
        "|---|---:|---:|---:|",
    ]
    for w in WORKLOADS[1:]:
        lines.append(
            f"| vs {LABELS[w]} | {rat['memory_only'][w]:.2f}× | {rat['end_to_end'][w]:.2f}× "
            f"| {PAPER[w]:.1f}× |"
        )
    return lines


def stage_lines(measured: dict[str, Any]) -> list[str]:
    t2 = measured["t2mem"]
    stages = ", ".join(f"{k} {v['median_ms']:.2f}" for k, v in t2["stages"].items())
    fs, me = measured["framesamp_modul"], measured["memer"]
    return [
        f"- T²Mem stages (median ms): {stages}; end-to-end minus the backbone, same round: "
        f"{t2['end_to_end_minus_backbone']['median_ms']:.2f} ms",
        f"- FrameSamp+Modul: backbone alone {_cell(fs['backbone'])} ms; its memory-only figure is the "
        "per-round difference of two timings (with and without the memory), so its spread can go "
        "below zero on a noisy machine",
        f"- MemER: high level {_cell(me['high_level'])} ms, low level {_cell(me['low_level'])} ms",
    ]


def analytic_table(a: dict[str, Any], title: str) -> list[str]:
    lines = [
        f"**{title}**",
        "",
        "| workload | memory-only GFLOP | memory-only GB | memory-only roofline ms "
        "| end-to-end GFLOP | end-to-end GB | end-to-end roofline ms |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for w in (*WORKLOADS, "backbone"):
        m, e = a[w]["memory_only"], a[w]["end_to_end"]
        if w == "backbone":
            mem = "– | – | –"
        else:
            mem = f"{m['gflop']:,.2f} | {m['gbytes']:,.3f} | {m['roofline_ms']:,.3f}"
        lines.append(
            f"| {LABELS[w]} | {mem} | {e['gflop']:,.1f} | {e['gbytes']:,.2f} | {e['roofline_ms']:,.2f} |"
        )
    for w in WORKLOADS[1:]:
        rm, re_ = a["ratios"]["memory_only"][w], a["ratios"]["end_to_end"][w]
        lines.append(
            f"| {LABELS[w]} / T²Mem | {rm['gflop']:.1f}× | {rm['gbytes']:.1f}× | {rm['roofline_ms']:.1f}× "
            f"| {re_['gflop']:.2f}× | {re_['gbytes']:.2f}× | {re_['roofline_ms']:.2f}× |"
        )
    return lines


def report(data: dict[str, Any]) -> str:
    env = data["environment"]
    lines = [
        f"# Latency comparison: scale `{data['scale']}`, {data['dtype']}, {env['device_name']}",
        "",
        f"torch {env['torch']}, {env['threads']} intra-op thread(s); {env['allocator']}; batch 1; "
        f"T²Mem denoise loop: {data.get('denoise', {}).get('summary', 'eager, unpadded')}; "
        f"protocol {'quick' if data['quick'] else 'paper'} (warm-up, measurements): "
        + ", ".join(f"{k} {w}+{n}" for k, (w, n) in data["protocol"].items()),
        "",
        f"load average before {format_load(env['load_before'])}; after {format_load(env['load_after'])}",
        "",
        *measured_table(data["measured"], data["ratios"]),
        "",
        *stage_lines(data["measured"]),
        "",
        "Memory-only latency:",
        *(f"- {LABELS[w]}: {data['measured'][w]['definition']['memory_only']}" for w in WORKLOADS),
        "",
        "End-to-end latency:",
        *(f"- {LABELS[w]}: {data['measured'][w]['definition']['end_to_end']}" for w in WORKLOADS),
        "",
        "## Analytic FLOPs and bytes moved (matmul/attention FLOPs; minimal weight, cache and state traffic)",
        "",
        f"Roofline: max(FLOPs / {A5000_FLOPS / 1e12:.1f} TFLOP/s, bytes / {A5000_BYTES_S / 1e9:.0f} GB/s), "
        "a nominal RTX A5000, launch overheads ignored (a lower bound).",
        "",
        *analytic_table(data["analytic"]["reference"], "reference scale, BF16 weights, FP32 fast state"),
    ]
    if data["scale"] != "reference":
        lines += [
            "",
            *analytic_table(data["analytic"][data["scale"]], f"{data['scale']} scale, {data['dtype']}"),
        ]
    return "\n".join(lines) + "\n"


def plot(data: dict[str, Any], path: Path) -> None:
    """Two panels like the paper's figure: memory-only and end-to-end latency, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    colors = ("#2b8cbe", "#fdae6b", "#bdbdbd")
    for ax, (kind, title) in zip(
        axes, (("memory_only", "Memory-only latency"), ("end_to_end", "End-to-end latency"))
    ):
        stats = [data["measured"][w][kind] for w in WORKLOADS]
        med = [max(s["median_ms"], 1e-3) for s in stats]
        low = [max(m - max(s["p10_ms"], 1e-3), 0.0) for m, s in zip(med, stats)]
        high = [max(s["p90_ms"] - m, 0.0) for m, s in zip(med, stats)]
        ax.bar(range(3), med, yerr=[low, high], color=colors, capsize=4)
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xticks(range(3), [LABELS[w] for w in WORKLOADS])
        ax.set_ylabel("ms (median, p10–p90)")
        ax.set_title(title)
        for i, (m, s) in enumerate(zip(med, stats)):
            note = f"{m:,.1f} ms" if i == 0 else f"{m:,.1f} ms ({m / med[0]:.1f}×)"
            top = max(m, s["p90_ms"])
            ax.annotate(note, (i, top), textcoords="offset points", xytext=(0, 5), ha="center", fontsize=8)
        ax.margins(y=0.25)
    fig.suptitle(f"scale {data['scale']}, {data['dtype']}, {data['environment']['device_name']}, batch 1")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# CLI


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="loadtest/profile.py", description=__doc__.split("\n")[0])
    p.add_argument("--scale", choices=names(), default="small")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument(
        "--dtype",
        choices=("auto", "float32", "bfloat16"),
        default="auto",
        help="weights (W0, rho and the fast state stay FP32); auto: bfloat16 on CUDA, float32 on a CPU",
    )
    p.add_argument(
        "--denoise-graphs",
        choices=("off", "eager", "graph"),
        default="off",
        help="T2Mem's denoise loop: off (as the baselines' loops, the paper's protocol), eager "
        "(padded batch buckets), graph (one CUDA graph per bucket, captured before timing; CUDA only)",
    )
    p.add_argument("--quick", action="store_true", help="1 warm-up call and 3 measurements per workload")
    p.add_argument("--out", type=Path, default=Path("out/profile"))
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress bar (shown on a terminal)")
    args = p.parse_args(argv)
    if (why := require_device(args.device)) is not None:
        p.error(why)
    if args.threads < 1:
        p.error("--threads: expected >= 1")
    if args.denoise_graphs == "graph" and args.device != "cuda":
        p.error("--denoise-graphs graph: CUDA graphs need --device cuda")
    if args.dtype == "auto":
        args.dtype = "bfloat16" if args.device == "cuda" else "float32"
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    allocator = tune_allocator()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    cfg = get_config(args.scale)
    need = int(model_bytes(cfg, dtype) * 1.2) + (1 << 30)
    free = available_bytes(device)
    if need > free:
        print(
            f"profile: scale {args.scale} in {args.dtype} needs about {need / 2**30:.1f} GiB on {device}; "
            f"{free / 2**30:.1f} GiB available",
            file=sys.stderr,
        )
        return 2
    device_name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"CPU ({args.threads} thread{'s' if args.threads > 1 else ''})"
    )
    load_before = load_average()
    print(
        f"profile: building the {args.scale} workloads on {device} ({args.dtype}) ...",
        file=sys.stderr,
        flush=True,
    )
    w = build_workloads(args.scale, device, dtype, args.seed)
    denoiser = install_denoiser(w.policy, args.denoise_graphs, (1,))
    denoise_note = denoiser.summary() if denoiser is not None else "eager, unpadded"
    protocol = QUICK if args.quick else PROTOCOL
    calls = {
        "t2mem": w.t2mem,
        "framesamp": w.framesamp,
        "backbone": w.backbone,
        "memer_high": w.memer_high,
        "memer_low": w.memer_low,
    }
    tasks = {name: Timed(name, *protocol[name], call) for name, call in calls.items()}
    run_round_robin(list(tasks.values()), device, progress=not args.no_progress)
    measured = results(tasks)
    itemsize = torch.empty((), dtype=dtype).element_size()
    analytic = {"reference": analytic_dict(analytic_workloads(get_config("reference"), weight_bytes=2))}
    if args.scale != "reference":
        analytic[args.scale] = analytic_dict(analytic_workloads(cfg, weight_bytes=itemsize))
    data = {
        "scale": args.scale,
        "dtype": args.dtype,
        "quick": args.quick,
        "denoise": {"mode": args.denoise_graphs, "summary": denoise_note},
        "protocol": protocol,
        "environment": {
            "device": str(device),
            "device_name": device_name,
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "allocator": allocator,
            "load_before": load_before,
            "load_after": load_average(),
        },
        "shapes": {
            "policy": cfg.to_dict(),
            "framesamp_modul": asdict(w.modul_cfg),
            "memer": asdict(w.memer_cfg),
        },
        "measured": measured,
        "samples_ms": {name: t.wall_ms for name, t in tasks.items()},
        "ratios": ratios(measured),
        "paper": {"speedup": PAPER, "device": "RTX A5000"},
        "analytic": analytic,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    text = report(data)
    (args.out / "profile.md").write_text(text)
    (args.out / "profile.json").write_text(json.dumps(_finite(data), indent=2) + "\n")
    plot(data, args.out / "profile.png")
    print(text)
    print(f"wrote {args.out / 'profile.md'}, profile.json, profile.png", file=sys.stderr)
    return 0


def _finite(value: Any) -> Any:
    """NaN / inf -> None, so that the JSON is standard."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


if __name__ == "__main__":
    sys.exit(main())
