"""What this CPU is, as the write's kernels and benchmarks report it: model, vector ISA, caches."""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class CpuInfo:
    """The CPU's model name, its widest FP32 vector ISA, and per-core cache sizes (bytes; 0
    when unknown)."""

    model: str  # e.g. "AMD EPYC"
    isa: str  # "avx512f", "avx2+fma", "avx", "sse" or the machine name (non-x86)
    cores: int
    l1d_bytes: int
    l2_bytes: int
    l3_bytes: int

    def summary(self) -> str:
        """One line, e.g. "AMD EPYC (avx2+fma, 2 cores, L1d 32 KiB, L2 512 KiB, L3 32 MiB)"."""
        return (
            f"{self.model} ({self.isa}, {self.cores} cores, L1d {_size(self.l1d_bytes)}, "
            f"L2 {_size(self.l2_bytes)}, L3 {_size(self.l3_bytes)})"
        )


def _size(n: int) -> str:
    if n <= 0:
        return "?"
    return f"{n // 2**20} MiB" if n >= 2**20 and n % 2**20 == 0 else f"{n // 1024} KiB"


def isa_from_flags(flags: set[str], machine: str = "x86_64") -> str:
    """The widest FP32 vector ISA these /proc/cpuinfo flags name."""
    if "avx512f" in flags:
        return "avx512f"
    if "avx2" in flags:
        return "avx2+fma" if "fma" in flags else "avx2"
    if "avx" in flags:
        return "avx"
    if "sse2" in flags or "sse" in flags:
        return "sse"
    return machine


def _sysfs_cache(level: int, kinds: tuple[str, ...]) -> int:
    """Per-core cache size at ``level`` from /sys (index*/level, type, size), 0 if unknown."""
    root = Path("/sys/devices/system/cpu/cpu0/cache")
    for index in sorted(root.glob("index*")):
        try:
            if (
                int((index / "level").read_text()) != level
                or (index / "type").read_text().strip() not in kinds
            ):
                continue
            text = (index / "size").read_text().strip().upper()
        except (OSError, ValueError):
            continue
        scale = {"K": 1024, "M": 2**20, "G": 2**30}.get(text[-1:], 1)
        digits = text.rstrip("KMG")
        if digits.isdigit():
            return int(digits) * scale
    return 0


def _sysconf(name: str) -> int:
    try:
        value = os.sysconf(name)
    except (ValueError, OSError):
        return 0
    return max(int(value), 0)


def cpu_info() -> CpuInfo:
    """This machine's CPU (Linux: /proc/cpuinfo and /sys; elsewhere what ``platform`` gives)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model == (platform.processor() or platform.machine()):
                model = value.strip()
            elif key.strip() in ("flags", "Features") and not flags:
                flags = set(value.split())
    except OSError:
        pass
    l1 = _sysfs_cache(1, ("Data", "Unified")) or _sysconf("SC_LEVEL1_DCACHE_SIZE")
    l2 = _sysfs_cache(2, ("Unified", "Data")) or _sysconf("SC_LEVEL2_CACHE_SIZE")
    l3 = _sysfs_cache(3, ("Unified", "Data")) or _sysconf("SC_LEVEL3_CACHE_SIZE")
    return CpuInfo(model, isa_from_flags(flags, platform.machine()), os.cpu_count() or 1, l1, l2, l3)
