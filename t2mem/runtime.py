"""Process-level settings for CPU inference, and building a policy straight on its device.

glibc's malloc serves large requests with fresh ``mmap`` pages and returns freed memory to the
kernel, so every state-sized temporary page-faults again (a 36 MiB clone costs ~12 ms against
~2 ms for a copy into an existing buffer). ``tune_allocator`` keeps freed memory in the process
instead: requests up to 32 MiB (glibc's largest threshold) come from the heap and the heap is
never trimmed. The serving process and the benchmarks call it once at start-up; it is a no-op
(reported as such) where glibc's ``mallopt`` is unavailable.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os

import torch

from t2mem.config import get_config
from t2mem.policy import T2MemPolicy

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 * 2**20  # glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit systems

_tuned: str | None = None


def tune_allocator() -> str:
    """Configure glibc malloc for large, short-lived tensors. Returns a description of what was set."""
    global _tuned
    if _tuned is not None:
        return _tuned
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        _tuned = "default (mallopt unavailable)"
        return _tuned
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok_mmap = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) == 1
    ok_trim = mallopt(M_TRIM_THRESHOLD, ctypes.c_int(2**31 - 1).value) == 1
    mmap_note = "set" if ok_mmap else "refused"
    trim_note = "off" if ok_trim else "refused"
    _tuned = f"glibc mallopt: mmap threshold 32 MiB {mmap_note}, trim {trim_note}"
    return _tuned


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the platform has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity masks here
        return os.cpu_count() or 1


def freeze_long_lived_objects() -> None:
    """Move every object alive now (the imported modules, the loaded model) out of the cyclic
    garbage collector's reach (``gc.freeze``).

    Call once a long-running process has built what it keeps: its full collections then walk
    only what was created since (shorter pauses while it serves), and its exit skips them (about
    0.6 s at interpreter shutdown with torch and the server's modules loaded). Reference counting
    still frees a frozen object that loses its last reference.
    """
    gc.collect()  # start-up garbage is freed, not frozen
    gc.freeze()


def build_policy(
    name: str, device: torch.device, dtype: torch.dtype = torch.float32, seed: int = 0
) -> T2MemPolicy:
    """A randomly initialized policy of config ``name``, allocated once, directly on ``device``
    (meta -> empty -> init: no second copy of the weights), cast to ``dtype`` (W0, rho and the fast
    state stay FP32), in eval mode."""
    policy = T2MemPolicy(get_config(name), device="meta").to_empty(device=device)
    policy.initialize(seed)
    if dtype != torch.float32:
        policy.cast_weights(dtype)
    return policy.eval()


def available_bytes(device: torch.device) -> int:
    """Free memory on ``device``: CUDA free memory, or MemAvailable of /proc/meminfo (0 if unknown)."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def require_device(name: str | None) -> str | None:
    """None when the ``--device`` value ``name`` (None, "auto", "cpu", "cuda") can run here, else
    the message saying why not."""
    if name == "cuda" and not torch.cuda.is_available():
        return "--device cuda: no CUDA device is available (torch.cuda.is_available() is False)"
    return None


def resolve_device(name: str | None) -> torch.device:
    """The device a ``--device`` value names: "auto" / None is CUDA when available, else the CPU."""
    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
