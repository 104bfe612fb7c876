"""The denoise loop as one TorchScript trace on a CPU: no Python per op, no GIL while it runs, and
a batch's rows split across worker threads that compute at the same time.

    TracedDenoiser(policy)         traces ``policy.sample`` once, on one synthetic row (under 1 s)
    denoiser.sample(ctx, noise)    -> x at tau = 0 [B,H,A] FP32, bit for bit ``policy.sample``'s
    denoiser.warm_up()             -> wall ms at 1 row and at the widest split
    policy.denoiser = denoiser     ``T2MemPolicy.act`` then denoises through it (``install``)

Why. The 10 Euler steps of the action expert are most of an Act, and each is some hundred small
kernels: in eager mode Python dispatches every one of them holding the GIL, so two Python threads
computing two halves of a batch wait on each other. A trace runs the whole loop in C++ and
releases the GIL for it, so the halves run at once, one per core, where two OpenMP threads on
the eager loop share every small kernel with a fork and a join. ``make bench-threads`` (an Act
of 8 rows of the bundled checkpoint, rounds alternated) on a 2-core AMD EPYC (family 25 model 17,
AVX-512), three runs within an hour: on 2 threads the traced Act took 0.89x, 1.00x and 0.74x the
eager one's time (213.9 / 240.2, 194.5 / 194.0, 159.9 / 215.0 ms), on 1 thread 0.93x, 0.96x and
0.93x; what a second thread buys at all changes from minute to minute on that VM (the 512 matmul
beside it: 2 / 1 0.87, 0.79, 0.89), and the split gains most when the second core is there.

Rows split. A call of B rows splits into ``slices = min(torch.get_num_threads(), B, workers)``
contiguous slices (the calling thread's torch thread count is the Act's, chosen by the engine's
``ActThreads``); each slice runs the trace on its own worker thread with
``get_num_threads() // slices`` intra-op threads, and the caller waits for all; a call that is
not split (one slice) runs on the calling thread itself. Rows never interact in the loop, so a
split computes each row as a smaller batch would: the same values up to how the CPU's FP32
matmuls block at that batch size (the tolerance of ``t2mem.graphs``' padded buckets, 2e-5; bit
for bit on the machine above). Unsplit, the trace gives ``policy.sample``'s output bit for bit at
every batch size (tested). The KV buffers are written in place by each step's stream, each slice
in its own rows.

The trace. ``torch.jit.trace`` of a module that calls ``policy.sample`` (deprecated in torch 2.x
in favour of ``torch.compile``, which needs a C++ toolchain and minutes of compiling; a trace is
taken in under a second and runs without the GIL). It runs under
``torch.jit.optimized_execution(False)`` (a thread-local switch): otherwise the profiling
executor re-specializes at each new batch size, two runs of about 0.5 s each. Tracing fixes what
Python decided at trace time: the KV buffers' form (``t2mem.blocks.with_stream``'s in-place
branch). A call where the eager loop would take another branch (grad on, the cached-keys-alone
form, inference tensors outside inference mode: ``trace_fits``) runs the eager loop instead; the
trace runs in the caller's mode (inference mode, or grad off as under ``policy.act``). Shapes
stay free (batch, prompt length, cameras). The weights are the policy's own tensors, read at
each call: an in-place change is seen, a reassigned parameter is not (``check`` finds it; build a
new ``TracedDenoiser`` after ``cast_weights``).
"""

from __future__ import annotations

import concurrent.futures
import statistics
import time
import warnings

import torch

from t2mem.graphs import pad_context, pad_rows, synthetic_context
from t2mem.policy import DenoiseContext, T2MemPolicy
from t2mem.runtime import usable_cpus


class TraceMismatch(RuntimeError):
    """The trace's output differs from the eager loop's on the warm-up context (not installed)."""


class _Loop(torch.nn.Module):
    """``policy.sample`` over a flat argument list: per-layer k, then v, then mask, cos, sin,
    proprio, noise (what ``torch.jit.trace`` takes)."""

    def __init__(self, policy: T2MemPolicy, layers: int) -> None:
        super().__init__()
        self.policy = policy
        self.layers = layers

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        n = self.layers
        ctx = DenoiseContext(list(args[:n]), list(args[n : 2 * n]), *args[2 * n : -1])
        return self.policy.sample(ctx, args[-1])


def _flat(ctx: DenoiseContext, noise: torch.Tensor, rows: slice = slice(None)) -> tuple[torch.Tensor, ...]:
    """The trace's arguments for ``rows`` of the batch (views, no copies)."""
    return (
        *[k[rows] for k in ctx.k],
        *[v[rows] for v in ctx.v],
        ctx.mask[rows],
        ctx.cos[rows],
        ctx.sin[rows],
        ctx.proprio[rows],
        noise[rows],
    )


def buffer_form(ctx: DenoiseContext) -> bool:
    """Whether ``ctx``'s keys are KV buffers with the stream's slots (the form the trace has)."""
    return all(k.shape[2] == ctx.mask.shape[-1] for k in ctx.k)


def trace_fits(ctx: DenoiseContext) -> bool:
    """Whether the eager loop would take the branch the trace fixed: KV buffers written in place
    (``t2mem.blocks.with_stream``), that is grad off, and inference mode on unless the buffers are
    ordinary tensors (``policy.act`` runs under ``no_grad``; the server's engine in inference mode)."""
    if torch.is_grad_enabled() or not buffer_form(ctx):
        return False
    return torch.is_inference_mode_enabled() or not ctx.k[0].is_inference()


def split_rows(batch: int, slices: int) -> list[slice]:
    """``batch`` rows in ``slices`` contiguous slices, the first ones one row longer where it does
    not divide: 8 in 2 -> 0:4, 4:8; 5 in 2 -> 0:3, 3:5."""
    base, extra = divmod(batch, slices)
    out, start = [], 0
    for i in range(slices):
        stop = start + base + (1 if i < extra else 0)
        out.append(slice(start, stop))
        start = stop
    return out


class TracedDenoiser:
    """The policy's denoise loop traced once, split over up to ``workers`` threads (see module).

    ``workers``: the most slices one call is split into (default: the CPUs this process may use);
    the calling thread's torch thread count bounds it per call.
    """

    mode = "traced"

    def __init__(self, policy: T2MemPolicy, workers: int | None = None) -> None:
        if policy.device.type != "cpu":
            raise ValueError(f"policy: expected a CPU policy for the traced loop, got {policy.device}")
        self.policy = policy
        self.workers = max(1, workers if workers is not None else usable_cpus())
        self.last_warm_up_ms: dict[int, float] = {}
        self.last_split: tuple[int, ...] = ()  # rows per slice of the last call (one: not split)
        self.chosen_because = ""  # "auto": the measurement that chose it (``t2mem.graphs.install``)
        ctx, noise = synthetic_context(policy)
        with torch.inference_mode(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the deprecation, and the with_stream branch fixed (above)
            self._trace = torch.jit.trace(_Loop(policy, len(ctx.k)), _flat(ctx, noise), check_trace=False)
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None

    def sample(self, ctx: DenoiseContext, noise: torch.Tensor) -> torch.Tensor:
        """x at tau = 0 [B,H,A] FP32 from noise [B,H,A] at tau = 1 (``policy.sample``'s, bit for bit)."""
        if not trace_fits(ctx):
            return self.policy.sample(ctx, noise)
        inference = torch.is_inference_mode_enabled()
        b = noise.shape[0]
        threads = torch.get_num_threads()
        slices = min(threads, b, self.workers)
        if slices <= 1:
            self.last_split = (b,)
            return self._run(_flat(ctx, noise), None, inference)
        each = max(1, threads // slices)
        parts = split_rows(b, slices)
        self.last_split = tuple(rows.stop - rows.start for rows in parts)
        pool = self._workers()
        futures = [pool.submit(self._run, _flat(ctx, noise, rows), each, inference) for rows in parts]
        return torch.cat([f.result() for f in futures], dim=0)  # [B,H,A]

    def _run(
        self, args: tuple[torch.Tensor, ...], threads: int | None, inference: bool = True
    ) -> torch.Tensor:
        """The trace on ``args``, on this thread (with ``threads`` intra-op threads when given), in
        the caller's mode: inference mode, or grad off (a worker thread starts with neither)."""
        if threads is not None and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        mode = torch.inference_mode() if inference else torch.no_grad()
        with mode, torch.jit.optimized_execution(False):
            return self._trace(*args)

    def _workers(self) -> concurrent.futures.ThreadPoolExecutor:
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(
                self.workers, thread_name_prefix="t2mem-denoise"
            )
        return self._pool

    def check(self) -> None:
        """``TraceMismatch`` unless the trace gives the eager loop's output, bit for bit, on a
        fresh synthetic context (another seed than the trace's)."""
        ctx, noise = synthetic_context(self.policy, seed=1)
        with torch.inference_mode():
            want = self.policy.sample(ctx, noise)
            got = self._run(_flat(ctx, noise), None)
        if not torch.equal(want, got):
            diff = (want - got).abs().max().item()
            raise TraceMismatch(
                f"traced denoise loop: expected the eager loop's output, max |diff| {diff:.3g}"
            )

    def warm_up(self) -> dict[int, float]:
        """Run 1 row on this thread's torch threads, then ``workers`` rows split over ``workers``
        threads (the worker threads started and their first run paid here); wall ms per row count."""
        ctx, noise = synthetic_context(self.policy)
        out: dict[int, float] = {}
        before = torch.get_num_threads()
        try:
            with torch.inference_mode():
                for rows in sorted({1, self.workers}):
                    if rows > 1:
                        torch.set_num_threads(rows)
                    started = time.perf_counter()
                    self.sample(pad_context(ctx, rows), pad_rows(noise, rows))
                    out[rows] = (time.perf_counter() - started) * 1e3
        finally:
            torch.set_num_threads(before)
        self.last_warm_up_ms = out
        return out

    def faster_than_eager(self, runs: int = 3) -> tuple[bool, float, float]:
        """(traced median <= eager median, traced ms, eager ms) of the loop at 1 row on this thread."""
        ctx, noise = synthetic_context(self.policy)
        times: dict[str, list[float]] = {"traced": [], "eager": []}
        with torch.inference_mode():
            for _ in range(runs):  # alternated: a drift of the machine falls on both
                for name, run in (
                    ("traced", lambda: self._run(_flat(ctx, noise), None)),
                    ("eager", lambda: self.policy.sample(ctx, noise)),
                ):
                    started = time.perf_counter()
                    run()
                    times[name].append((time.perf_counter() - started) * 1e3)
        traced, eager = statistics.median(times["traced"]), statistics.median(times["eager"])
        return traced <= eager, traced, eager

    def summary(self) -> str:
        """One line: what runs the loop."""
        why = f"; chosen by auto: {self.chosen_because}" if self.chosen_because else ""
        split = f"rows split over up to {self.workers} threads"
        return f"traced (one TorchScript trace, any batch size; {split}{why})"

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
