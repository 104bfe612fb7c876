"""Snapshots: one episode's fast state and protocol data as safetensors bytes, checked at one point.

Layout (a valid safetensors file, written by this module, byte for byte deterministic):

* 8 bytes: little-endian length ``n`` of the JSON header; ``n`` bytes of header, padded with
  spaces to a multiple of 8 (so every tensor starts 8-aligned); then the tensor data.
* Tensors, in this order, packed without gaps: ``layers.{l}.{w1,b1,w2,b2}`` for l = 0..L-1 (the
  per-episode shapes, no batch dim, in the store's dtype, little-endian), then ``reply`` (U8
  ``[n]``, the cached reply) when there is one.
* Header JSON with sorted keys and no spaces; ``__metadata__`` (every value a string):
  ``format`` (``t2mem.sessions.snapshot``), ``format_version`` (``2``), ``fingerprint``,
  ``layers``, ``heads``, ``head_dim``, ``hidden``, ``dtype``, ``next_step`` (decimal,
  0..``MAX_NEXT_STEP`` = 2**63 - 1, the bound of ``t2mem_sessions.session``: it fits the protocol's uint64
  step fields with room for the next step, and a signed 64-bit integer), ``writes_enabled``
  (``true``/``false``), ``integrity``, and ``principal`` when the episode has an owner (its name,
  ``t2mem_sessions.owners.PRINCIPAL_NAME``; covered by the integrity tag).
* ``integrity``: ``blake3-keyed:<hex>`` (BLAKE3 in keyed mode, its 32-byte key derived from the
  store's snapshot key) with a snapshot key, else ``blake3:<hex>``, over ``INTEGRITY_DOMAIN``, the
  canonical header without ``integrity``, a newline and the tensor data. The digest only detects
  damage (anyone can recompute it); the keyed tag also proves the snapshot came from a server
  holding the key. Snapshots written before BLAKE3 (``sha256:<hex>``, ``hmac-sha256:<hex>`` over
  the same bytes) stay readable: ``decode_snapshot`` checks the algorithm the tag names, keyed
  or unkeyed as the store is. Why BLAKE3: at the reference size (36.35 MiB) it costs 15.1 ms (keyed
  19.2 ms) where sha256 costs 36.2 ms and a plain copy 8.3 ms (medians of 7, one thread of an AMD
  EPYC, family 25 model 1, load average about 7; ``python -m t2mem_loadtest.bench_fleet
  --digests``), and it has a keyed mode, so one pass gives the tag.

``decode_snapshot`` is the only way in. Before it touches a tensor it parses the header strictly
(length in range, UTF-8 JSON object, no duplicate keys, every entry's dtype / shape /
data_offsets well typed, offsets inside the buffer, sizes matching shapes, no overlap, no gap, no
trailing bytes); then it compares the model fields (``SnapshotMismatch`` listing every difference)
and the tensor table, checks the integrity tag, then every value (finite and within
+-``MAX_STATE_ABS``, with the tensor's name)
and the bookkeeping (next step range, reply only after a completed step, the reply re-validated
by the caller's ``check_reply``). Every refusal is a ``SnapshotMismatch`` (damage and hostile
content: its subclass ``InvalidSnapshot``) naming what is wrong; nothing else escapes.

Hosts are assumed little-endian (x86-64, AArch64), as safetensors is.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import blake3
import torch

from t2mem.memory import FastState
from t2mem_sessions.errors import InvalidArgument, InvalidSnapshot, SnapshotMismatch
from t2mem_sessions.owners import PRINCIPAL_NAME
from t2mem_sessions.session import MAX_NEXT_STEP
from t2mem_sessions.spec import FIELDS, MAX_STATE_ABS, StateSpec

FORMAT = "t2mem.sessions.snapshot"
FORMAT_VERSION = "2"
INTEGRITY_DOMAIN = b"t2mem.sessions.snapshot/2\n"
MAX_HEADER_BYTES = 1 << 20  # a reference-size header is ~7 KB
MAX_DIMS = 8
MIN_KEY_BYTES = 16

_HEADER_LEN_BYTES = 8
_ALIGN = 8
_SAFETENSORS_DTYPES = {
    torch.float32: "F32",
    torch.float64: "F64",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
}
_ITEMSIZE = {
    "F64": 8,
    "F32": 4,
    "F16": 2,
    "BF16": 2,
    "I64": 8,
    "I32": 4,
    "I16": 2,
    "I8": 1,
    "U8": 1,
    "BOOL": 1,
}
_ENTRY_KEYS = frozenset({"dtype", "shape", "data_offsets"})
_META_KEYS = frozenset(
    {
        "format",
        "format_version",
        "fingerprint",
        "layers",
        "heads",
        "head_dim",
        "hidden",
        "dtype",
        "next_step",
        "writes_enabled",
        "integrity",
    }
)
_OPTIONAL_META_KEYS = frozenset({"principal"})
_DECIMAL = re.compile(r"0|[1-9][0-9]{0,18}")
_TAG = re.compile(r"(blake3|blake3-keyed|sha256|hmac-sha256):([0-9a-f]{64})")
KEYED_DIGESTS = frozenset({"blake3-keyed", "hmac-sha256"})  # the unkeyed ones: blake3, sha256
_KEY_CONTEXT = "t2mem.sessions.snapshot/2 integrity key"  # BLAKE3 derive_key context of the key

ReplyCheck = Callable[[bytes], None]
"""Validates a cached reply; raises ``ValueError("expected ..., got ...")`` when it is not one."""


@dataclass(frozen=True)
class Snapshot:
    """A decoded snapshot: ``states`` one ``FastState`` per layer, CPU, fields ``[1,...]``."""

    states: list[FastState]
    next_step: int
    reply: bytes | None
    writes_enabled: bool
    principal: str | None = None  # the episode's owner, when it had one


@dataclass(frozen=True)
class _Entry:
    dtype: str
    shape: tuple[int, ...]
    start: int  # offsets into the data section
    stop: int


# =============================================================================================
# Encoding


def encode_snapshot(
    spec: StateSpec,
    states: Sequence[FastState],
    next_step: int,
    reply: bytes | None,
    writes_enabled: bool,
    *,
    key: bytes | None = None,
    principal: str | None = None,
) -> bytes:
    """Serialize one episode (``states``: L layers, fields ``[1,...]`` on any device; ``principal``:
    its owner, None for none).

    Deterministic: the same state, step, reply, flag and key give the same bytes. Cost: one copy of
    the state into the output (from the device when it lives there), one hash pass over it, and
    the copy of the output into the returned ``bytes`` (``stage_snapshot`` avoids the last).
    """
    staged = stage_snapshot(spec, states, next_step, reply, writes_enabled, key=key, principal=principal)
    return bytes(staged.seal())


@dataclass(eq=False)
class StagedSnapshot:
    """A snapshot whose tensors are copied in but whose integrity tag is not computed yet.

    ``stage_snapshot`` makes it where the state lives (the copy); ``seal`` may run on another
    thread (the hash pass), once, and returns the finished snapshot's bytes (a ``bytearray``,
    the same bytes ``encode_snapshot`` returns)."""

    header: dict[str, Any]
    out: bytearray
    base: int  # where the tensor data starts
    key: bytes | None

    @property
    def nbytes(self) -> int:
        return len(self.out)

    def seal(self) -> bytearray:
        meta = self.header["__metadata__"]
        meta["integrity"] = _integrity(self.header, memoryview(self.out)[self.base :], self.key)
        head = _padded(_canonical(self.header))
        assert len(head) == self.base - _HEADER_LEN_BYTES
        self.out[: self.base] = len(head).to_bytes(_HEADER_LEN_BYTES, "little") + head
        return self.out


def stage_snapshot(
    spec: StateSpec,
    states: Sequence[FastState],
    next_step: int,
    reply: bytes | None,
    writes_enabled: bool,
    *,
    key: bytes | None = None,
    principal: str | None = None,
) -> StagedSnapshot:
    """The first part of ``encode_snapshot``: every argument checked, the state and the reply
    copied into the output (one copy, the only part that reads ``states``)."""
    spec.check_states(states, batch=1)
    if isinstance(next_step, bool) or not isinstance(next_step, int) or not 0 <= next_step <= MAX_NEXT_STEP:
        raise InvalidArgument("next_step", f"an integer in [0, {MAX_NEXT_STEP}]", next_step)
    if reply is not None and not isinstance(reply, bytes):
        raise InvalidArgument("reply", "bytes or None", type(reply).__name__)
    _check_principal_arg(principal)
    table = _layout(spec, None if reply is None else len(reply))
    meta = _model_metadata(spec)
    meta["next_step"] = str(next_step)
    meta["writes_enabled"] = "true" if writes_enabled else "false"
    if principal is not None:
        meta["principal"] = principal
    header = {"__metadata__": meta, **{name: _entry_json(e) for name, e in table}}
    meta["integrity"] = _integrity_placeholder(key)  # the tag's length is fixed: the header's too
    head = _padded(_canonical(header))
    base = _HEADER_LEN_BYTES + len(head)
    out = bytearray(base + table[-1][1].stop)  # the whole snapshot, filled in place
    for (_, entry), tensor in zip(table, (t for state in states for t in state)):
        target = torch.frombuffer(
            out, dtype=torch.uint8, count=entry.stop - entry.start, offset=base + entry.start
        )
        target.view(spec.dtype).view(entry.shape).copy_(tensor[0])  # the one copy (device -> bytes)
    if reply:
        out[base + table[-1][1].start :] = reply
    return StagedSnapshot(header, out, base, key)


def _check_principal_arg(principal: object) -> None:
    """``InvalidArgument`` unless ``principal`` is None or a principal's name (``PRINCIPAL_NAME``)."""
    if principal is not None and (not isinstance(principal, str) or not PRINCIPAL_NAME.fullmatch(principal)):
        raise InvalidArgument("principal", "None or 1 to 64 of [A-Za-z0-9:._-]", principal)


def _load_reply(body: memoryview, entry: _Entry, next_step: int, check_reply: ReplyCheck | None) -> bytes:
    """The cached reply's bytes at ``entry`` of ``body``, refused at ``next_step`` 0 (no step
    completed) or by ``check_reply`` (``InvalidSnapshot`` naming ``reply``)."""
    reply = bytes(body[entry.start : entry.stop])
    if next_step == 0:
        raise InvalidSnapshot("reply", "no cached reply at next_step 0 (no step completed)", "a reply")
    if check_reply is not None:
        try:
            check_reply(reply)
        except ValueError as exc:
            raise InvalidSnapshot("reply", *_split_problem(str(exc))) from None
    return reply


def _integrity_placeholder(key: bytes | None) -> str:
    return f"{written_digest(key)}:{'0' * 64}"


def written_digest(key: bytes | None) -> str:
    """The tag a snapshot (or write record) is written with: ``blake3-keyed`` with a key, else ``blake3``."""
    return "blake3-keyed" if key is not None else "blake3"


@functools.lru_cache(maxsize=8)
def _blake3_key(key: bytes) -> bytes:
    """BLAKE3's 32-byte key for the snapshot key (its derive_key mode: any length in)."""
    return blake3.blake3(key, derive_key_context=_KEY_CONTEXT).digest()


def new_mac(algorithm: str, key: bytes | None) -> Any:
    """A fresh hasher of ``algorithm`` (one of the tags ``_TAG`` reads), keyed by ``key`` when the
    algorithm is keyed (``KEYED_DIGESTS``; the key then must not be None)."""
    if algorithm == "blake3":
        return blake3.blake3()
    if algorithm == "sha256":
        return hashlib.sha256()
    if key is None:
        raise ValueError(f"{algorithm}: a keyed tag needs a key")
    if algorithm == "blake3-keyed":
        return blake3.blake3(key=_blake3_key(key))
    return hmac.new(key, digestmod=hashlib.sha256)


def _padded(text: bytes) -> bytes:
    return text + b" " * (-len(text) % _ALIGN)


def _layout(spec: StateSpec, reply_len: int | None) -> list[tuple[str, _Entry]]:
    """The canonical tensor table: layers in order, fields w1, b1, w2, b2, then ``reply``."""
    dtype = _SAFETENSORS_DTYPES.get(spec.dtype)
    if dtype is None:
        raise InvalidArgument("dtype", f"one of {sorted(str(d) for d in _SAFETENSORS_DTYPES)}", spec.dtype)
    table, offset = [], 0
    for layer in range(spec.layers):
        for name, shape in zip(FIELDS, spec.field_shapes()):
            size = math.prod(shape) * _ITEMSIZE[dtype]
            table.append((_key(layer, name), _Entry(dtype, tuple(shape), offset, offset + size)))
            offset += size
    if reply_len is not None:
        table.append(("reply", _Entry("U8", (reply_len,), offset, offset + reply_len)))
    return table


def _entry_json(entry: _Entry) -> dict[str, Any]:
    return {"dtype": entry.dtype, "shape": list(entry.shape), "data_offsets": [entry.start, entry.stop]}


def _canonical(header: dict[str, Any]) -> bytes:
    return json.dumps(header, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode("ascii")


def _integrity(
    header: dict[str, Any],
    data: memoryview,
    key: bytes | None,
    algorithm: str | None = None,
    domain: bytes = INTEGRITY_DOMAIN,
) -> str:
    """``<algorithm>:<hex>`` over the domain, the header without ``integrity``, a newline and the
    data; ``algorithm`` defaults to the written one (``written_digest``)."""
    algorithm = algorithm or written_digest(key)
    meta = {k: v for k, v in header["__metadata__"].items() if k != "integrity"}
    text = _canonical({**header, "__metadata__": meta})
    mac = new_mac(algorithm, key)
    for part in (domain, text, b"\n", data):
        mac.update(part)
    return f"{algorithm}:{mac.hexdigest()}"


# =============================================================================================
# Decoding


def decode_snapshot(
    spec: StateSpec,
    data: bytes | bytearray | memoryview,
    *,
    key: bytes | None = None,
    check_reply: ReplyCheck | None = None,
) -> Snapshot:
    """Validate ``data`` completely, then load it; raises ``SnapshotMismatch`` / ``InvalidSnapshot``.

    ``key``: the store's snapshot key (None: the snapshot must carry an unkeyed digest).
    ``check_reply``: re-validates the cached reply as one this model could have sent.
    Cost: one hash pass and one copy of the state (into the returned CPU tensors), one range pass
    over it (``aminmax``); nothing is loaded before the header and the integrity tag have been
    checked.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidSnapshot("format", "safetensors bytes", type(data).__name__)
    view = memoryview(data).cast("B")
    header, body = _parse_header(view)
    meta = header.pop("__metadata__")
    _check_format(meta)
    differences = _model_differences(spec, meta) or _table_differences(spec, header)
    if differences:
        raise SnapshotMismatch(differences)
    _check_metadata_keys(meta)
    _check_layout(spec, header)
    _check_integrity(
        {"__metadata__": meta, **{k: _entry_json(e) for k, e in header.items()}}, body, meta, key
    )
    next_step = _parse_next_step(meta["next_step"])
    if meta["writes_enabled"] not in ("true", "false"):
        raise InvalidSnapshot("writes_enabled", "'true' or 'false'", repr(meta["writes_enabled"]))
    principal = meta.get("principal")
    if principal is not None and PRINCIPAL_NAME.fullmatch(principal) is None:
        raise InvalidSnapshot("principal", "1 to 64 of [A-Za-z0-9:._-]", repr(principal[:80]))
    states = _load_states(spec, header, body)
    reply = None if "reply" not in header else _load_reply(body, header["reply"], next_step, check_reply)
    return Snapshot(states, next_step, reply, meta["writes_enabled"] == "true", principal)


def _parse_header(view: memoryview) -> tuple[dict[str, Any], memoryview]:
    """The strictly checked header (``__metadata__``: str -> str; tensors: ``_Entry``) and the data."""
    if len(view) < _HEADER_LEN_BYTES:
        raise InvalidSnapshot(
            "format", "safetensors bytes (an 8-byte header length first)", f"{len(view)} bytes"
        )
    length = int.from_bytes(view[:_HEADER_LEN_BYTES], "little")
    room = len(view) - _HEADER_LEN_BYTES
    if not 2 <= length <= min(room, MAX_HEADER_BYTES):
        raise InvalidSnapshot(
            "format",
            f"safetensors bytes (a header length of 2 to {min(room, MAX_HEADER_BYTES)} bytes)",
            f"a header length of {length} (truncated or foreign bytes)",
        )
    raw = bytes(view[_HEADER_LEN_BYTES : _HEADER_LEN_BYTES + length])
    try:
        header = json.loads(
            raw.decode("utf-8"), object_pairs_hook=_no_duplicates, parse_constant=_no_constant
        )
    except _Duplicate as dup:
        raise InvalidSnapshot("header", "JSON without duplicate keys", f"{str(dup)[:80]!r} twice") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InvalidSnapshot("format", "safetensors bytes (a UTF-8 JSON header)", _short(exc)) from None
    if not isinstance(header, dict):
        raise InvalidSnapshot("format", "safetensors bytes (a JSON object as header)", type(header).__name__)
    meta = header.get("__metadata__", {})
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise InvalidSnapshot("__metadata__", "an object of strings", _short(meta))
    body = view[_HEADER_LEN_BYTES + length :]
    entries: dict[str, _Entry] = {}
    for name, value in header.items():
        if name != "__metadata__":
            entries[name] = _parse_entry(name, value, len(body))
    _check_no_overlap(entries, len(body))
    return {"__metadata__": meta, **entries}, body


def _parse_entry(name: str, value: object, body_len: int) -> _Entry:
    """One tensor entry: known dtype, shape of <= 8 sizes >= 0, offsets inside the data, size = shape."""
    if not isinstance(value, dict) or set(value) != _ENTRY_KEYS:
        raise InvalidSnapshot(name, "an object with exactly dtype, shape, data_offsets", _short(value))
    dtype, shape, offsets = value["dtype"], value["shape"], value["data_offsets"]
    if not isinstance(dtype, str) or dtype not in _ITEMSIZE:
        raise InvalidSnapshot(f"{name}.dtype", f"one of {sorted(_ITEMSIZE)}", _short(dtype))
    if not isinstance(shape, list) or len(shape) > MAX_DIMS or not all(_is_count(s) for s in shape):
        raise InvalidSnapshot(f"{name}.shape", f"a list of at most {MAX_DIMS} integers >= 0", _short(shape))
    if not isinstance(offsets, list) or len(offsets) != 2 or not all(_is_count(o) for o in offsets):
        raise InvalidSnapshot(f"{name}.data_offsets", "[start, stop], integers >= 0", _short(offsets))
    start, stop = offsets
    if not start <= stop <= body_len:
        raise InvalidSnapshot(
            f"{name}.data_offsets",
            f"0 <= start <= stop <= {body_len} (the data section)",
            f"[{start}, {stop}]",
        )
    nbytes = math.prod(shape) * _ITEMSIZE[dtype]
    if stop - start != nbytes:
        raise InvalidSnapshot(
            f"{name}.data_offsets", f"{nbytes} bytes for {dtype} {shape}", f"{stop - start} bytes"
        )
    return _Entry(dtype, tuple(shape), start, stop)


def _check_no_overlap(entries: dict[str, _Entry], body_len: int) -> None:
    """The tensors tile the data section exactly: no overlap, no gap, no trailing bytes."""
    at = 0
    for name, entry in sorted(entries.items(), key=lambda kv: (kv[1].start, kv[1].stop, kv[0])):
        if entry.start != at:
            what = (
                "overlaps the previous tensor"
                if entry.start < at
                else f"leaves a gap of {entry.start - at} bytes"
            )
            raise InvalidSnapshot(f"{name}.data_offsets", f"start {at} (tensors packed without gaps)", what)
        at = entry.stop
    if at != body_len:
        raise InvalidSnapshot("format", f"{at} bytes of tensor data", f"{body_len} bytes (trailing data)")


def _check_format(meta: dict[str, str]) -> None:
    if meta.get("format") != FORMAT:
        raise SnapshotMismatch([("format", FORMAT, meta.get("format"))])
    if meta.get("format_version") != FORMAT_VERSION:
        raise SnapshotMismatch([("format_version", FORMAT_VERSION, meta.get("format_version"))])


def _model_metadata(spec: StateSpec) -> dict[str, str]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "fingerprint": spec.fingerprint,
        "layers": str(spec.layers),
        "heads": str(spec.heads),
        "head_dim": str(spec.head_dim),
        "hidden": str(spec.hidden),
        "dtype": _dtype_name(spec.dtype),
    }


def _model_differences(spec: StateSpec, meta: dict[str, str]) -> list[tuple[str, object, object]]:
    expected = _model_metadata(spec)
    return [(name, want, meta.get(name)) for name, want in expected.items() if meta.get(name) != want]


def _table_differences(spec: StateSpec, header: dict[str, _Entry]) -> list[tuple[str, object, object]]:
    """Tensor names, dtypes and shapes against the spec (every difference listed)."""
    differences: list[tuple[str, object, object]] = []
    for name, want in _layout(spec, None):
        got = header.get(name)
        expected = f"{want.dtype} {list(want.shape)}"
        if got is None:
            differences.append((name, expected, None))
        elif (got.dtype, got.shape) != (want.dtype, want.shape):
            differences.append((name, expected, f"{got.dtype} {list(got.shape)}"))
    reply = header.get("reply")
    if reply is not None and (reply.dtype != "U8" or len(reply.shape) != 1):
        differences.append(("reply", "U8 [n]", f"{reply.dtype} {list(reply.shape)}"))
    unknown = sorted(set(header) - {name for name, _ in _layout(spec, 0)})
    if unknown:
        differences.append(("tensors", "only layers.*.{w1,b1,w2,b2} and reply", unknown[:8]))
    return differences


def _check_metadata_keys(meta: dict[str, str]) -> None:
    missing = sorted(_META_KEYS - set(meta))
    extra = sorted(set(meta) - _META_KEYS - _OPTIONAL_META_KEYS)
    if missing or extra:
        got = "; ".join(p for p in (missing and f"missing {missing}", extra and f"unknown {extra[:8]}") if p)
        expected = f"exactly the keys {sorted(_META_KEYS)} (and optionally {sorted(_OPTIONAL_META_KEYS)})"
        raise InvalidSnapshot("__metadata__", expected, got)


def _check_layout(spec: StateSpec, header: dict[str, _Entry]) -> None:
    """The data section in the canonical order (so every float tensor is aligned)."""
    reply = header.get("reply")
    for name, want in _layout(spec, None if reply is None else reply.stop - reply.start):
        got = header[name]
        if (got.start, got.stop) != (want.start, want.stop):
            raise InvalidSnapshot(
                f"{name}.data_offsets",
                f"[{want.start}, {want.stop}] (the canonical order)",
                f"[{got.start}, {got.stop}]",
            )


def _check_integrity(
    header: dict[str, Any],
    body: memoryview,
    meta: dict[str, str],
    key: bytes | None,
    domain: bytes = INTEGRITY_DOMAIN,
) -> None:
    match = _TAG.fullmatch(meta["integrity"])
    keyed = key is not None
    want = (
        "a keyed tag (blake3-keyed, or hmac-sha256 before it) made with this server's snapshot key"
        if keyed
        else "a digest (blake3, or sha256 before it)"
    )
    if match is None:
        raise InvalidSnapshot("integrity", f"{want} ('<alg>:<64 hex digits>')", _short(meta["integrity"]))
    algorithm = match.group(1)
    if (algorithm in KEYED_DIGESTS) != keyed:
        got = (
            f"an unkeyed {algorithm} digest (a snapshot of a server without a snapshot key)"
            if keyed
            else f"a keyed {algorithm} tag (a snapshot of a server with a snapshot key; this one has none)"
        )
        raise InvalidSnapshot("integrity", want, got)
    if not hmac.compare_digest(_integrity(header, body, key, algorithm, domain), meta["integrity"]):
        got = "one that does not match the contents (the bytes were altered or damaged"
        got += ", or signed with another key)" if keyed else ")"
        raise InvalidSnapshot("integrity", want, got)


def _parse_next_step(text: str) -> int:
    if not _DECIMAL.fullmatch(text) or int(text) > MAX_NEXT_STEP:
        raise InvalidSnapshot("next_step", f"a decimal integer in [0, {MAX_NEXT_STEP}]", _short(text))
    return int(text)


def _load_states(spec: StateSpec, header: dict[str, _Entry], body: memoryview) -> list[FastState]:
    """CPU tensors ``[1,...]`` of every layer (one copy of the data), checked finite and within
    +-``MAX_STATE_ABS`` in one ``aminmax`` pass (the failing tensor is named)."""
    span = header[_key(spec.layers - 1, FIELDS[-1])].stop
    flat = torch.frombuffer(bytearray(body[:span]), dtype=spec.dtype)  # [numel]; span > 0 (sizes >= 1)
    low, high = torch.aminmax(flat)  # NaN when any value is NaN: the comparison fails
    all_in_range = bool(low >= -MAX_STATE_ABS) and bool(high <= MAX_STATE_ABS)
    states = []
    itemsize = spec.itemsize
    for layer in range(spec.layers):
        fields = []
        for name in FIELDS:
            key = _key(layer, name)
            entry = header[key]
            tensor = flat[entry.start // itemsize : entry.stop // itemsize].view(entry.shape)
            if not all_in_range:
                _check_finite(key, tensor)
            fields.append(tensor.unsqueeze(0))
        states.append(FastState(*fields))
    return states


def _check_finite(name: str, tensor: torch.Tensor) -> None:
    """Every value finite and within +-MAX_STATE_ABS (only run on a state that failed the pass)."""
    flat = tensor.reshape(-1)
    inside = flat.abs() <= MAX_STATE_ABS  # False for NaN and infinities
    if bool(inside.all()):
        return
    nan = int(torch.isnan(flat).sum())
    inf = int(torch.isinf(flat).sum())
    beyond = flat.numel() - int(inside.sum()) - nan - inf
    first = int((~inside).nonzero()[0, 0])
    raise InvalidSnapshot(
        name,
        f"finite values within ±{MAX_STATE_ABS:g}",
        f"{nan} NaN, {inf} infinite and {beyond} beyond (the first at flat index {first}: "
        f"{float(flat[first]):g})",
    )


# =============================================================================================
# Small helpers


class _Duplicate(ValueError):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _Duplicate(k)
        out[k] = v
    return out


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 2**62


def _split_problem(text: str) -> tuple[str, str]:
    """``"expected X, got Y"`` -> (X, Y); other text -> ("a reply of this model", text)."""
    if text.startswith("expected ") and ", got " in text:
        expected, got = text[len("expected ") :].split(", got ", 1)
        return expected, got
    return "a reply of this model", text


def _short(value: object, limit: int = 80) -> str:
    text = repr(value) if not isinstance(value, BaseException) else str(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _key(layer: int, name: str) -> str:
    return f"layers.{layer}.{name}"


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")
