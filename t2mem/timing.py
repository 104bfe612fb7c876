"""Per-stage wall-clock timings of policy calls (milliseconds).

Stages of the policy: ``prefix`` (ViT + VLM KV cache), ``interface`` (interface attention,
memory reads, fusion and bindings), ``denoise`` (the Euler loop through the action expert),
``write`` (the memory write). With ``sync=True`` the device is synchronized at each stage
boundary, so a stage's time includes its queued GPU work (what the paper's profiling does);
without it, GPU stages measure only the launch time. On a CPU both are the same.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import torch

STAGES = ("prefix", "interface", "denoise", "write")


def synchronize(device: torch.device | str | None) -> None:
    """Wait for queued work on a CUDA device; no-op elsewhere."""
    dev = torch.device(device) if device is not None else None
    if dev is not None and dev.type == "cuda":
        torch.cuda.synchronize(dev)


class StageTimer:
    """Accumulates ms per stage: ``with timer.stage("prefix"): ...``; read ``timer.ms``."""

    def __init__(self, sync: bool = False, device: torch.device | str | None = None):
        self.sync = sync
        self.device = device
        self.ms: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        if self.sync:
            synchronize(self.device)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.sync:
                synchronize(self.device)
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t0) * 1e3

    @property
    def total(self) -> float:
        return sum(self.ms.values())
