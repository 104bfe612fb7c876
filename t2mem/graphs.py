"""The denoise loop per batch-size bucket: padded batches, one CUDA graph per bucket on CUDA.

A batch of B episodes is padded to the smallest bucket >= B (``BUCKETS`` = 1, 2, 4, 8, 16 by
default), the 10 Euler steps run at the bucket's size, and the first B rows are returned. Rows
never interact in the denoise loop (attention, norms and projections are per row), so a padded
row changes nothing in the real rows; what it costs is compute on rows nobody reads.

    DenoiseGraphs(policy, buckets, mode)    mode "eager" (any device) or "graph" (CUDA only)
    graphs.sample(ctx, noise)               -> x at tau = 0, [B,H,action_pad_dim] FP32
    graphs.warm_up()                        -> ms per bucket (captures every bucket in "graph")
    policy.denoiser = graphs                T2MemPolicy.act then denoises through it
    install(policy, mode)                   sets and warms one up: these, the traced CPU loop of
                                            ``t2mem.traced``, or none (the unpadded eager loop)

Inputs (``t2mem.policy.DenoiseContext``): per layer KV buffers [B,K,P+N+S,D] (the prefix KV and
the interface KV, computed once per observation and reused by every Euler step, then S slots
each step overwrites in place with the stream's keys/values: in "graph" the static buffers
themselves, so no step copies the prefix), the folded mask [B,1,S*G,P+N+S], RoPE tables
[B,S,1,D], proprio tokens [B,n_proprio,W], all in the weights' dtype (BF16 at reference scale on
CUDA), and noise [B,H,A] FP32. Output FP32.

"eager" pads by repeating the batch's last row (a real row: every padded query sees valid keys,
so no fully masked row and no NaN) and calls ``policy.sample`` at the bucket's size.

"graph" (CUDA): per bucket, static input buffers of the bucket's size and a ``torch.cuda.CUDAGraph``
of ``policy.sample`` on them, captured once (at ``warm_up``, or at a bucket's first use) after
two eager runs on a side stream, each bucket in its own memory pool (intermediates of the 10
steps: a few state-free activations; no pool shared across buckets, so replaying buckets in
any order cannot overwrite another bucket's live buffers). A call
copies its B rows into the first B rows of the static buffers, replays the graph and clones the
first B output rows. Rows B.. keep what an earlier call (or the warm-up) left there: finite
values of a real context, and never read. The weights must not be reassigned after capture
(the graph holds their addresses; ``cast_weights`` after capture would be silently ignored):
build a new ``DenoiseGraphs`` then. Static inputs hold 1 + 2 + 4 + 8 + 16 = 31 rows of context
(at reference scale, BF16: about 15 MiB of prefix and interface KV per row, ~470 MiB in all).
A capture while another thread uses the device fails (CUDA's global capture mode), so a server
captures every bucket at start-up (``warm_up``), before it takes requests.

The capture cannot run without a CUDA device: on a CPU only the eager path runs (and is
tested: padded-bucket rows equal the unpadded rows). Graph and eager agree within BF16
tolerance on the device (``loadtest/gpu_check.py``), not tested here.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from t2mem.policy import DenoiseContext, T2MemPolicy
from t2mem.timing import synchronize

if TYPE_CHECKING:
    from t2mem.traced import TracedDenoiser

BUCKETS = (1, 2, 4, 8, 16)
MODES = ("eager", "graph")

log = logging.getLogger("t2mem.graphs")


class BucketError(ValueError):
    """A batch size no bucket holds, or an invalid bucket list. ``what``, ``expected``, ``got``."""

    def __init__(self, what: str, expected: str, got: object):
        self.what, self.expected, self.got = what, expected, got
        super().__init__(f"{what}: expected {expected}, got {got!r}")


class GraphModeError(ValueError):
    """A mode other than ``MODES``, or "graph" on a device that is not CUDA."""


def check_buckets(buckets: Sequence[int]) -> tuple[int, ...]:
    """``buckets`` as a tuple of strictly increasing integers >= 1 (``BucketError`` otherwise)."""
    out = tuple(buckets)
    if not out:
        raise BucketError("buckets", "at least one bucket", list(out))
    for b in out:
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)) or b < 1:
            raise BucketError("buckets", "integers >= 1", list(out))
    if any(a >= b for a, b in zip(out, out[1:])):
        raise BucketError("buckets", "strictly increasing sizes", list(out))
    return tuple(int(b) for b in out)


def buckets_up_to(max_batch: int) -> tuple[int, ...]:
    """Powers of two below ``max_batch``, then ``max_batch``: (1, 2, 4, 8, 16) for 16."""
    if isinstance(max_batch, bool) or not isinstance(max_batch, (int, np.integer)) or max_batch < 1:
        raise BucketError("max_batch", "an integer >= 1", max_batch)
    out = [1 << i for i in range(int(max_batch).bit_length()) if 1 << i < max_batch]
    return (*out, int(max_batch))


def bucket_for(batch: int, buckets: Sequence[int] = BUCKETS) -> int:
    """The smallest bucket >= ``batch``. ``BucketError`` for batch < 1 or above the largest."""
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise BucketError("batch", "an integer >= 1", batch)
    for b in buckets:
        if batch <= b:
            return b
    raise BucketError("batch", f"at most {buckets[-1]} (the largest bucket)", batch)


def pad_rows(t: torch.Tensor, size: int) -> torch.Tensor:
    """``t`` [B,...] padded to [size,...] by repeating its last row (``t`` itself if B == size)."""
    b = t.shape[0]
    if b == size:
        return t
    if b > size:
        raise BucketError("rows", f"at most {size}", b)
    return torch.cat([t, t[-1:].expand(size - b, *t.shape[1:])], dim=0)  # [size,...]


def pad_context(ctx: DenoiseContext, size: int) -> DenoiseContext:
    """Every tensor of ``ctx`` padded to ``size`` rows (``pad_rows``)."""
    return DenoiseContext(
        [pad_rows(k, size) for k in ctx.k],  # per layer [size,K,P+N+S,D]
        [pad_rows(v, size) for v in ctx.v],
        pad_rows(ctx.mask, size),  # [size,1,S*G,P+N+S]
        pad_rows(ctx.cos, size),  # [size,S,1,D]
        pad_rows(ctx.sin, size),
        pad_rows(ctx.proprio, size),  # [size,n_proprio,W]
    )


@dataclass
class _Captured:
    graph: torch.cuda.CUDAGraph
    ctx: DenoiseContext  # static inputs [bucket,...]
    noise: torch.Tensor  # [bucket,H,A] FP32
    out: torch.Tensor  # [bucket,H,A] FP32, written by each replay


class DenoiseGraphs:
    """The policy's denoise loop at bucket sizes; eager or one CUDA graph per bucket (see module)."""

    def __init__(self, policy: T2MemPolicy, buckets: Sequence[int] = BUCKETS, mode: str = "eager"):
        if mode not in MODES:
            raise GraphModeError(f"mode: expected one of {list(MODES)}, got {mode!r}")
        if mode == "graph" and policy.device.type != "cuda":
            raise GraphModeError(
                f"mode 'graph': CUDA graphs need the policy on a CUDA device, got {policy.device}"
            )
        self.policy = policy
        self.buckets = check_buckets(buckets)
        self.mode = mode
        self._captured: dict[int, _Captured] = {}
        self.last_warm_up_ms: dict[int, float] = {}

    @property
    def max_batch(self) -> int:
        return self.buckets[-1]

    @property
    def captured(self) -> tuple[int, ...]:
        """The buckets whose graph is captured (always empty in "eager")."""
        return tuple(sorted(self._captured))

    def sample(self, ctx: DenoiseContext, noise: torch.Tensor) -> torch.Tensor:
        """x at tau = 0 [B,H,A] FP32 from noise [B,H,A] at tau = 1, at the bucket of B."""
        b = noise.shape[0]
        size = bucket_for(b, self.buckets)
        if self.mode == "eager":
            return self.policy.sample(pad_context(ctx, size), pad_rows(noise, size))[:b]
        cap = self._captured.get(size)
        if cap is None:
            cap = self._capture(size, ctx, noise)
        _copy_rows(cap.ctx, ctx, cap.noise, noise)
        cap.graph.replay()
        return cap.out[:b].clone()

    def warm_up(self, buckets: Sequence[int] | None = None) -> dict[int, float]:
        """Run (eager) or capture and replay (graph) every bucket once on a synthetic observation,
        largest first; returns wall ms per bucket (device-synchronized). A server calls it before
        taking requests, so no request pays for a capture."""
        sizes = sorted(self.buckets if buckets is None else [bucket_for(b, self.buckets) for b in buckets])
        ctx, noise = synthetic_context(self.policy)
        out: dict[int, float] = {}
        with torch.no_grad():
            for size in reversed(sizes):
                synchronize(self.policy.device)
                t0 = time.perf_counter()
                self.sample(pad_context(ctx, size), pad_rows(noise, size))
                synchronize(self.policy.device)
                out[size] = (time.perf_counter() - t0) * 1e3
        self.last_warm_up_ms = dict(sorted(out.items()))
        log.info("denoise %s warm-up, ms per bucket: %s", self.mode, self.last_warm_up_ms)
        return self.last_warm_up_ms

    def summary(self) -> str:
        """One line: mode and buckets."""
        sizes = ", ".join(map(str, self.buckets))
        if self.mode == "graph":
            return f"CUDA graphs per batch bucket ({sizes}; captured: {', '.join(map(str, self.captured))})"
        return f"eager, padded to batch buckets ({sizes})"

    def _capture(self, size: int, ctx: DenoiseContext, noise: torch.Tensor) -> _Captured:
        """Static buffers [size,...] filled from ``ctx`` (padded), two eager runs on a side
        stream, then the capture of ``policy.sample`` on the buffers. CUDA only."""
        static_ctx = DenoiseContext(*[_static(x) for x in pad_context(ctx, size)])
        static_noise = pad_rows(noise, size).to(torch.float32).clone()  # [size,H,A]
        side = torch.cuda.Stream(self.policy.device)
        side.wait_stream(torch.cuda.current_stream(self.policy.device))
        with torch.no_grad():
            with torch.cuda.stream(side):
                for _ in range(2):
                    self.policy.sample(static_ctx, static_noise)
            torch.cuda.current_stream(self.policy.device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                out = self.policy.sample(static_ctx, static_noise)  # [size,H,A]
        cap = _Captured(graph, static_ctx, static_noise, out)
        self._captured[size] = cap
        return cap


def _static(x: torch.Tensor | list[torch.Tensor]) -> torch.Tensor | list[torch.Tensor]:
    """A fresh contiguous copy (the graph's own input buffer)."""
    if isinstance(x, list):
        return [t.contiguous().clone() for t in x]
    return x.contiguous().clone()


def _copy_rows(
    dst: DenoiseContext, src: DenoiseContext, dst_noise: torch.Tensor, noise: torch.Tensor
) -> None:
    """The first B rows of the static buffers <- the call's inputs (B = its batch)."""
    b = noise.shape[0]
    for d, s in zip(dst.k, src.k):
        d[:b].copy_(s)
    for d, s in zip(dst.v, src.v):
        d[:b].copy_(s)
    for d, s in zip(dst[2:], src[2:]):
        d[:b].copy_(s)
    dst_noise[:b].copy_(noise)


def synthetic_context(policy: T2MemPolicy, seed: int = 0) -> tuple[DenoiseContext, torch.Tensor]:
    """The denoise context of one random observation read with W0 (batch 1), and noise [1,H,A]."""
    cfg = policy.cfg
    rng = np.random.default_rng(seed)
    s = cfg.vision.image_size
    raw = {
        "images": {c: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for c in cfg.cameras},
        "state": rng.normal(size=cfg.proprio_dim).astype(np.float32),
        "prompt": "warm up",
    }
    with torch.no_grad():
        obs = policy.prepare([raw])
        prefix = policy.encode_prefix(obs)
        iface = policy.interface_pass(prefix, policy.new_state(1))
        ctx = policy.denoise_context(prefix, iface, obs.state)
    noise = policy.make_noise(1, torch.Generator(device="cpu").manual_seed(seed))
    return ctx, noise


INSTALL_MODES = ("auto", "graph", "eager", "traced", "off")


def install(
    policy: T2MemPolicy, mode: str, buckets: Sequence[int] = BUCKETS, workers: int | None = None
) -> DenoiseGraphs | TracedDenoiser | None:
    """Set ``policy.denoiser`` for ``mode`` and warm it up; returns it (None for "off": the
    unpadded eager loop). "graph" / "eager": ``DenoiseGraphs`` at ``buckets``; "traced" (CPU):
    ``t2mem.traced.TracedDenoiser`` split over up to ``workers`` threads, checked bit for bit
    against the eager loop first (``TraceMismatch``). "auto": "graph" on CUDA; on a CPU "traced"
    where its check passes and it is not slower than the eager loop at 1 row (measured here, 3
    alternated runs each), else "off" (a log line says why; the traced denoiser's
    ``chosen_because`` keeps the measurement)."""
    from t2mem.traced import TracedDenoiser  # (it builds on this module's helpers)

    if mode not in INSTALL_MODES:
        raise GraphModeError(f"mode: expected one of {list(INSTALL_MODES)}, got {mode!r}")
    if mode == "auto" and policy.device.type == "cuda":
        mode = "graph"
    if mode == "auto":
        policy.denoiser = None
        traced = _traced_if_faster(policy, workers)
        if traced is None:
            return None
        mode, denoiser = "traced", traced
    elif mode == "traced":
        denoiser = TracedDenoiser(policy, workers)
        denoiser.check()
    elif mode == "off":
        policy.denoiser = None
        return None
    else:
        denoiser = DenoiseGraphs(policy, buckets, mode)
    denoiser.warm_up()
    policy.denoiser = denoiser
    return denoiser


def _traced_if_faster(policy: T2MemPolicy, workers: int | None) -> TracedDenoiser | None:
    """ "auto" on a CPU: the traced loop where it matches the eager loop and is not slower (the
    measurement is logged and kept as the denoiser's ``chosen_because``)."""
    from t2mem.traced import TracedDenoiser

    try:
        traced = TracedDenoiser(policy, workers)
        traced.check()
    except (RuntimeError, ValueError) as err:  # a model the trace does not fit: the eager loop
        log.warning("denoise loop: eager, unpadded (the traced loop failed its check: %s)", err)
        return None
    faster, traced_ms, eager_ms = traced.faster_than_eager()
    measured = f"at 1 row traced {traced_ms:.1f} ms, eager {eager_ms:.1f} ms"
    if not faster:
        log.warning("denoise loop: eager, unpadded (the traced loop was slower: %s)", measured)
        traced.close()
        return None
    traced.chosen_because = measured
    return traced
