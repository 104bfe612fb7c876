"""Compile a C source of this folder for this machine and cache the shared library.

Sources are compiled with the system C compiler (``$CC``, else ``cc``) for this machine
(``-O3 -march=native``) into a cache folder (``$T2MEM_KERNEL_CACHE``, else
``~/.cache/t2mem/kernels``; the temp folder when that is not writable), keyed by a hash of the
source, the flags (with any ``-D`` defines of a variant), the compiler and the CPU.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-ffp-contract=fast", "-shared", "-fPIC", "-pthread")


class KernelUnavailable(RuntimeError):
    """A kernel cannot run here (no compiler, or a failed build)."""


def cache_dir() -> Path:
    root = os.environ.get("T2MEM_KERNEL_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "t2mem" / "kernels"


def compiler() -> str | None:
    """The C compiler's path (``$CC``, else ``cc``), or None when there is none."""
    return shutil.which(os.environ.get("CC") or "cc")


def cpu_signature() -> str:
    """What ``-march=native`` depends on: the CPU's model and feature flags (Linux), else the
    platform's processor string."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine() + platform.processor()
    keep = [line for line in text.splitlines() if line.startswith(("model name", "flags"))]
    return "\n".join(dict.fromkeys(keep))  # one line of each kind (every core repeats them)


def shared_library(source: Path, defines: Sequence[str] = ()) -> Path:
    """The path of ``source`` built as a shared library with ``-D`` ``defines`` (built on the
    first call, then found in the cache). Raises ``KernelUnavailable`` naming the cause."""
    cc = compiler()
    if cc is None:
        raise KernelUnavailable("no C compiler (set $CC, or install gcc)")
    flags = (*FLAGS, *(f"-D{d}" for d in defines))
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout
    stamp = " ".join((cc, *flags, version, cpu_signature()))
    key = hashlib.sha256(source.read_bytes() + stamp.encode()).hexdigest()[:16]
    name = f"{source.stem}-{key}.so"
    for folder in (cache_dir(), Path(tempfile.gettempdir()) / f"t2mem-kernels-{os.getuid()}"):
        if (folder / name).exists():
            return folder / name
        try:
            folder.mkdir(parents=True, exist_ok=True)
            return _compile(cc, flags, source, folder / name)
        except OSError:  # an unwritable cache folder: the next one
            continue
    raise KernelUnavailable(f"no writable folder to build {source.name} in (set T2MEM_KERNEL_CACHE)")


def _compile(cc: str, flags: Sequence[str], source: Path, target: Path) -> Path:
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        built = Path(tmp) / target.name
        proc = subprocess.run(
            [cc, *flags, str(source), "-o", str(built), "-lm"], capture_output=True, text=True
        )
        if proc.returncode != 0:
            raise KernelUnavailable(f"{cc} failed to build {source.name}:\n{proc.stderr.strip()}")
        os.replace(built, target)  # atomic: concurrent builders agree on one file
    return target
