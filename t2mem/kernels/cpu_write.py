"""The fused CPU write (``cpu_write.c``): build, load and call.

The C source is compiled on first use for this machine (``t2mem.kernels.build``: ``$CC``,
``-O3 -march=native``, cached by source, flags, compiler and CPU) and loaded with ctypes. The
build fits the machine: 8-lane vectors and 6x2 register tiles on AVX2, 16 lanes on AVX-512, its
K panels sized from the L1 it reads at load (``Kernel.info`` says which). ``build(lanes=,
l1_bytes=)`` makes a forced variant (tests hold each to the reference). Without a compiler
``available()`` is False and callers keep the torch closed form (``t2mem.memory.write``), which
computes the same rule; which of the two serves is chosen by measurement in
``t2mem.kernels.dispatch``.

``write_layers`` runs one write per layer for every (layer, episode, head) in a single call that
releases the GIL: serving, in place, FP32 on the CPU, no autograd.
"""

from __future__ import annotations

import ctypes
import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from t2mem.kernels.build import KernelUnavailable, shared_library
from t2mem.memory import FastState, WriteStats

log = logging.getLogger(__name__)

__all__ = ["Kernel", "KernelUnavailable", "Unsupported", "available", "build", "native", "write_layers"]

SOURCE = Path(__file__).with_name("cpu_write.c")
LANES = 16  # N, d and h must be multiples of this (whichever vector width the build has)
NSTATS = len(WriteStats._fields)

_lock = threading.Lock()
_kernels: dict[tuple[int | None, int | None], Kernel] = {}
_errors: dict[tuple[int | None, int | None], str] = {}
_P = ctypes.POINTER(ctypes.c_void_p)


class Unsupported(ValueError):
    """States or keys the kernel does not take (see ``supports``); raised before anything is
    written, so a caller may fall back to the torch closed form."""


def sizes_fit(n: int, d: int, h: int) -> bool:
    """Whether N tokens, head width d and hidden width h suit the kernel (multiples of 16)."""
    return not (n % LANES or d % LANES or h % LANES)


@dataclass(frozen=True)
class Kernel:
    """One loaded build of ``cpu_write.c``: its vector width and what it was fitted to."""

    lib: ctypes.CDLL
    path: Path
    lanes: int  # FP32 lanes per vector (8: AVX2 and others, 16: AVX-512)
    info: str  # e.g. "8 lanes, tiles 6x2, 5x2 vectors, L1 32 KiB, L2 512 KiB"

    def task_bytes(self, n: int, d: int, h: int, adaptive: bool = True) -> int:
        """Bytes one (layer, episode, head) task keeps hot: scratch, state and (adaptive) W0."""
        return int(self.lib.t2mem_task_bytes(n, d, h, int(adaptive)))

    def write_layers(self, *args, **kw) -> list[WriteStats]:
        """``write_layers`` (the module function) with this build."""
        return write_layers(*args, kernel=self, **kw)


def build(lanes: int | None = None, l1_bytes: int | None = None) -> Kernel:
    """The kernel built for this machine (``lanes=None``: the width its ``-march=native``
    targets; ``l1_bytes=None``: the L1 read at load), or a forced variant. Built once per
    variant and process. Raises ``KernelUnavailable`` (no compiler, failed build) and
    ValueError for lanes other than 8, 16."""
    if lanes not in (None, 8, 16):
        raise ValueError(f"lanes: expected 8, 16 or None (the machine's), got {lanes!r}")
    if l1_bytes is not None and l1_bytes < 1024:
        raise ValueError(f"l1_bytes: expected at least 1024 or None (the machine's), got {l1_bytes!r}")
    key = (lanes, l1_bytes)
    with _lock:
        if key in _kernels:
            return _kernels[key]
        if key in _errors:
            raise KernelUnavailable(_errors[key])
        defines = [f"T2MEM_VL={lanes}"] * (lanes is not None) + [f"T2MEM_L1_BYTES={l1_bytes}"] * (
            l1_bytes is not None
        )
        try:
            path = shared_library(SOURCE, defines)
            lib = ctypes.CDLL(str(path))
        except (KernelUnavailable, OSError) as exc:
            _errors[key] = str(exc)
            log.info("fused CPU write unavailable: %s", exc)
            raise KernelUnavailable(str(exc)) from exc
        fn = lib.t2mem_write_fp32
        fn.argtypes = (
            [ctypes.c_int] * 6
            + [_P] * 10
            + [ctypes.c_void_p] * 2
            + [ctypes.c_int, ctypes.c_void_p, ctypes.c_int]
        )
        fn.restype = ctypes.c_int
        lib.t2mem_task_bytes.argtypes = [ctypes.c_int] * 4
        lib.t2mem_task_bytes.restype = ctypes.c_long
        buf = ctypes.create_string_buffer(256)
        lib.t2mem_kernel_info(buf, len(buf))
        kernel = Kernel(lib, path, int(lib.t2mem_lanes()), buf.value.decode())
        _kernels[key] = kernel
        return kernel


def native() -> Kernel:
    """The build for this machine (see ``build``)."""
    return build()


def available() -> bool:
    """Whether the fused write is built and loadable here (builds it on the first call)."""
    try:
        native()
    except KernelUnavailable:
        return False
    return True


def unavailable_reason() -> str | None:
    """Why ``available()`` is False (None when it is True)."""
    return None if available() else _errors.get((None, None))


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
    kernel: Kernel | None = None,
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
        kernel: the build to run (default ``native()``).
    Returns: per layer ``WriteStats`` (fields [B,H], FP32), as ``t2mem.memory.write`` gives.
    Raises ValueError (naming the argument) for inputs that do not fit, ``Unsupported`` (a
    ValueError) for states or keys the kernel does not take; nothing is written then.
    Cost per episode and layer: about 7 H N d h multiply-adds, one read of W and W0 and one
    write of W; the GIL is released for the whole call.
    """
    lib = (kernel or native()).lib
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
