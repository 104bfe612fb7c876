"""Every GPU measurement of the serving path at reference scale, in one run of a few minutes.

    python loadtest/gpu_check.py [--out loadtest/results/<gpu>] [--only STEP,...] [--smoke]
                                 [--device cuda|cpu] [--budget-s S]

Steps (each a subprocess with its own time limit, run in this order; a failed step is reported
and the next one runs):

    graphs        in process: a reference-scale policy (BF16 weights, FP32 W0, rho and fast
                  state) on the device; at every batch bucket 1, 2, 4, 8, 16 the denoise loop
                  three ways on the same contexts: unpadded eager, padded eager, CUDA graph
                  (``t2mem.graphs``): max |difference| of each against unpadded eager, pass
                  when within BF16 tolerance, and the median ms of each (device-synchronized);
                  beside it the in-place memory write (the torch closed form, batched over the
                  B episodes) at each B: median ms and the bytes it must move over that time,
                  beside a device copy of the same bytes, to judge whether a fused kernel could
                  pay off
    pytest        ``t2mem/graphs_test.py`` (CUDA graph vs eager, FP32 and BF16) and
                  ``tests/sessions/test_transfer.py::test_cuda_move_overlaps_compute`` (tier moves
                  on a copy stream overlap compute) on the device (CUDA tests: skipped without one)
    profile       ``loadtest/profile.py --scale reference --device cuda`` (the paper's protocol:
                  3 warm-up + 30 measurements, MemER high level 3 + 20, low level 4 + 30; BF16
                  weights): memory-only and end-to-end medians and ratios beside the paper's
    checkpoint    a random reference-scale checkpoint (BF16, ``t2mem_loadtest.scale``), once
    bench_server  ``-m t2mem_loadtest.bench_server --device cuda --scale reference``: server
                  overhead per Act p50/p99 (gRPC, HTTP) and throughput at 1, 4 and 16 concurrent
                  episodes with batching off (--max-batch 1) and on (--max-batch 16)
    load          ``loadtest/load.py --device cuda --scale reference`` at 1, 4 and 16 episodes,
                  batching on (--max-batch 16) and off (--max-batch 1): Act p50/p99 per level,
                  calls/s and control steps/s

``--smoke`` runs every step at tiny scale with the shortest settings, on the CPU unless
``--device cuda`` (on the CPU the graph capture and the CUDA tests are skipped: they need a CUDA
device), to check the script. ``--budget-s`` bounds the whole run: each step's time limit is cut
to what is left, a step with under ``MIN_STEP_S`` left is skipped, and summary.md is rewritten
after every step, so a run stopped from outside still leaves the steps it finished.
Outputs in ``--out``: one file per step (graphs.md / graphs.json, profile/, bench_server.txt,
load-batch16/ and .txt, load-batch1/ and .txt, pytest.txt) and summary.md: the GPU's name (nvidia-smi), every
step's command, status and wall time, and the tables.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
STEPS = ("graphs", "pytest", "profile", "checkpoint", "bench_server", "load")
BUCKETS = (1, 2, 4, 8, 16)
# BF16 weights: the denoise loop's outputs (unit-scale actions) agree to about 1e-2 between two
# orders of summation; FP32 runs (the smoke) agree to 1e-4.
TOLERANCE = {"bfloat16": 5e-2, "float32": 1e-4}
MIN_STEP_S = 10.0  # with --budget-s, a step with less time left than this is skipped


@dataclass
class Step:
    name: str
    command: list[str]
    timeout_s: float
    output: str | None = None  # file under --out that receives stdout


def device_name(smoke: bool, device: str = "cuda") -> str:
    """For ``device`` cuda: the GPU as nvidia-smi names it (name, memory, driver), else torch's
    name; else (or without a CUDA device) the CPU."""
    if device == "cuda" and shutil.which("nvidia-smi"):
        try:
            out = subprocess.run(
                ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
                capture_output=True,
                text=True,
                timeout=30,
            )
            if out.returncode == 0 and out.stdout.strip():
                return out.stdout.strip().splitlines()[0]
        except (OSError, subprocess.TimeoutExpired):
            pass
    import torch

    if device == "cuda" and torch.cuda.is_available():
        return torch.cuda.get_device_name(0)
    return f"CPU ({os.cpu_count()} cores){' smoke run' if smoke else ''}"


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.split(",")[0].lower()).strip("-") or "device"


def steps(args: argparse.Namespace) -> list[Step]:
    py = sys.executable
    out = args.out
    device = args.device
    if args.smoke:
        scale, ckpt_scale = "tiny", "tiny"
        profile = ["--scale", "tiny", "--device", device, "--quick"]
        bench = ["--requests", "8", "--warmup", "2", "--repeats", "1", "--acts-each", "2", "--gap-ms", "5"]
        load = ["--duration-s", "1.5", "--warmup-s", "0.3", "--episode-steps", "40", "--demo-frames", "8"]
        load += ["--concurrency", "1,4"]
        limit, repeats = 120.0, "1"
    else:
        scale, ckpt_scale = "reference", "reference"
        profile = ["--scale", "reference", "--device", device]
        bench = ["--requests", "60", "--warmup", "5", "--repeats", "1", "--acts-each", "6"]
        load = ["--duration-s", "8", "--warmup-s", "2", "--demo-frames", "16", "--concurrency", "1,4,16"]
        limit, repeats = 300.0, "10"
    dtype = "float32" if device == "cpu" else "bfloat16"
    root = str(args.ckpt_root)
    serve = ["--device", device, "--scale", ckpt_scale, "--dtype", dtype, "--ckpt-root", root]
    me = [py, "-m", "t2mem_loadtest.gpu_check"]
    out_steps = [
        Step(
            "graphs",
            [*me, "graphs", "--scale", scale, "--device", device, "--out", str(out), "--repeats", repeats],
            limit,
        ),
        Step(
            "pytest",
            [
                py,
                "-m",
                "pytest",
                "-q",
                "-p",
                "no:cacheprovider",
                "t2mem/graphs_test.py",
                "tests/sessions/test_transfer.py::test_cuda_move_overlaps_compute",
                "-k",
                "cuda or padded",
            ],
            limit,
            "pytest.txt",
        ),
        Step(
            "profile",
            [py, "loadtest/profile.py", *profile, "--out", str(out / "profile"), "--no-progress"],
            limit,
        ),
        Step("checkpoint", [*me, "checkpoint", *serve], limit),
        Step(
            "bench_server",
            [py, "-m", "t2mem_loadtest.bench_server", *serve, "--threads", "0", "--no-flood", *bench],
            2 * limit,
            "bench_server.txt",
        ),
    ]
    for batch in (16, 1):
        out_steps.append(
            Step(
                "load",
                [
                    py,
                    "loadtest/load.py",
                    *serve,
                    *load,
                    "--server-args",
                    f"--max-batch {batch}",
                    "--out",
                    str(out / f"load-batch{batch}"),
                    "--no-progress",
                ],
                limit,
                f"load-batch{batch}.txt",
            )
        )
    return [s for s in out_steps if s.name in args.only]


def step_timeout(limit_s: float, deadline: float | None, now: float) -> float | None:
    """A step's time limit: its own ``limit_s``, cut to what is left before ``deadline`` (a
    ``time.perf_counter`` value; ``None``: no deadline); ``None`` when under ``MIN_STEP_S`` is left."""
    if deadline is None:
        return limit_s
    left = deadline - now
    return min(limit_s, left) if left >= MIN_STEP_S else None


def _stop_group(proc: subprocess.Popen[str], grace_s: float = 10.0) -> tuple[str, str]:
    """SIGTERM to ``proc``'s process group, SIGKILL after ``grace_s``; its output so far."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            return proc.communicate(timeout=grace_s)
        except subprocess.TimeoutExpired:
            continue
    return proc.communicate()


def run_step(step: Step, out: Path, deadline: float | None = None) -> dict[str, Any]:
    started = time.perf_counter()
    timeout = step_timeout(step.timeout_s, deadline, started)
    if timeout is None:
        print(f"gpu_check: {step.name}: skipped (the run's --budget-s is spent)", file=sys.stderr, flush=True)
        return {
            "name": step.name,
            "command": shlex.join(step.command),
            "status": "skipped (--budget-s spent)",
            "wall_s": 0.0,
            "stdout": "",
            "stderr_tail": "",
        }
    print(f"gpu_check: {step.name}: {shlex.join(step.command)}", file=sys.stderr, flush=True)
    # its own process group: a step stopped at its limit takes the servers it started along
    # (they would hold the device's memory through the next steps)
    proc = subprocess.Popen(
        step.command,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
        status = "ok" if proc.returncode == 0 else f"failed (exit {proc.returncode})"
    except subprocess.TimeoutExpired:
        status = f"timed out after {timeout:.0f} s"
        stdout, stderr = _stop_group(proc)
    wall = time.perf_counter() - started
    if step.output is not None:
        (out / step.output).write_text(stdout)
    print(f"gpu_check: {step.name}: {status} in {wall:.0f} s", file=sys.stderr, flush=True)
    if status != "ok":
        print(stderr[-3000:], file=sys.stderr, flush=True)
    return {
        "name": step.name,
        "command": shlex.join(step.command),
        "status": status,
        "wall_s": wall,
        "stdout": stdout,
        "stderr_tail": stderr[-3000:],
    }


def summary(device: str, args: argparse.Namespace, results: list[dict[str, Any]]) -> str:
    where = f"tiny scale on {args.device} (smoke run)" if args.smoke else "reference scale"
    lines = [
        f"# Serving at {where}: {device}",
        "",
        f"`python loadtest/gpu_check.py{' --smoke' if args.smoke else ''} --device {args.device}`, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        "",
        "| step | status | wall s | command |",
        "|---|---|---:|---|",
    ]
    for r in results:
        lines.append(f"| {r['name']} | {r['status']} | {r['wall_s']:.0f} | `{r['command']}` |")
    sections = {
        "graphs": args.out / "graphs.md",
        "profile": args.out / "profile" / "profile.md",
        "bench_server": args.out / "bench_server.txt",
        "load (batching on, --max-batch 16)": args.out / "load-batch16.txt",
        "load (batching off, --max-batch 1)": args.out / "load-batch1.txt",
        "pytest": args.out / "pytest.txt",
    }
    for title, path in sections.items():
        if path.is_file():
            text = path.read_text().strip()
            fence = path.name in ("bench_server.txt", "pytest.txt")
            lines += ["", f"## {title}", "", *(["```"] if fence else []), text, *(["```"] if fence else [])]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Step "graphs": agreement and timings of the denoise loop's three paths, and the write


def _median_ms(fn, device, repeats: int) -> float:
    from t2mem.timing import synchronize

    times = []
    for _ in range(repeats):
        synchronize(device)
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def graphs_step(scale: str, device_arg: str, out: Path, repeats: int) -> int:
    import torch

    from t2mem.graphs import DenoiseGraphs, synthetic_context
    from t2mem.policy import DenoiseContext
    from t2mem.runtime import build_policy
    from t2mem.timing import synchronize

    device = torch.device(device_arg)
    dtype_name = "bfloat16" if device.type == "cuda" else "float32"
    tol = TOLERANCE[dtype_name]
    policy = build_policy(scale, device, getattr(torch, dtype_name), seed=0)
    policy.requires_grad_(False)
    eager = DenoiseGraphs(policy, BUCKETS, "eager")
    graph = DenoiseGraphs(policy, BUCKETS, "graph") if device.type == "cuda" else None
    rows, ok = [], True
    with torch.no_grad():
        contexts = [synthetic_context(policy, seed) for seed in range(BUCKETS[-1])]
        capture_ms = graph.warm_up() if graph is not None else {}
        for b in BUCKETS:
            parts = contexts[:b]
            ctx = DenoiseContext(
                [torch.cat([c.k[i] for c, _ in parts]) for i in range(policy.cfg.depth)],  # [b,K,P+N,D]
                [torch.cat([c.v[i] for c, _ in parts]) for i in range(policy.cfg.depth)],
                *[torch.cat([getattr(c, f) for c, _ in parts]) for f in ("mask", "cos", "sin", "proprio")],
            )
            noise = torch.cat([n for _, n in parts])  # [b,H,A]
            ref = policy.sample(ctx, noise)
            padded = eager.sample(ctx, noise)
            row: dict[str, Any] = {
                "batch": b,
                "eager_ms": _median_ms(lambda c=ctx, n=noise: policy.sample(c, n), device, repeats),
                "padded_eager_ms": _median_ms(lambda c=ctx, n=noise: eager.sample(c, n), device, repeats),
                "padded_vs_eager_max_abs": float((padded - ref).abs().max()),
            }
            if graph is not None:
                got = graph.sample(ctx, noise)
                row["graph_ms"] = _median_ms(lambda c=ctx, n=noise: graph.sample(c, n), device, repeats)
                row["graph_vs_eager_max_abs"] = float((got - ref).abs().max())
                row["graph_capture_ms"] = capture_ms.get(b)
            row["agree"] = all(v <= tol for k, v in row.items() if k.endswith("max_abs"))
            ok &= row["agree"]
            # the in-place write at B episodes, as the server commits it (``apply_write``,
            # in place: the torch closed form on CUDA, batched over the B episodes)
            m = policy.cfg.memory
            states = policy.new_state(b)
            keys = [torch.randn(b, m.heads, m.num_tokens, m.head_dim, device=device) for _ in states]
            values = [torch.randn_like(k) for k in keys]  # per layer [b,Hm,N,dm] FP32

            def write(states=states, keys=keys, values=values):
                policy.apply_write(states, keys, values, None, in_place=True)

            row["write_ms"] = _median_ms(write, device, repeats)
            state_bytes = sum(s.nbytes for s in states)
            row["write_state_mib"] = state_bytes / 2**20
            # read W, write W' (and W0 read): at least 3 state-sized transfers
            row["write_gb_s"] = 3 * state_bytes / (row["write_ms"] / 1e3) / 1e9
            # the same bytes copied once on the device (read + write): what the memory system gives
            src = torch.cat([t.reshape(-1) for s in states for t in s])  # [all state elements] FP32
            dst = torch.empty_like(src)
            row["copy_ms"] = _median_ms(lambda src=src, dst=dst: dst.copy_(src), device, repeats)
            row["copy_gb_s"] = 2 * state_bytes / (row["copy_ms"] / 1e3) / 1e9
            del src, dst
            rows.append(row)
            synchronize(device)
    data = {"scale": scale, "device": str(device), "dtype": dtype_name, "tolerance": tol, "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "graphs.json").write_text(json.dumps(data, indent=2) + "\n")
    text = graphs_table(data)
    (out / "graphs.md").write_text(text)
    print(text)
    return 0 if ok else 1


def graphs_table(data: dict[str, Any]) -> str:
    graph = "graph_ms" in data["rows"][0]
    head = "| B | eager ms | padded eager ms |" + (" CUDA graph ms | graph / eager |" if graph else "")
    head += " max abs (padded, graph) vs eager | agree | write ms | state MiB | write GB/s (3 x state) |"
    head += " copy ms | copy GB/s (2 x state) | write / copy |"
    lines = [
        f"Denoise loop (10 Euler steps) at scale `{data['scale']}`, {data['dtype']} weights, "
        f"{data['device']}; "
        f"agreement tolerance {data['tolerance']:g} (max abs on unit-scale actions); medians",
        "",
        head,
        "|" + "---:|" * (head.count("|") - 1),
    ]
    for r in data["rows"]:
        cells = [str(r["batch"]), f"{r['eager_ms']:.2f}", f"{r['padded_eager_ms']:.2f}"]
        diffs = [f"{r['padded_vs_eager_max_abs']:.2e}"]
        if graph:
            cells += [f"{r['graph_ms']:.2f}", f"{r['graph_ms'] / r['eager_ms']:.2f}x"]
            diffs.append(f"{r['graph_vs_eager_max_abs']:.2e}")
        cells += [", ".join(diffs), "yes" if r["agree"] else "NO", f"{r['write_ms']:.2f}"]
        cells += [f"{r['write_state_mib']:.1f}", f"{r['write_gb_s']:.1f}"]
        if "copy_ms" in r:
            cells += [f"{r['copy_ms']:.3f}", f"{r['copy_gb_s']:.1f}", f"{r['write_ms'] / r['copy_ms']:.1f}x"]
        else:  # a graphs.json written before the copy was measured
            cells += ["", "", ""]
        lines.append("| " + " | ".join(cells) + " |")
    if not graph:
        lines += ["", "CUDA graphs: not captured (no CUDA device)."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# CLI


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["graphs"]:
        p = argparse.ArgumentParser(prog="loadtest/gpu_check.py graphs")
        p.add_argument("--scale", default="reference")
        p.add_argument("--device", default="cuda")
        p.add_argument("--out", type=Path, required=True)
        p.add_argument("--repeats", type=int, default=10)
        a = p.parse_args(argv[1:])
        return graphs_step(a.scale, a.device, a.out, a.repeats)
    if argv[:1] == ["checkpoint"]:
        p = argparse.ArgumentParser(prog="loadtest/gpu_check.py checkpoint")
        p.add_argument("--device", default="cuda")
        p.add_argument("--scale", default="reference")
        p.add_argument("--dtype", default="bfloat16")
        p.add_argument("--ckpt-root", type=Path, required=True)
        a = p.parse_args(argv[1:])
        from t2mem_loadtest.scale import scale_checkpoint

        started = time.perf_counter()
        path = scale_checkpoint(a.scale, a.ckpt_root, device=a.device, dtype=a.dtype)
        print(f"checkpoint {path} ready in {time.perf_counter() - started:.0f} s")
        return 0

    p = argparse.ArgumentParser(prog="loadtest/gpu_check.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, help="default: loadtest/results/<gpu> (smoke: out/gpu_check_smoke)")
    p.add_argument("--only", default=",".join(STEPS), help=f"comma-separated steps of {', '.join(STEPS)}")
    p.add_argument("--ckpt-root", type=Path, default=Path("out/ckpt"))
    p.add_argument(
        "--smoke",
        action="store_true",
        help="every step at tiny scale, shortest settings (default device: cpu)",
    )
    p.add_argument("--device", choices=("cuda", "cpu"), help="default: cuda (--smoke: cpu)")
    p.add_argument(
        "--budget-s",
        type=float,
        help="the whole run's time limit: each step gets at most what is left (summary.md is kept current)",
    )
    args = p.parse_args(argv)
    if args.device is None:
        args.device = "cpu" if args.smoke else "cuda"
    if args.device == "cpu" and not args.smoke:
        p.error(
            "--device cpu: the full run measures reference scale on a GPU; --smoke runs tiny scale on the CPU"
        )
    if args.budget_s is not None and args.budget_s < 0:
        p.error(f"--budget-s: expected seconds >= 0, got {args.budget_s:g}")
    args.only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = sorted(set(args.only) - set(STEPS))
    if unknown:
        p.error(f"--only: unknown steps {unknown}; expected some of {list(STEPS)}")
    import torch

    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("no CUDA device is available (torch.cuda.is_available() is False); --smoke runs on the CPU")
    device = device_name(args.smoke, args.device)
    if args.out is None:
        args.out = Path("out/gpu_check_smoke") if args.smoke else Path("loadtest/results") / slug(device)
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    args.ckpt_root = args.ckpt_root.resolve()
    print(f"gpu_check: {device}; results in {args.out}", file=sys.stderr, flush=True)
    started = time.perf_counter()
    deadline = None if args.budget_s is None else started + args.budget_s
    results: list[dict[str, Any]] = []
    text = summary(device, args, results)
    for step in steps(args):
        results.append(run_step(step, args.out, deadline))
        text = summary(device, args, results)  # after every step: a run stopped from outside keeps it
        (args.out / "summary.md").write_text(text)
        (args.out / "steps.json").write_text(json.dumps(results, indent=2) + "\n")
    print(text)
    failed = [r["name"] for r in results if r["status"] != "ok"]
    print(
        f"gpu_check: {len(results)} steps in {time.perf_counter() - started:.0f} s"
        + (f"; failed: {', '.join(failed)}" if failed else "; all ok"),
        file=sys.stderr,
    )
    return 1 if failed else 0


if __name__ == "__main__":
    # Run as a script, this folder heads sys.path, where loadtest/profile.py would stand in for
    # the standard library's profile (which torch needs): drop it first (as loadtest/profile.py does).
    _here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]
    sys.exit(main())
