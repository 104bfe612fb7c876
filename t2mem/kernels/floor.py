"""The physical floor of the memory write on this machine: FLOPs, bytes, FMA peak, bandwidth.

- FLOPs per episode (all layers): 2 (7 N d h + 3 N^2 (h + d)) H L, the multiply-adds of the
  closed form (``cpu_write.c``'s header counts them).
- Bytes per episode: the write reads W and writes it back, and reads W0 once per (layer, head)
  per batch: (2 + 1/B) x the state.
- FMA peak: ``fma_probe.c``, 12 independent chains of packed FMAs over registers at the
  kernel's vector width, on ``threads`` threads at once (ctypes releases the GIL), timed.
- Bandwidth: from the timed copy of one episode's state (it reads and writes the state once).
The floor is max(compute, memory) (they overlap): a write at k x the floor is k x from the limit.
"""

from __future__ import annotations

import ctypes
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from t2mem.kernels.build import shared_library

SOURCE = Path(__file__).with_name("fma_probe.c")


def write_flops(layers: int, heads: int, tokens: int, d: int, h: int) -> int:
    """FLOPs of one episode's write (2 per multiply-add)."""
    return 2 * (7 * tokens * d * h + 3 * tokens * tokens * (h + d)) * heads * layers


def write_bytes(state_bytes: int, batch: int) -> float:
    """Bytes moved per episode: W read and written, W0 read once per batch."""
    return (2.0 + 1.0 / batch) * state_bytes


def _probe() -> ctypes._CFuncPtr:
    lib = ctypes.CDLL(str(shared_library(SOURCE)))
    fn = lib.t2mem_fma_probe
    fn.argtypes = [ctypes.c_long, ctypes.c_float, ctypes.POINTER(ctypes.c_float)]
    fn.restype = ctypes.c_double
    return fn


def fma_gflops(threads: int, iters: int = 4_000_000, repeats: int = 3) -> float:
    """Measured FP32 FMA throughput of ``threads`` cores at once, GFLOP/s (best of ``repeats``;
    each probe call runs ``iters`` steps of 12 FMAs, about 0.05 s on one core of 3 GHz)."""
    fn = _probe()
    best = 0.0
    for _ in range(repeats):
        best = max(best, _fma_round(fn, threads, iters))
    return best


def _fma_round(fn, threads: int, iters: int) -> float:
    """One timed round of the probe on ``threads`` threads started together, GFLOP/s."""
    sinks = [ctypes.c_float() for _ in range(threads)]
    flops = [0.0] * threads
    start = threading.Barrier(threads + 1)

    def run(i: int) -> None:
        start.wait()
        flops[i] = fn(iters, 1.0 + i, ctypes.byref(sinks[i]))

    pool = [threading.Thread(target=run, args=(i,)) for i in range(threads)]
    for t in pool:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in pool:
        t.join()
    return sum(flops) / (time.perf_counter() - t0) / 1e9


@dataclass(frozen=True)
class Floor:
    """The write's floor at one batch size, per episode."""

    flops: int
    bytes: float
    gflops: float  # measured FMA peak
    gbps: float  # measured copy bandwidth (bytes read + written per second / 1e9)

    @property
    def compute_ms(self) -> float:
        return self.flops / (self.gflops * 1e9) * 1e3

    @property
    def memory_ms(self) -> float:
        return self.bytes / (self.gbps * 1e9) * 1e3

    @property
    def ms(self) -> float:
        return max(self.compute_ms, self.memory_ms)
