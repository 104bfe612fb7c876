"""The wire codec of the protocol, shared by the SDK and the server (numpy only; never torch, never pickle).

Arrays travel as a dtype name, a shape and the raw bytes (C order, little-endian):

* msgpack (HTTP, ``application/msgpack``): ``{"__ndarray__": True, "dtype": "uint8",
  "shape": [224, 224, 3], "data": <bin>}``; everything else is plain msgpack.
* JSON (HTTP, ``application/json``): the same object with ``data`` as a base64 string.
* protobuf (gRPC): the ``t2mem.v1.Tensor`` message (``dtype``, ``shape``, ``data``).

Only boolean, integer and floating dtypes are accepted; object, void (structured), complex,
string and datetime dtypes are refused with a ``WireError`` naming the field, and so are shapes
of more than ``MAX_DIMS`` dimensions or a dimension past ``MAX_DIM``, and documents nested deeper
than ``MAX_DEPTH``. ``WireError`` is the protocol's ``invalid_argument``. Decoded arrays are
read-only views of the received bytes (no copy); ``copy=True`` gives writable copies.

Observations (one per request) are ``{"images": {camera: uint8 [H,W,3]}, "state": float32
[proprio_dim], "prompt": str}``; ``check_observation`` validates one against an
``ObservationSpec`` (built from the server's Metadata) and names the first offending field.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos.bounds import (
    MAX_DEPTH,
    MAX_ITEMS,
    WireError,
    check_json_size,
    child,
    scan_msgpack,
)
from t2mem_protos.bounds import short as _short

NDARRAY_KEY = "__ndarray__"
MAX_DIMS = 8  # dimensions of one array
MAX_DIM = 1 << 31  # elements along one dimension
MAX_DTYPE_NAME = 32  # characters of a dtype name ("float32", "<f4")
ALLOWED_KINDS = {"b": "bool", "i": "signed integer", "u": "unsigned integer", "f": "floating"}
_EXPECTED_DTYPE = "a bool, integer or floating dtype of at most 8 bytes (not object, void or complex)"


# ---------------------------------------------------------------------------------------------
# dtypes and single arrays


def wire_dtype(dtype: object, field: str) -> np.dtype:
    """The little-endian numpy dtype for ``dtype`` (a dtype or its name); refuses the others."""
    if type(dtype) is str or isinstance(dtype, np.dtype):  # every array of every request: cached
        known = _WIRE_DTYPES.get(dtype)
        if known is not None:
            return known
        dt = _wire_dtype(dtype, field)
        if len(_WIRE_DTYPES) < 64:  # bounded: a client sends any names it likes
            _WIRE_DTYPES[dtype] = dt
        return dt
    return _wire_dtype(dtype, field)


_WIRE_DTYPES: dict[object, np.dtype] = {}


def _wire_dtype(dtype: object, field: str) -> np.dtype:
    if isinstance(dtype, str) and len(dtype) > MAX_DTYPE_NAME:
        raise WireError(
            field, f"a dtype name of at most {MAX_DTYPE_NAME} characters", f"{len(dtype)} characters"
        )
    if not isinstance(dtype, (str, np.dtype)):
        raise WireError(field, "a dtype name such as 'float32'", type(dtype).__name__)
    try:
        dt = np.dtype(dtype)
    except (TypeError, ValueError):
        raise WireError(field, _EXPECTED_DTYPE, repr(dtype)) from None
    if dt.kind not in ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None or dt.itemsize > 8:
        raise WireError(field, _EXPECTED_DTYPE, dt.name if dt.kind != "V" else f"void {dt.descr}")
    return dt.newbyteorder("<") if dt.byteorder == ">" else dt


def _shape(shape: object, field: str) -> tuple[int, ...]:
    expected = f"a list of at most {MAX_DIMS} integers in [0, {MAX_DIM})"
    if not isinstance(shape, Sequence) or isinstance(shape, (str, bytes)):
        raise WireError(f"{field}.shape", expected, type(shape).__name__)
    if len(shape) > MAX_DIMS:
        raise WireError(f"{field}.shape", f"at most {MAX_DIMS} dimensions", f"{len(shape)} dimensions")
    out = []
    for n in shape:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n < MAX_DIM:
            raise WireError(f"{field}.shape", expected, list(shape))
        out.append(int(n))
    return tuple(out)


def _from_bytes(dtype: object, shape: object, data: object, field: str, copy: bool = False) -> np.ndarray:
    dt = wire_dtype(dtype, f"{field}.dtype")
    dims = _shape(shape, field)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"{field}.data", "bytes", type(data).__name__)
    expected = math.prod(dims) * dt.itemsize
    if len(data) != expected:
        raise WireError(f"{field}.data", f"{expected} bytes ({dt.name} {list(dims)})", f"{len(data)} bytes")
    if expected == 0:
        return np.zeros(dims, dtype=dt)
    arr = np.frombuffer(data, dtype=dt).reshape(dims)  # a view of the received bytes
    return arr.copy() if copy else arr


def _as_array(value: object, field: str) -> np.ndarray:
    arr = np.asarray(value)
    dt = wire_dtype(arr.dtype, field)
    return np.asarray(arr, dtype=dt, order="C")


def array_to_wire(value: object, field: str = "array", *, as_text: bool = False) -> dict[str, Any]:
    """The marker object of one array (``data`` as bytes, or base64 text for JSON)."""
    arr = _as_array(value, field)
    raw = arr.tobytes()
    return {
        NDARRAY_KEY: True,
        "dtype": arr.dtype.name,
        "shape": list(arr.shape),
        "data": base64.b64encode(raw).decode("ascii") if as_text else raw,
    }


def array_from_wire(obj: Mapping[str, Any], field: str = "array", *, copy: bool = False) -> np.ndarray:
    """Inverse of ``array_to_wire`` (``data`` bytes, or a base64 string from JSON)."""
    if not isinstance(obj, Mapping) or obj.get(NDARRAY_KEY) is not True:
        raise WireError(field, f"an array object with {NDARRAY_KEY!r}: true", type(obj).__name__)
    unknown = sorted(set(obj) - {NDARRAY_KEY, "dtype", "shape", "data"})
    if unknown:
        raise WireError(field, "only the keys __ndarray__, dtype, shape, data", unknown)
    data = obj.get("data")
    if isinstance(data, str):
        try:
            data = base64.b64decode(data, validate=True)
        except ValueError:
            raise WireError(f"{field}.data", "base64 text", "invalid base64") from None
    return _from_bytes(obj.get("dtype"), obj.get("shape"), data, field, copy)


def tensor_to_proto(value: object, field: str = "tensor", out: pb.Tensor | None = None) -> pb.Tensor:
    """An array as a ``t2mem.v1.Tensor`` (filled into ``out`` when given)."""
    arr = _as_array(value, field)
    msg = pb.Tensor() if out is None else out
    msg.dtype = arr.dtype.name
    msg.shape[:] = arr.shape
    msg.data = arr.tobytes()
    return msg


def tensor_from_proto(msg: pb.Tensor, field: str = "tensor", *, copy: bool = False) -> np.ndarray:
    if len(msg.shape) > MAX_DIMS:  # counted before the shape is copied out
        raise WireError(f"{field}.shape", f"at most {MAX_DIMS} dimensions", f"{len(msg.shape)} dimensions")
    return _from_bytes(msg.dtype, list(msg.shape), msg.data, field, copy)


# ---------------------------------------------------------------------------------------------
# Whole messages (msgpack and JSON)


def _encode_tree(obj: Any, field: str, as_text: bool) -> Any:
    if isinstance(obj, np.ndarray):
        return array_to_wire(obj, field, as_text=as_text)
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in ALLOWED_KINDS:
            raise WireError(field, _EXPECTED_DTYPE, obj.dtype.name)
        return obj.item()
    if isinstance(obj, Mapping):
        return {k: _encode_tree(v, f"{field}.{k}" if field else str(k), as_text) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_encode_tree(v, f"{field}[{i}]", as_text) for i, v in enumerate(obj)]
    if isinstance(obj, complex):
        raise WireError(field, "a real number", "complex")
    if as_text and isinstance(obj, (bytes, bytearray, memoryview)):
        return base64.b64encode(obj).decode("ascii")  # JSON: bytes fields (snapshots) as base64
    return obj


def check_text(text: str, field: str) -> str:
    """``text`` if it is UTF-8 text: no lone surrogate (JSON's ``\\udc80``, or the stand-in of an
    invalid UTF-8 byte that the decoders leave, ``surrogateescape``). Cost: O(1) for ASCII."""
    if text.isascii():
        return text
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as err:
        bad = ord(text[err.start])
        raise WireError(
            field, "UTF-8 text", f"invalid UTF-8 or a lone surrogate (U+{bad:04X}) at character {err.start}"
        ) from None
    return text


def _decode_tree(obj: Any, field: str, depth: int = 0, *, bounded: bool = True, root: str = "body") -> Any:
    """The parsed document with array objects as arrays; every string checked as UTF-8 text and,
    ``bounded``, every list and map held to ``MAX_ITEMS`` (``t2mem_protos.bounds``)."""
    where = field or root
    if isinstance(obj, str):
        return check_text(obj, where)
    if isinstance(obj, (dict, list)) and depth >= MAX_DEPTH:
        raise WireError(where, f"a document nested at most {MAX_DEPTH} levels deep", "deeper")
    if isinstance(obj, dict):
        if bounded and len(obj) > MAX_ITEMS:
            raise WireError(where, f"a map of at most {MAX_ITEMS} entries", len(obj))
        for key in obj:
            if isinstance(key, str):
                check_text(key, where)
        if NDARRAY_KEY in obj:
            return array_from_wire(obj, where)
        return {
            k: _decode_tree(v, child(where, str(k), root), depth + 1, bounded=bounded, root=root)
            for k, v in obj.items()
        }
    if isinstance(obj, list):
        if bounded and len(obj) > MAX_ITEMS:
            raise WireError(where, f"a list of at most {MAX_ITEMS} items", len(obj))
        return [
            _decode_tree(v, f"{where}[{i}]", depth + 1, bounded=bounded, root=root) for i, v in enumerate(obj)
        ]
    return obj


def packb(obj: Any) -> bytes:
    """msgpack bytes of ``obj`` (dicts, lists, str, bytes, numbers, numpy arrays)."""
    tree = _encode_tree(obj, "", as_text=False)
    try:
        return msgpack.packb(tree, use_bin_type=True)
    except TypeError as err:
        raise WireError(
            "body", "msgpack-encodable values (dict, list, str, bytes, numbers, arrays)", err
        ) from None


def unpackb(data: bytes, *, bounded: bool = True) -> Any:
    """Inverse of ``packb``: array objects become numpy arrays. ``bounded`` (a request): the bytes
    are first held to ``t2mem_protos.bounds`` (``scan_msgpack``); every string must be UTF-8."""
    if bounded:
        scan_msgpack(data)
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, unicode_errors="surrogateescape")
    except (ValueError, TypeError, RecursionError, msgpack.UnpackException) as err:
        raise WireError("body", "one msgpack document", f"undecodable bytes ({type(err).__name__})") from None
    return _decode_tree(obj, "", bounded=bounded)


def dumps_json(obj: Any) -> bytes:
    """JSON bytes of ``obj``; arrays as array objects with base64 ``data``."""
    tree = _encode_tree(obj, "", as_text=True)
    try:
        return json.dumps(tree, allow_nan=False).encode()
    except (TypeError, ValueError) as err:
        raise WireError("body", "JSON-encodable values (finite numbers)", err) from None


def loads_json(data: bytes, *, bounded: bool = True) -> Any:
    """Inverse of ``dumps_json``. ``bounded`` (a request): the document's values are first bounded
    by its separators (``t2mem_protos.bounds.check_json_size``); every string must be UTF-8 text
    (invalid UTF-8 bytes and lone ``\\u`` surrogates are refused naming the field)."""
    if bounded:
        check_json_size(data)
    try:
        text = data.decode("utf-8", "surrogateescape") if isinstance(data, (bytes, bytearray)) else data
        obj = json.loads(text)
    except RecursionError:
        raise WireError("body", f"a JSON document nested at most {MAX_DEPTH} levels deep", "deeper") from None
    except ValueError as err:  # bad syntax, an integer past Python's digit limit
        raise WireError("body", "a JSON document", f"unparsable text ({_short(err, 80)})") from None
    return _decode_tree(obj, "", bounded=bounded)


# ---------------------------------------------------------------------------------------------
# Observations


# |observation.state| at most this (robot units): the bound of a checkpoint's own statistics
# (``t2mem.normalize.MAX_ABS``), so a normalized value is at most (1e9 + 1e9) / 1e-6 = 2e15 in
# magnitude (4e15 for quantile statistics), far inside float32; the model stays finite there.
MAX_STATE_ABS = 1e9


@dataclass(frozen=True)
class ObservationSpec:
    """What one observation must hold: every camera, the proprio dim (from the server's Metadata)."""

    cameras: tuple[str, ...]
    proprio_dim: int

    @classmethod
    def from_metadata(cls, meta: pb.MetadataResponse | Mapping[str, Any]) -> ObservationSpec:
        if isinstance(meta, pb.MetadataResponse):
            return cls(tuple(c.name for c in meta.cameras), meta.proprio_dim)
        return cls(tuple(c["name"] for c in meta["cameras"]), int(meta["proprio_dim"]))


def check_observation(obs: object, spec: ObservationSpec, field: str = "observation") -> dict[str, Any]:
    """Validate one observation; returns ``{"images", "state", "prompt"}`` with numpy arrays, and
    ``"image_mask"`` where the observation has one.

    ``image_mask`` (optional) maps cameras to booleans: False marks a padding camera (openpi's
    image mask), whose image is still sent and checked but masked out of the model's prefix.
    Raises ``WireError`` for: a non-mapping, unknown keys, an unknown or missing camera, an image
    that is not uint8 [H,W,3] with H, W >= 1, a state that is not finite float32
    [proprio_dim] within ``MAX_STATE_ABS``, a prompt that is not a string, an image mask that is
    not camera -> bool.
    """
    if not isinstance(obs, Mapping):
        raise WireError(field, "an object with images, state, prompt", type(obs).__name__)
    unknown = sorted(set(obs) - {"images", "state", "prompt", "image_mask"})
    if unknown:
        raise WireError(field, "only the keys images, state, prompt, image_mask", unknown)
    images = obs.get("images")
    if not isinstance(images, Mapping):
        raise WireError(f"{field}.images", "a mapping camera -> uint8 [H,W,3]", type(images).__name__)
    extra = sorted(set(images) - set(spec.cameras))
    if extra:
        raise WireError(f"{field}.images", f"cameras {list(spec.cameras)}", f"unknown camera(s) {extra}")
    missing = [c for c in spec.cameras if c not in images]
    if missing:
        raise WireError(f"{field}.images", f"every camera of {list(spec.cameras)}", f"missing {missing}")
    out_images = {}
    for name in spec.cameras:
        img = images[name]
        where = f"{field}.images.{name}"
        if not isinstance(img, np.ndarray):
            raise WireError(where, "a uint8 [H,W,3] array", type(img).__name__)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or 0 in img.shape:
            raise WireError(where, "uint8 [H,W,3] with H, W >= 1", f"{img.dtype.name} {list(img.shape)}")
        out_images[name] = img
    state = obs.get("state")
    where = f"{field}.state"
    if not isinstance(state, np.ndarray):
        raise WireError(where, f"a float32 [{spec.proprio_dim}] array", type(state).__name__)
    if state.dtype != np.float32 or state.shape != (spec.proprio_dim,):
        raise WireError(where, f"float32 [{spec.proprio_dim}]", f"{state.dtype.name} {list(state.shape)}")
    bad = np.flatnonzero(~np.isfinite(state))
    if bad.size:
        raise WireError(where, "finite values", f"{state[bad[0]]} at index {int(bad[0])}")
    bad = np.flatnonzero(np.abs(state) > MAX_STATE_ABS)
    if bad.size:
        expected = f"finite values within ±{MAX_STATE_ABS:g} (robot units)"
        raise WireError(where, expected, f"{state[bad[0]]} at index {int(bad[0])}")
    prompt = obs.get("prompt", "")
    if not isinstance(prompt, str):
        raise WireError(f"{field}.prompt", "a string", type(prompt).__name__)
    out = {"images": out_images, "state": state, "prompt": prompt}
    if "image_mask" in obs:
        out["image_mask"] = _image_mask(obs["image_mask"], spec.cameras, f"{field}.image_mask")
    return out


def _image_mask(mask: object, cameras: Sequence[str], where: str) -> dict[str, bool]:
    """An observation's image mask: camera -> bool, cameras among ``cameras``."""
    if not isinstance(mask, Mapping):
        raise WireError(where, "a mapping camera -> bool", type(mask).__name__)
    extra = sorted(str(k) for k in set(mask) - set(cameras))
    if extra:
        raise WireError(where, f"cameras {list(cameras)}", f"unknown camera(s) {extra}")
    for name, value in mask.items():
        if not isinstance(value, (bool, np.bool_)):
            raise WireError(f"{where}.{name}", "a bool", type(value).__name__)
    return {str(k): bool(v) for k, v in mask.items()}


def observation_to_proto(obs: Mapping[str, Any], out: pb.Observation | None = None) -> pb.Observation:
    """An observation dict as a ``t2mem.v1.Observation`` (filled into ``out`` when given)."""
    msg = pb.Observation() if out is None else out
    for name, img in obs["images"].items():
        tensor_to_proto(img, f"observation.images.{name}", msg.images[name])
    tensor_to_proto(obs["state"], "observation.state", msg.state)
    msg.prompt = obs.get("prompt", "")
    for name, shown in (obs.get("image_mask") or {}).items():
        msg.image_mask[name] = bool(shown)
    return msg


def observation_from_proto(msg: pb.Observation, field: str = "observation") -> dict[str, Any]:
    """A ``t2mem.v1.Observation`` as an observation dict (not yet validated: see ``check_observation``);
    ``image_mask`` only when the message has one (an empty map: every camera shown)."""
    if len(msg.images) > MAX_ITEMS:
        raise WireError(f"{field}.images", f"a map of at most {MAX_ITEMS} cameras", len(msg.images))
    images = {name: tensor_from_proto(t, f"{field}.images.{name}") for name, t in msg.images.items()}
    if not msg.HasField("state"):
        raise WireError(f"{field}.state", "a float32 tensor", "nothing")
    out = {"images": images, "state": tensor_from_proto(msg.state, f"{field}.state"), "prompt": msg.prompt}
    if msg.image_mask:
        out["image_mask"] = dict(msg.image_mask)
    return out
