"""The fused CPU write (``cpu_write.c``): build, load and call.

The C source is compiled on first use with the system C compiler (``$CC``, else ``cc``) for
this machine (``-O3 -march=native``) into a cache folder (``$T2MEM_KERNEL_CACHE``, else
``~/.cache/t2mem/kernels``; the temp folder when that is not writable), keyed by a hash of the
source, the flags, the compiler and the CPU, and loaded with ctypes. Without a compiler, or with
``T2MEM_FUSED_WRITE=0``, ``available()`` is False and callers keep the torch closed form
(``t2mem.memory.write``), which computes the same rule.

``write_layers`` runs one write per layer for every (layer, episode, head) in a single call that
releases the GIL: serving, in place, FP32 on the CPU, no autograd.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

import torch

from t2mem.memory import FastState, WriteStats

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("cpu_write.c")
FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-ffp-contract=fast", "-shared", "-fPIC", "-pthread")
LANES = 16  # N, d and h must be multiples of this
NSTATS = len(WriteStats._fields)
ENV_SWITCH = "T2MEM_FUSED_WRITE"

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_error: str | None = None
_P = ctypes.POINTER(ctypes.c_void_p)


class KernelUnavailable(RuntimeError):
    """The fused write cannot run here (no compiler, a failed build, or switched off)."""


class Unsupported(ValueError):
    """States or keys the kernel does not take (see ``supports``); raised before anything is
    written, so a caller may fall back to the torch closed form."""


def sizes_fit(n: int, d: int, h: int) -> bool:
    """Whether N tokens, head width d and hidden width h suit the kernel (multiples of 16)."""
    return not (n % LANES or d % LANES or h % LANES)


def _cache_dir() -> Path:
    root = os.environ.get("T2MEM_KERNEL_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "t2mem" / "kernels"


def _compiler() -> str | None:
    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc)


def _cpu_signature() -> str:
    """What ``-march=native`` depends on: the CPU's model and feature flags (Linux), else the
    platform's processor string."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine() + platform.processor()
    keep = [line for line in text.splitlines() if line.startswith(("model name", "flags"))]
    return "\n".join(dict.fromkeys(keep))  # one line of each kind (every core repeats them)


def _build(cc: str) -> Path:
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout
    stamp = " ".join((cc, *FLAGS, version, _cpu_signature()))
    key = hashlib.sha256(SOURCE.read_bytes() + stamp.encode()).hexdigest()[:16]
    name = f"cpu_write-{key}.so"
    for folder in (_cache_dir(), Path(tempfile.gettempdir()) / f"t2mem-kernels-{os.getuid()}"):
        if (folder / name).exists():
            return folder / name
        try:
            folder.mkdir(parents=True, exist_ok=True)
            return _compile(cc, folder / name)
        except OSError:  # an unwritable cache folder: the next one
            continue
    raise KernelUnavailable(f"no writable folder to build {SOURCE.name} in (set T2MEM_KERNEL_CACHE)")


def _compile(cc: str, target: Path) -> Path:
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        built = Path(tmp) / target.name
        proc = subprocess.run(
            [cc, *FLAGS, str(SOURCE), "-o", str(built), "-lm"], capture_output=True, text=True
        )
        if proc.returncode != 0:
            raise KernelUnavailable(f"{cc} failed to build {SOURCE.name}:\n{proc.stderr.strip()}")
        os.replace(built, target)  # atomic: concurrent builders agree on one file
    return target


def _load() -> ctypes.CDLL:
    global _lib, _error
    with _lock:
        if _lib is not None:
            return _lib
        if _error is not None:
            raise KernelUnavailable(_error)
        try:
            if os.environ.get(ENV_SWITCH, "1") == "0":
                raise KernelUnavailable(f"switched off by {ENV_SWITCH}=0")
            cc = _compiler()
            if cc is None:
                raise KernelUnavailable("no C compiler (set $CC, or install gcc)")
            lib = ctypes.CDLL(str(_build(cc)))
        except (KernelUnavailable, OSError) as exc:
            _error = str(exc)
            log.info("fused CPU write unavailable: %s", _error)
            raise KernelUnavailable(_error) from exc
        fn = lib.t2mem_write_fp32
        fn.argtypes = (
            [ctypes.c_int] * 6
            + [_P] * 10
            + [ctypes.c_void_p] * 2
            + [ctypes.c_int, ctypes.c_void_p, ctypes.c_int]
        )
        fn.restype = ctypes.c_int
        _lib = lib
        return lib


def available() -> bool:
    """Whether the fused write is built and loadable here (builds it on the first call)."""
    try:
        _load()
    except KernelUnavailable:
        return False
    return True


def unavailable_reason() -> str | None:
    """Why ``available()`` is False (None when it is True)."""
    return None if available() else _error


def supports(states: Sequence[FastState], keys: Sequence[torch.Tensor]) -> bool:
    """Whether these per-layer states and keys fit the kernel: FP32 on the CPU, contiguous
    fields of equal batch, no autograd, and N, d, h multiples of 16."""
    if torch.is_grad_enabled() or not states or len(keys) != len(states):
        return False
    try:
        _check_keys(keys, _state_ptrs(states, keys[0].shape[-2])[1])
    except Unsupported:
        return False
    return True


def _check_keys(keys: Sequence[torch.Tensor], sizes: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    """The keys' shape [B,H,N,d] for states of (B, H, d, h); Unsupported if a key differs."""
    b, heads, d, _ = sizes
    want = (b, heads, keys[0].shape[-2], d)
    for k in keys:
        if k.shape != want:
            raise Unsupported(f"keys: expected shape {want} for these states, got {tuple(k.shape)}")
    return want


def _fits(t: torch.Tensor) -> bool:
    return t.is_cpu and t.dtype is torch.float32 and t.is_contiguous()


def _state_ptrs(states: Sequence[FastState], n: int) -> tuple[list[list[int]], tuple[int, int, int, int]]:
    """Per field, the data pointers of every layer's states; and (B, H, d, h). Unsupported if
    a state does not fit (see ``supports``)."""
    b, heads, d, h = states[0].w1.shape
    if not sizes_fit(n, d, h):
        raise Unsupported(f"sizes N={n}, d={d}, h={h}: expected multiples of {LANES}")
    shapes = ((b, heads, d, h), (b, heads, h), (b, heads, h, d), (b, heads, d))
    ptrs: list[list[int]] = [[], [], [], []]
    for s in states:
        for i, (t, shape) in enumerate(zip(s, shapes)):
            if t.shape != shape or not _fits(t) or t.requires_grad:
                raise Unsupported(
                    f"states: expected contiguous FP32 CPU tensors without grad, {FastState._fields[i]} "
                    f"of shape {shape}; got {t.dtype} {tuple(t.shape)} on {t.device}"
                )
            ptrs[i].append(t.data_ptr())
    return ptrs, (b, heads, d, h)


def _array(ptrs: Sequence[int]):
    return ctypes.cast((ctypes.c_void_p * len(ptrs))(*ptrs), _P)


def _inputs(tensors: Sequence[torch.Tensor], shape: tuple[int, ...], name: str, keep: list) -> list[int]:
    """Data pointers of FP32 contiguous copies (made only where needed) of ``tensors``."""
    out = []
    for t in tensors:
        if t.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
        if not _fits(t):
            t = t.detach().to("cpu", torch.float32).contiguous()
            keep.append(t)
        out.append(t.data_ptr())
    return out


_init_arrays: dict[tuple[int, ...], tuple] = {}  # W0 pointer arrays by pointers (W0 rarely changes)


def _init_ptrs(inits: Sequence[FastState], heads: int, d: int, h: int, keep: list) -> tuple:
    shapes = ((heads, d, h), (heads, h), (heads, h, d), (heads, d))
    fields = []
    for i, shape in enumerate(shapes):
        ts = []
        for init in inits:
            t = init[i]
            if t.numel() != math.prod(shape) or t.shape[-len(shape) :] != shape:
                raise ValueError(
                    f"inits: {FastState._fields[i]}: expected shape [1,{','.join(map(str, shape))}], "
                    f"got {tuple(t.shape)}"
                )
            ts.append(t)
        fields.append(_inputs(ts, ts[0].shape, "inits", keep) if ts else [])
    key = tuple(p for f in fields for p in f)
    arrays = _init_arrays.get(key)
    if arrays is None:
        if len(_init_arrays) > 64:
            _init_arrays.clear()
        arrays = tuple(_array(f) for f in fields)
        if not keep:  # only pointers of tensors that outlive the call are worth caching
            _init_arrays[key] = arrays
    return arrays


def write_layers(
    states: Sequence[FastState],
    inits: Sequence[FastState],
    keys: Sequence[torch.Tensor],
    values: Sequence[torch.Tensor],
    multipliers: Sequence[float] | torch.Tensor,
    *,
    adaptive: bool = True,
    mask: torch.Tensor | None = None,
    threads: int | None = None,
) -> list[WriteStats]:
    """One write per layer, committed into ``states`` in place (the fused kernel).

    Args:
        states: per layer, fields [B,H,...] FP32 contiguous on the CPU (see ``supports``).
        inits: per layer W0, fields [1,H,...] (or [H,...]).
        keys, values: per layer [B,H,N,d].
        multipliers: per layer 0.5 softplus(rho) (a float each, or a tensor [L]).
        adaptive: False is the beta = 1 control. mask: optional [B] bool; False rows keep
            their state bit-exactly and get step 0.
        threads: worker threads (default ``torch.get_num_threads()``).
    Returns: per layer ``WriteStats`` (fields [B,H], FP32), as ``t2mem.memory.write`` gives.
    Raises ValueError (naming the argument) for inputs that do not fit, ``Unsupported`` (a
    ValueError) for states or keys the kernel does not take; nothing is written then.
    Cost per episode and layer: about 7 H N d h multiply-adds, one read of W and W0 and one
    write of W; the GIL is released for the whole call.
    """
    lib = _load()
    layers = len(states)
    if not (layers == len(inits) == len(keys) == len(values) == len(multipliers)) or not layers:
        raise ValueError("write_layers: states, inits, keys, values and multipliers differ in length")
    if torch.is_grad_enabled() and any(t.requires_grad for t in (*keys, *values)):
        raise ValueError("write_layers: autograd is on; the fused write is for serving (no_grad)")
    n = keys[0].shape[-2]
    fields, sizes = _state_ptrs(states, n)
    kv_shape = _check_keys(keys, sizes)
    b, heads, d, h = sizes
    if len(set(fields[0])) != layers:
        raise ValueError("states: two layers share storage; each layer's state must be its own")
    keep: list = []  # converted inputs: alive until the kernel returns
    kp = _array(_inputs(keys, kv_shape, "keys", keep))
    vp = _array(_inputs(values, kv_shape, "values", keep))
    w0 = _init_ptrs(inits, heads, d, h, keep)
    mult = torch.as_tensor(multipliers, dtype=torch.float32).detach().to("cpu").contiguous()
    if mult.shape != (layers,):
        raise ValueError(
            f"multipliers: expected {layers} values (one per layer), got shape {tuple(mult.shape)}"
        )
    mask_arg = None
    if mask is not None:
        if mask.dtype != torch.bool or mask.shape != (b,):
            raise ValueError(
                f"mask: expected a bool tensor of shape ({b},), got {mask.dtype} {tuple(mask.shape)}"
            )
        m = mask.to("cpu", torch.uint8).contiguous()
        keep.append(m)
        mask_arg = m.data_ptr()
    stats = torch.empty(layers, NSTATS, b, heads, dtype=torch.float32)  # [L,stat,B,H]
    if b == 0:
        return [WriteStats(*layer.unbind(0)) for layer in stats.unbind(0)]
    nthreads = torch.get_num_threads() if threads is None else threads
    rc = lib.t2mem_write_fp32(
        layers, b, heads, n, d, h, *(_array(f) for f in fields), *w0, kp, vp,
        mult.data_ptr(), mask_arg, int(adaptive), stats.data_ptr(), nthreads,
    )  # fmt: skip
    if rc == -1:
        raise MemoryError("fused write: no thread could allocate its scratch memory")
    if rc != 0:
        raise ValueError(f"fused write: sizes N={n}, d={d}, h={h} are not multiples of {LANES}")
    return [WriteStats(*layer.unbind(0)) for layer in stats.unbind(0)]
