"""Tables (markdown, JSON) and figures of an evaluation, and the training-curve figure.

Success rates pool all episodes of a condition over the evaluation seeds; the interval is the
95% Wilson score interval of the pooled rate; per-seed rates are listed beside it.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from t2mem_evaluation.conditions import CONDITIONS, SANITY, Outcome

NO_SUCCESS_NOTE = "no success evaluated during this run\n(python -m t2mem_evaluation.watch --run RUN)"
LABELS = {
    "normal": "normal (demo memory)",
    "no_writes": "writes disabled from reset",
    "conflict": "conflicting donor memory",
    "empty": "empty memory (W0)",
    "prefix_all": "prefix writes only: all",
    "prefix_pre": "prefix writes only: before occlusion",
    "prefix_post": "prefix writes only: after occlusion",
    "no_exec_writes": "prefix writes only, execution writes disabled",
    "view": "sanity: binding in view at step 0, no writes",
    "pi05": "\u03c00.5 (no memory), same checkpoint",
}


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 0.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def outcome_kind(o: Outcome) -> str:
    if o.success:
        return "success"
    if o.reason.startswith("lifted wrong cup"):
        return "wrong cup"
    return "step limit" if o.reason == "step limit reached" else (o.reason or "other")


def summarize(outcomes: Sequence[Outcome]) -> dict[str, dict[str, Any]]:
    """Per condition: successes, episodes, pooled rate, Wilson 95% CI, per-seed rates, outcome kinds."""
    out: dict[str, dict[str, Any]] = {}
    order = [c for c in CONDITIONS + SANITY if any(o.condition == c for o in outcomes)]
    for cond in order:
        rows = [o for o in outcomes if o.condition == cond]
        k, n = sum(o.success for o in rows), len(rows)
        seeds = sorted({o.sample_seed for o in rows})
        per_seed = [float(np.mean([o.success for o in rows if o.sample_seed == s])) for s in seeds]
        out[cond] = {
            "successes": k,
            "episodes": n,
            "rate": k / n if n else 0.0,
            "ci95": list(wilson(k, n)),
            "per_seed": per_seed,
            "outcomes": dict(Counter(outcome_kind(o) for o in rows)),
        }
    return out


def _held_out_lines(held: dict[str, Any] | None) -> list[str]:
    """One line on whether the evaluation's seeds were trained on (``t2mem_evaluation.cli.held_out``)."""
    if held is None:
        return []
    lo, hi = held["checked_seeds"]
    if not held["records"]:
        return ["", f"Seeds {lo}..{hi}: the checkpoint has no training record; held out unknown."]
    trained = "; ".join(f"{d} seeds {a}..{b} ({n})" for d, (a, b, n) in held["trained"].items())
    n = len(held["trained_on"])
    verdict = "none of them trained on (held out)" if n == 0 else f"{n} of them TRAINED ON"
    return [
        "",
        f"Seeds {lo}..{hi}: {verdict}; trained on: {trained or 'nothing of this task'} "
        f"({', '.join(held['records'])}).",
    ]


def markdown(
    summary: dict[str, dict[str, Any]], retention: dict[str, Any] | None, meta: dict[str, Any]
) -> str:
    lines = [
        f"# T2Mem evaluation: {meta['task']} {meta['difficulty']}",
        "",
        f"checkpoint `{meta['ckpt']}`; {meta['episodes']} episodes (environment seeds {meta['seeds'][0]}.."
        f"{meta['seeds'][-1]}) x {meta['sample_seeds']} sampling seeds per condition; through "
        f"`t2mem-serve` and the SDK ({meta['transport']}); demo write stride {meta['write_stride']}.",
        *_held_out_lines(meta.get("held_out")),
        "",
        "| condition | success | rate | 95% CI | per seed | outcomes |",
        "|---|---|---|---|---|---|",
    ]
    for cond, s in summary.items():
        lo, hi = s["ci95"]
        seeds = " / ".join(f"{100 * r:.0f}" for r in s["per_seed"])
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(s["outcomes"].items()))
        lines.append(
            f"| {LABELS.get(cond, cond)} | {s['successes']}/{s['episodes']} | {100 * s['rate']:.1f}% "
            f"| {100 * lo:.1f}-{100 * hi:.1f}% | {seeds} | {kinds} |"
        )
    if retention:
        lines += [
            "",
            f"Adaptive writing: NMSE of the early bindings (frames 2..30) after further stride-4 writes, "
            f"{retention['episodes']} episodes (lower is better; wins: episodes where adaptive < beta = 1).",
            "",
            "| further writes | frame offset | adaptive beta | beta = 1 | adaptive wins |",
            "|---|---|---|---|---|",
        ]
        for w, off, a, b, win in zip(
            retention["writes"],
            retention["offsets"],
            retention["adaptive_mean"],
            retention["beta_one_mean"],
            retention["adaptive_wins"],
        ):
            lines.append(f"| {w} | {off} | {a:.4f} | {b:.4f} | {win}/{retention['episodes']} |")
    return "\n".join(lines) + "\n"


def figure(
    summary: dict[str, dict[str, Any]], retention: dict[str, Any] | None, path: Path, title: str
) -> None:
    """Success per condition (pooled rate, 95% CI, per-seed dots) and the retention curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 2 if retention else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.5 * panels, 4.2), squeeze=False)
    ax = axes[0, 0]
    conds = list(summary)
    x = np.arange(len(conds))
    rates = [100 * summary[c]["rate"] for c in conds]
    # clipped: at 0/n (or n/n) the interval's end equals the rate up to rounding, either side
    lo = [max(0.0, rates[i] - 100 * summary[c]["ci95"][0]) for i, c in enumerate(conds)]
    hi = [max(0.0, 100 * summary[c]["ci95"][1] - rates[i]) for i, c in enumerate(conds)]
    ax.bar(x, rates, yerr=[lo, hi], color="#4c72b0", alpha=0.85, capsize=4)
    for i, c in enumerate(conds):
        ax.scatter(
            [i] * len(summary[c]["per_seed"]),
            [100 * r for r in summary[c]["per_seed"]],
            color="k",
            s=10,
            zorder=3,
        )
    ax.axhline(100 / 3, color="grey", ls="--", lw=1, label="chance (1/3)")
    ax.set_xticks(x, [c.replace("_", "\n") for c in conds], fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    if retention:
        ax = axes[0, 1]
        ax.plot(retention["writes"], retention["adaptive_mean"], "o-", label="adaptive beta")
        ax.plot(retention["writes"], retention["beta_one_mean"], "s--", label="beta = 1")
        ax.set_xlabel("further stride-4 writes after frame 30")
        ax.set_ylabel("NMSE of early bindings")
        ax.set_title(f"retention of early K/V ({retention['episodes']} episodes)", fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def training_figure(metrics: Path, path: Path, success: Path | None = None) -> None:
    """A run's curves from ``metrics.jsonl`` (and ``success.jsonl`` if given), drawn to ``path``:
    loss per phase, the memory probe, success during training, fusion gates, beta and eta per layer."""
    import matplotlib.pyplot as plt

    srows = _jsonl(success) if success is not None and success.exists() else []
    fig = training_curves(_jsonl(metrics), srows)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def training_curves(rows: list[dict[str, Any]], srows: list[dict[str, Any]]) -> Any:
    """The figure of ``training_figure`` from the rows of ``metrics.jsonl`` and ``success.jsonl``
    (``t2mem_evaluation.watch``); with no success rows, that panel says so."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    colors = {"stage1": "#555555", "memory": "#c44e52", "policy": "#4c72b0", "joint": "#8172b2"}
    ax = axes[0, 0]
    for phase, color in colors.items():
        pts = [(r["update"], r["loss"]) for r in rows if r["phase"] == phase]
        if pts:
            ax.scatter(
                *zip(*pts),
                s=3,
                color=color,
                label={"memory": "2A memory", "policy": "2B policy"}.get(phase, phase),
            )
    ax.set_yscale("log")
    ax.set(xlabel="update", ylabel="flow-matching loss", title="training loss")
    ax.legend(fontsize=8, markerscale=3)
    ax = axes[0, 1]
    probes = [r for r in rows if "probe_memory" in r]
    if probes:
        u = [r["update"] for r in probes]
        ax.plot(u, [r["probe_no_writes"] for r in probes], label="writes disabled")
        ax.plot(u, [r["probe_memory"] for r in probes], label="demo memory")
        ax.plot(u, [r["probe_view"] for r in probes], ls=":", label="binding in view (no memory)")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    ax.set(xlabel="update", ylabel="first-chunk loss (fixed batch)", title="memory probe")
    ax = axes[0, 2]
    drawn = False
    for cond in ("normal", "no_writes"):
        pts = [(r["update"], 100 * r[cond]) for r in srows if cond in r]
        if pts:
            ax.plot(*zip(*pts), "o-", label=LABELS.get(cond, cond))
            drawn = True
    if drawn:
        ax.axhline(100 / 3, color="grey", ls="--", lw=1)
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, NO_SUCCESS_NOTE, ha="center", va="center", transform=ax.transAxes, fontsize=9)
    ax.set(xlabel="update", ylabel="success (%)", title="success during training", ylim=(0, 105))
    upd = [r["update"] for r in rows]
    gates = np.array([r["gate"] for r in rows])
    for layer in range(gates.shape[1]):
        axes[1, 0].plot(upd, gates[:, layer], label=f"layer {layer}")
    axes[1, 0].set(xlabel="update", ylabel="mean |tanh(alpha)|", title="fusion gates")
    axes[1, 0].legend(fontsize=8)
    wr = [r for r in rows if "beta" in r]
    if wr:
        u = [r["update"] for r in wr]
        beta, eta = np.array([r["beta"] for r in wr]), np.array([r["eta"] for r in wr])
        for layer in range(beta.shape[1]):
            axes[1, 1].plot(u, beta[:, layer], label=f"layer {layer}")
            axes[1, 2].plot(u, eta[:, layer], label=f"layer {layer}")
        axes[1, 1].legend(fontsize=8)
        axes[1, 2].legend(fontsize=8)
    axes[1, 1].set(xlabel="update", ylabel="mean beta of the writes", title="adaptive scale beta")
    axes[1, 2].set(xlabel="update", ylabel="mean eta of the writes", title="calibrated step eta")
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m t2mem_evaluation.report --run RUN``: RUN's training figure (``metrics.jsonl``,
    and ``success.jsonl`` where ``t2mem_evaluation.watch`` wrote one) to ``RUN/training.png``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m t2mem_evaluation.report", description=main.__doc__)
    p.add_argument("--run", type=Path, required=True, help="the --out directory of t2mem-train")
    p.add_argument("--out", type=Path, help="the figure's path (default RUN/training.png)")
    args = p.parse_args(argv)
    metrics = args.run / "metrics.jsonl"
    if not metrics.is_file():
        p.error(f"--run: expected a t2mem-train output directory with metrics.jsonl, got {args.run}")
    out = args.out or args.run / "training.png"
    training_figure(metrics, out, args.run / "success.jsonl")
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
