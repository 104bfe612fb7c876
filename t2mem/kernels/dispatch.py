"""Which write serves: chosen by measurement on this machine, per batch-size range.

Two paths compute the same in-place serving write (Appendix A's rule, FP32 on the CPU):

- ``fused``: the C kernel (``t2mem.kernels.cpu_write``), one call for every layer;
- ``torch``: the closed form in torch (``t2mem.memory.write``), one call per layer.

CPUs differ (AVX2 or AVX-512, cache sizes, cores), so neither is assumed faster: ``plan_writes``
times both on the served config's shapes at a few batch sizes (warm, alternating, medians) and
the ``WritePlan`` serves the faster per batch-size range. Under ``auto`` the fused path is never
served at a batch size where it measured slower. The choice can be pinned: ``on`` (fused wherever
it can run), ``off`` (torch), from ``T2MEM_FUSED_WRITE=1|0|auto`` or a server flag.

``write_in_place`` is the serving write that follows a plan.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from t2mem import memory
from t2mem.kernels import cpu_write
from t2mem.kernels.machine import cpu_info
from t2mem.memory import FastState, WriteStats

ENV_MODE = "T2MEM_FUSED_WRITE"
MODES = ("auto", "on", "off")
PATHS = ("fused", "torch")
_MODE_ALIASES = {"auto": "auto", "1": "on", "on": "on", "0": "off", "off": "off"}

Timer = Callable[[str, int], float]  # (path, batch) -> ms per write call (all layers)


def parse_mode(value: str | None, field: str = ENV_MODE) -> str:
    """``auto`` / ``on`` / ``off`` from a flag or environment value (``1``/``0`` allowed; None
    or empty: ``auto``). ValueError naming ``field`` otherwise."""
    if value is None or value.strip() == "":
        return "auto"
    mode = _MODE_ALIASES.get(value.strip().lower())
    if mode is None:
        raise ValueError(f"{field}: expected one of 0, 1, auto (or off, on), got {value!r}")
    return mode


def mode_from_env() -> str:
    """The pin from ``T2MEM_FUSED_WRITE`` (unset: ``auto``)."""
    return parse_mode(os.environ.get(ENV_MODE))


def plan_batches(max_batch: int) -> tuple[int, ...]:
    """Batch sizes to measure: 1, 4, 16, 64, ... below ``max_batch``, and ``max_batch``."""
    if max_batch < 1:
        raise ValueError(f"max_batch: expected >= 1, got {max_batch}")
    out, b = [], 1
    while b < max_batch:
        out.append(b)
        b *= 4
    return (*out, max_batch)


@dataclass(frozen=True)
class WritePlan:
    """Which path serves in-place writes at each batch size, and the figures it was chosen by.

    ``ranges``: (lowest B, highest B or None for no limit, path), covering B >= 1 in order.
    ``measured``: (B, fused ms, torch ms) per measured batch size, ms per write call of all
    layers at that B (None: that path was not timed there); empty when nothing was measured.
    """

    mode: str  # "auto", "on", "off"
    ranges: tuple[tuple[int, int | None, str], ...]
    measured: tuple[tuple[int, float | None, float | None], ...]
    reason: str  # why these ranges, in words
    cpu: str  # model name
    isa: str  # widest vector ISA, e.g. "avx2+fma"
    kernel: str  # the fused build's fit ("8 lanes, tiles ...") or why it is unavailable
    threads: int  # threads the measurement ran with

    def path_for(self, batch: int) -> str:
        """``fused`` or ``torch`` for a write of ``batch`` episodes."""
        for lo, hi, path in self.ranges:
            if batch >= lo and (hi is None or batch <= hi):
                return path
        return self.ranges[-1][2]

    def serves_fused(self) -> bool:
        """Whether the fused kernel serves at any batch size."""
        return any(path == "fused" for _, _, path in self.ranges)

    def summary(self) -> str:
        """One line: the choice per range, the figures, the CPU."""
        parts = []
        for lo, hi, path in self.ranges:
            span = f"B>={lo}" if hi is None else (f"B={lo}" if lo == hi else f"B={lo}-{hi}")
            parts.append(f"{span} {_path_words(path)}")
        line = f"{'; '.join(parts)} [{self.mode}: {self.reason}]"
        if self.measured:
            figs = ", ".join(f"B={b} fused {_ms(f)} / torch {_ms(t)}" for b, f, t in self.measured)
            line += f"; ms per write: {figs} ({self.threads} threads)"
        if self.cpu:
            line += f"; CPU {self.cpu} ({self.isa})"
        return f"{line}; fused kernel: {self.kernel}" if self.kernel else line

    def as_dict(self) -> dict:
        """JSON-safe form (for Metadata and /metrics)."""
        return {
            "mode": self.mode,
            "ranges": [{"min_batch": lo, "max_batch": hi, "path": path} for lo, hi, path in self.ranges],
            "measured": [{"batch": b, "fused_ms": f, "torch_ms": t} for b, f, t in self.measured],
            "reason": self.reason,
            "cpu": self.cpu,
            "isa": self.isa,
            "kernel": self.kernel,
            "threads": self.threads,
        }


def _path_words(path: str) -> str:
    return "fused CPU kernel" if path == "fused" else "torch closed form"


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def unplanned(reason: str = "not measured yet (plan_writes measures)") -> WritePlan:
    """The plan before any measurement: the torch closed form everywhere."""
    return WritePlan("auto", ((1, None, "torch"),), (), reason, "", "", "", torch.get_num_threads())


def choose(
    mode: str, fused_ok: bool, measured: Sequence[tuple[int, float | None, float | None]]
) -> tuple[tuple[tuple[int, int | None, str], ...], str]:
    """The ranges and their reason from a mode, whether the fused kernel can run, and timings.

    Under ``auto`` each measured B gets the faster path (the fused path only where it measured
    faster; a tie or a missing figure goes to torch); a range runs from one measured B to the
    next (the last is open-ended), and adjacent ranges with the same path merge.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if mode == "off":
        return ((1, None, "torch"),), "pinned off"
    if not fused_ok:
        return ((1, None, "torch"),), "the fused kernel cannot run here"
    if mode == "on":
        return ((1, None, "fused"),), "pinned on"
    if not measured:
        raise ValueError("measured: auto needs at least one measured batch size")
    rows = sorted(measured)
    picks = []
    for b, fused_ms, torch_ms in rows:
        faster = fused_ms is not None and torch_ms is not None and fused_ms < torch_ms
        picks.append((b, "fused" if faster else "torch"))
    ranges: list[list] = []
    for i, (b, path) in enumerate(picks):
        lo = 1 if i == 0 else b
        if ranges and ranges[-1][2] == path:
            continue  # extends the previous range
        if ranges:
            ranges[-1][1] = lo - 1
        ranges.append([lo, None, path])
    return tuple((lo, hi, p) for lo, hi, p in ranges), "measured here, faster path per batch size"


def synthetic_inputs(
    init: Sequence[FastState], tokens: int, batch: int, seed: int = 0
) -> tuple[list[FastState], list[torch.Tensor], list[torch.Tensor]]:
    """Drifted states [B,...] from W0 and random bindings K, V [B,H,N,d] of the real shapes."""
    gen = torch.Generator().manual_seed(seed)
    states, keys, values = [], [], []
    for w0 in init:
        st = memory.expand_state(w0, batch)
        states.append(st.map(lambda t: t.add_(0.01 * torch.randn(t.shape, generator=gen))))
        heads, d = w0.w1.shape[-3], w0.w1.shape[-2]
        keys.append(torch.randn(batch, heads, tokens, d, generator=gen))
        values.append(torch.randn(batch, heads, tokens, d, generator=gen))
    return states, keys, values


def measure(
    init: Sequence[FastState],
    rho: torch.Tensor,
    tokens: int,
    batches: Sequence[int],
    *,
    paths: Sequence[str] = PATHS,
    repeats: int = 3,
    budget_s: float = 1.5,
    adaptive: bool = True,
) -> list[tuple[int, float | None, float | None]]:
    """Median ms per write call of each path at each batch size, timed warm and alternating.

    Each (B, path) gets one warm-up call and ``repeats`` timed calls, the paths taking turns, so
    a change of load moves both alike. Batch sizes are measured in increasing order and the
    measurement stops before a B whose projected cost (the last B's call times, scaled by the
    batch ratio) would take it past ``budget_s`` seconds (later B are left out; the first is
    always measured). Inputs: W0 per layer [1,H,...], rho [L].
    """
    out = []
    start = time.perf_counter()
    mults = (0.5 * F.softplus(rho.detach().float())).cpu()
    for b in sorted(batches):
        if out:
            last_b, *last_ms = out[-1]
            projected = sum(m for m in last_ms if m is not None) * 1e-3 * b / last_b * (repeats + 1)
            if time.perf_counter() - start + projected > budget_s:
                break
        inputs = synthetic_inputs(init, tokens, b, seed=b)  # both paths write these, in turn
        for p in paths:  # warm-up (and, for the fused path, the build)
            _write(p, *inputs, init, rho, mults, adaptive)
        times: dict[str, list[float]] = {p: [] for p in paths}
        for _ in range(repeats):
            for p in paths:
                t0 = time.perf_counter()
                _write(p, *inputs, init, rho, mults, adaptive)
                times[p].append((time.perf_counter() - t0) * 1e3)
        per_path = {p: statistics.median(ts) for p, ts in times.items()}
        out.append((b, per_path.get("fused"), per_path.get("torch")))
        del inputs
    return out


def _write(path, states, keys, values, init, rho, mults, adaptive) -> None:
    with torch.no_grad():
        if path == "fused":
            cpu_write.write_layers(states, init, keys, values, mults, adaptive=adaptive)
        else:
            for s, w0, k, v, r in zip(states, init, keys, values, rho.unbind(0)):
                memory.write(s, w0, k, v, r, adaptive=adaptive, out=s)


def fused_can_run(init: Sequence[FastState], tokens: int) -> tuple[bool, str]:
    """Whether the fused kernel takes these states here, and its fit or the reason it cannot."""
    w0 = init[0]
    if w0.w1.device.type != "cpu":
        return False, f"states on {w0.w1.device.type} (the fused kernel is for the CPU)"
    if any(t.dtype is not torch.float32 for s in init for t in s):
        return False, "states are not FP32"
    heads, d, h = w0.w1.shape[-3:]
    if not cpu_write.sizes_fit(tokens, d, h):
        return False, f"N={tokens}, d={d}, h={h} are not multiples of {cpu_write.LANES}"
    try:
        kernel = cpu_write.native()
    except cpu_write.KernelUnavailable as exc:
        return False, f"unavailable: {exc}"
    ws = kernel.task_bytes(tokens, d, h) / 1024
    return True, f"{kernel.info}, {ws:.0f} KiB per head task"


def plan_writes(
    init: Sequence[FastState],
    rho: torch.Tensor,
    tokens: int,
    *,
    mode: str | None = None,
    max_batch: int = 16,
    timer: Timer | None = None,
    repeats: int = 3,
    budget_s: float = 1.5,
) -> WritePlan:
    """Measure (under ``auto``) and choose the serving write for these shapes on this machine.

    Args: W0 per layer (fields [1,H,...]), rho [L], tokens N per write; ``mode`` auto/on/off
    (None: ``T2MEM_FUSED_WRITE``); batch sizes from ``plan_batches(max_batch)``; ``timer``
    replaces the measurement (``(path, B) -> ms``; tests inject timings with it).
    Cost under auto: a few writes per path per batch size, bounded by ``budget_s``.
    """
    mode = mode_from_env() if mode is None else parse_mode(mode, "mode")
    cpu = cpu_info()
    fused_ok, kernel = fused_can_run(init, tokens)
    measured: list[tuple[int, float | None, float | None]] = []
    if mode == "auto" and fused_ok:
        batches = plan_batches(max_batch)
        if timer is None:
            measured = measure(init, rho, tokens, batches, repeats=repeats, budget_s=budget_s)
        else:
            measured = [(b, timer("fused", b), timer("torch", b)) for b in batches]
    ranges, reason = choose(mode, fused_ok, measured)
    return WritePlan(
        mode, ranges, tuple(measured), reason, cpu.model, cpu.isa, kernel, torch.get_num_threads()
    )


def served_path(plan: WritePlan, states: Sequence[FastState], keys: Sequence[torch.Tensor]) -> str:
    """The path ``write_in_place`` takes for these states and keys: the plan's at their batch size,
    ``fused`` only where the kernel runs and takes them (else ``torch``)."""
    if plan.path_for(keys[0].shape[0]) != "fused" or torch.is_grad_enabled():
        return "torch"
    return "fused" if cpu_write.available() and cpu_write.supports(states, keys) else "torch"


def write_in_place(
    plan: WritePlan,
    states: Sequence[FastState],
    inits: Sequence[FastState],
    keys: Sequence[torch.Tensor],
    values: Sequence[torch.Tensor],
    rho: Sequence[torch.Tensor],
    *,
    adaptive: bool,
    mask: torch.Tensor | None,
) -> list[WriteStats]:
    """One write per layer committed into ``states`` (batch B) by the path the plan serves at B.

    Args: states fields [B,H,...], inits W0 [1,H,...], keys/values [B,H,N,d], rho per layer
    (scalars), mask [B] bool or None. States or keys the fused kernel does not take (other
    dtypes, devices, strides; autograd on) take the torch closed form (``served_path`` says
    which). Returns stats per layer (fields [B,H]).
    """
    path = served_path(plan, states, keys)
    return write_on_path(path, states, inits, keys, values, rho, adaptive=adaptive, mask=mask)


def write_on_path(
    path: str,
    states: Sequence[FastState],
    inits: Sequence[FastState],
    keys: Sequence[torch.Tensor],
    values: Sequence[torch.Tensor],
    rho: Sequence[torch.Tensor],
    *,
    adaptive: bool,
    mask: torch.Tensor | None,
    threads: int | None = None,
) -> list[WriteStats]:
    """``write_in_place`` by a named path (``fused`` or ``torch``), as a replay of a recorded write
    runs it; ``fused`` falls back to ``torch`` where the kernel cannot take the inputs. ``threads``:
    the fused kernel's worker threads (default: torch's intra-op threads); its tasks are whole
    (layer, head, episode) writes, so the bits do not depend on it."""
    if path not in PATHS:
        raise ValueError(f"path: expected one of {PATHS}, got {path!r}")
    # Contiguous bindings: the torch form's matmuls round by the operands' layout, and a replay
    # reads K, V back contiguous, so the write is computed on the same layout both times.
    keys = [k.contiguous() for k in keys]
    values = [v.contiguous() for v in values]
    if path == "fused" and not torch.is_grad_enabled():
        mults = 0.5 * F.softplus(torch.stack([r.detach() for r in rho]).float())
        try:
            return cpu_write.write_layers(
                states, inits, keys, values, mults, adaptive=adaptive, mask=mask, threads=threads
            )
        except (cpu_write.Unsupported, cpu_write.KernelUnavailable):  # the torch form below
            pass
    return [
        memory.write(s, w0, k, v, r, adaptive=adaptive, mask=mask, out=s)[1]
        for s, w0, k, v, r in zip(states, inits, keys, values, rho)
    ]
