"""Snapshots: one episode's fast state and protocol data as safetensors bytes.

Tensors: ``layers.{l}.{w1,b1,w2,b2}`` with the per-episode shapes (no batch dim), plus ``reply``
(uint8) when the cached reply is ``bytes``. Metadata (all strings): ``format``
(``t2mem.sessions.snapshot``), ``format_version``, ``fingerprint``, ``layers``, ``heads``,
``head_dim``, ``hidden``, ``dtype``, ``next_step``, ``writes_enabled``.

``decode_snapshot`` checks the header against the store's spec before it loads any tensor and
raises ``SnapshotMismatch`` listing every field that differs.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from safetensors.torch import load, save

from sessions.errors import SnapshotMismatch
from sessions.spec import FIELDS, StateSpec
from t2mem.memory import FastState

FORMAT = "t2mem.sessions.snapshot"
FORMAT_VERSION = "1"
_HEADER_LEN_BYTES = 8
_SAFETENSORS_DTYPES = {
    torch.float32: "F32",
    torch.float64: "F64",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
}


@dataclass(frozen=True)
class Snapshot:
    """A decoded snapshot: ``states`` one ``FastState`` per layer, CPU, fields ``[1,...]``."""

    states: list[FastState]
    next_step: int
    reply: bytes | None
    writes_enabled: bool


def encode_snapshot(
    spec: StateSpec,
    states: Sequence[FastState],
    next_step: int,
    reply: bytes | None,
    writes_enabled: bool,
) -> bytes:
    """Serialize one episode (``states``: L layers, fields ``[1,...]`` on any device)."""
    spec.check_states(states, batch=1)
    tensors = {
        _key(layer, name): tensor[0].to("cpu", copy=True)
        for layer, state in enumerate(states)
        for name, tensor in zip(FIELDS, state)
    }
    if reply is not None:
        tensors["reply"] = (
            torch.frombuffer(bytearray(reply), dtype=torch.uint8)
            if reply
            else torch.empty(0, dtype=torch.uint8)
        )
    return save(tensors, metadata=_metadata(spec, next_step, writes_enabled))


def decode_snapshot(spec: StateSpec, data: bytes) -> Snapshot:
    """Validate ``data`` against ``spec`` (fingerprint, sizes, dtype, tensors), then load it."""
    header = _read_header(data)
    meta = header.pop("__metadata__", None) or {}
    differences = _metadata_differences(spec, meta) or _tensor_differences(spec, header)
    next_step = _parse_int(meta.get("next_step"))
    if next_step is None or next_step < 0:
        differences.append(("next_step", "an integer >= 0", meta.get("next_step")))
    if meta.get("writes_enabled") not in ("true", "false"):
        differences.append(("writes_enabled", "'true' or 'false'", meta.get("writes_enabled")))
    if differences:
        raise SnapshotMismatch(differences)
    tensors = load(bytes(data))
    states = [
        FastState(*(tensors[_key(layer, name)].unsqueeze(0) for name in FIELDS))
        for layer in range(spec.layers)
    ]
    reply = tensors["reply"].numpy().tobytes() if "reply" in tensors else None
    return Snapshot(states, next_step, reply, meta["writes_enabled"] == "true")


def _key(layer: int, name: str) -> str:
    return f"layers.{layer}.{name}"


def _metadata(spec: StateSpec, next_step: int, writes_enabled: bool) -> dict[str, str]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "fingerprint": spec.fingerprint,
        "layers": str(spec.layers),
        "heads": str(spec.heads),
        "head_dim": str(spec.head_dim),
        "hidden": str(spec.hidden),
        "dtype": _dtype_name(spec.dtype),
        "next_step": str(next_step),
        "writes_enabled": "true" if writes_enabled else "false",
    }


def _read_header(data: bytes) -> dict:
    """The safetensors JSON header (8-byte little-endian length, then JSON)."""
    view = memoryview(data)
    if len(view) < _HEADER_LEN_BYTES:
        raise SnapshotMismatch([("format", "safetensors bytes", f"{len(view)} bytes")])
    length = int.from_bytes(view[:_HEADER_LEN_BYTES], "little")
    if length > len(view) - _HEADER_LEN_BYTES:
        raise SnapshotMismatch([("format", "safetensors bytes", "a truncated or foreign blob")])
    try:
        header = json.loads(bytes(view[_HEADER_LEN_BYTES : _HEADER_LEN_BYTES + length]))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise SnapshotMismatch([("format", "safetensors bytes", "an unreadable header")]) from None
    if not isinstance(header, dict):
        raise SnapshotMismatch([("format", "safetensors bytes", "an unreadable header")])
    return header


def _metadata_differences(spec: StateSpec, meta: dict[str, str]) -> list[tuple[str, object, object]]:
    if meta.get("format") != FORMAT:
        return [("format", FORMAT, meta.get("format"))]
    if meta.get("format_version") != FORMAT_VERSION:
        return [("format_version", FORMAT_VERSION, meta.get("format_version"))]
    expected = _metadata(spec, 0, True)
    names = ("fingerprint", "layers", "heads", "head_dim", "hidden", "dtype")
    return [(name, expected[name], meta.get(name)) for name in names if meta.get(name) != expected[name]]


def _tensor_differences(spec: StateSpec, header: dict) -> list[tuple[str, object, object]]:
    expected = {
        _key(layer, name): list(shape)
        for layer in range(spec.layers)
        for name, shape in zip(FIELDS, spec.field_shapes())
    }
    dtype = _SAFETENSORS_DTYPES.get(spec.dtype)
    differences: list[tuple[str, object, object]] = []
    for key, shape in expected.items():
        entry = header.get(key)
        if not isinstance(entry, dict):
            differences.append((key, f"{dtype} {shape}", None))
        elif entry.get("shape") != shape or entry.get("dtype") != dtype:
            differences.append((key, f"{dtype} {shape}", f"{entry.get('dtype')} {entry.get('shape')}"))
    reply = header.get("reply")
    if reply is not None and (
        not isinstance(reply, dict) or reply.get("dtype") != "U8" or len(reply.get("shape", ())) != 1
    ):
        differences.append(("reply", "U8 [n]", reply))
    unknown = sorted(set(header) - set(expected) - {"reply"})
    if unknown:
        differences.append(("tensors", "only layers.*.{w1,b1,w2,b2} and reply", unknown))
    return differences


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _parse_int(text: object) -> int | None:
    try:
        return int(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
