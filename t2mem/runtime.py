"""Process-level settings for CPU inference.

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
