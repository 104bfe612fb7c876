"""openpi's msgpack-numpy frames: what ``openpi_client.msgpack_numpy`` packs and unpacks, read and
written here without importing it (never pickle).

An array is a map with bytes keys ``{b"__ndarray__": True, b"data": <raw C-order bytes>,
b"dtype": <numpy dtype.str, e.g. "<f4">, b"shape": [d0, d1, ...]}``; a numpy scalar is
``{b"__npgeneric__": True, b"data": <the Python value>, b"dtype": <dtype.str>}``; everything else
is plain msgpack (str keys, bytes as bin). Only bool, integer and floating dtypes travel: object,
void (structured), complex, string and datetime dtypes are refused with ``invalid_argument`` naming
the field, and so are a shape that does not match the data's length, more than ``MAX_DIMS``
dimensions, and documents nested deeper than ``MAX_DEPTH``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from t2mem_protos.bounds import scan_msgpack
from t2mem_protos.errors import T2MemError, invalid
from t2mem_protos.wire import MAX_DIM, MAX_DTYPE_NAME, check_text

NDARRAY = b"__ndarray__"
NPGENERIC = b"__npgeneric__"
ALLOWED_KINDS = frozenset("biuf")  # bool, signed, unsigned, floating
MAX_DIMS = 8
MAX_DEPTH = 16
_EXPECTED_DTYPE = "a bool, integer or floating dtype of at most 8 bytes (not object, void or complex)"


class _Refused(Exception):
    """Raised inside msgpack's object hook; becomes ``invalid_argument`` for the field."""

    def __init__(self, expected: str, got: object) -> None:
        super().__init__(expected)
        self.expected = expected
        self.got = got


def _dtype(value: object) -> np.dtype:
    """The dtype of a ``dtype.str`` value (``"<f4"``, ``"|u1"``), refusing every non-numeric kind."""
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str):
        raise _Refused("a dtype string such as '<f4'", type(value).__name__)
    if len(value) > MAX_DTYPE_NAME:
        raise _Refused(f"a dtype string of at most {MAX_DTYPE_NAME} characters", f"{len(value)} characters")
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError, MemoryError):
        raise _Refused(_EXPECTED_DTYPE, repr(value)[:40]) from None
    if (
        dtype.kind not in ALLOWED_KINDS
        or dtype.fields is not None
        or dtype.subdtype is not None
        or dtype.itemsize > 8
    ):
        raise _Refused(_EXPECTED_DTYPE, f"dtype {value!r}")
    return dtype


def _array(obj: Mapping[bytes, Any]) -> np.ndarray:
    """A read-only array over the frame's bytes (no copy). Cost: O(1) beyond msgpack's own copy."""
    dtype = _dtype(obj.get(b"dtype"))
    shape = obj.get(b"shape")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_DIMS:
        raise _Refused(f"a shape of at most {MAX_DIMS} dimensions", repr(shape)[:60])
    if not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < MAX_DIM for d in shape):
        raise _Refused(f"a shape of integers in [0, {MAX_DIM})", repr(shape)[:60])
    data = obj.get(b"data")
    if not isinstance(data, (bytes, bytearray)):
        raise _Refused("array bytes in 'data'", type(data).__name__)
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise _Refused(f"{expected} bytes for {dtype.str} {list(shape)}", f"{len(data)} bytes")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _generic(obj: Mapping[bytes, Any]) -> np.generic:
    dtype = _dtype(obj.get(b"dtype"))
    value = obj.get(b"data")
    if not isinstance(value, (bool, int, float)):
        raise _Refused("a bool, integer or float scalar", type(value).__name__)
    try:
        return dtype.type(value)
    except (OverflowError, ValueError):
        raise _Refused(f"a value that fits {dtype.str}", repr(value)[:40]) from None


def _decode(value: Any, where: str, depth: int) -> Any:
    """``value`` with its array and scalar maps as numpy values and every string checked as UTF-8
    text; ``where`` names it in errors."""
    if isinstance(value, str):
        return check_text(value, where)
    if depth > MAX_DEPTH:
        raise invalid(where, f"maps and lists nested at most {MAX_DEPTH} levels deep", "deeper")
    if isinstance(value, dict):
        try:
            if NDARRAY in value:
                return _array(value)
            if NPGENERIC in value:
                return _generic(value)
        except _Refused as err:
            raise invalid(where, err.expected, err.got) from None
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise invalid(where, "string keys", f"key {key!r:.40}")
            check_text(key, where)
            out[key] = _decode(item, key if depth == 0 else f"{where}.{key}", depth + 1)
        return out
    if isinstance(value, list):
        return [_decode(item, f"{where}[{i}]", depth + 1) for i, item in enumerate(value)]
    return value


def _kind(value: Any) -> str:
    """What a top-level value that is not the observation map is (for the error)."""
    if isinstance(value, dict):
        if NDARRAY in value:
            return "an array (msgpack-numpy ndarray)"
        if NPGENERIC in value:
            return "a numpy scalar"
    return type(value).__name__


def unpack_frame(raw: bytes, field: str = "frame") -> dict[str, Any]:
    """A request frame as a dict with str keys (arrays as numpy arrays), or ``invalid_argument``
    naming the key (``observation/state``, ``images.cam_high``).

    The frame's framing is first held to ``t2mem_protos.bounds`` (``scan_msgpack``: item, value
    and depth counts, no extension types), so msgpack never builds more than a few thousand
    objects. Cost: one header scan, one msgpack pass over ``raw`` and one walk of the document;
    array data is not copied again.
    """
    scan_msgpack(raw, field)
    try:
        value = msgpack.unpackb(raw, raw=False, strict_map_key=False, unicode_errors="surrogateescape")
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as err:
        raise invalid(
            field, "one msgpack document (openpi's msgpack-numpy form)", type(err).__name__
        ) from None
    if not isinstance(value, dict) or NDARRAY in value or NPGENERIC in value:
        raise invalid(field, "a msgpack map (the observation dict)", _kind(value))
    return _decode(value, field, 0)


def _default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in ALLOWED_KINDS:
        raise TypeError(f"dtype {obj.dtype} cannot travel")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {NDARRAY: True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {NPGENERIC: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def pack_frame(value: Mapping[str, Any]) -> bytes:
    """A reply or metadata dict as one binary frame (arrays in openpi's form)."""
    return msgpack.packb(value, default=_default, use_bin_type=True)


def error_text(err: T2MemError) -> str:
    """The text frame of a failed request: ``t2mem <code>: <message>``."""
    return f"t2mem {err.code.label}: {err.message}"
