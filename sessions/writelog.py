"""Write records: what a fleet's store logs of each committed step, so that a replica rebuilds an
episode's exact state from its last snapshot plus the records after it.

A memory write is deterministic given the state it starts from, W0, ρ, the adaptive flag, the
write's bindings K and V of every layer and the kernel that computed it (``t2mem.kernels``). So a
committed step is stored as those inputs and the step's protocol data (next step, cached reply,
write flag) instead of the 36.35 MiB state: at the reference size K and V are 18 layers × 16
heads × 16 tokens × 64 × 2 FP32 = 2.25 MiB. Replaying the records in order on the snapshot, each
write by the kernel recorded with it, gives the state bit for bit (``t2mem_server.write_replay``).

Layout: the snapshot's (``t2mem_sessions.snapshot``: a safetensors file, header padded to 8,
tensors packed in canonical order, deterministic bytes), with these tensors:

* ``layers.{l}.k``, ``layers.{l}.v`` for l = 0..L-1, ``[H, N, d]`` in the store's dtype: the
  write's bindings, present only when the step wrote (``path`` is then ``fused`` or ``torch``);
* ``reply`` (U8 ``[n]``): the cached reply, when there is one.

``__metadata__`` (strings): ``format`` (``t2mem.sessions.write``), ``format_version`` (``1``),
``kind`` (``step``: a committed step, whose write, if any, is applied to the state before it;
``reset``: the state is W0, as after a Reset; it is only ever a base, never a log entry),
``fingerprint`` (the model config's, as a snapshot's), ``writer`` (a digest of what else a
write depends on: W0, ρ, the adaptive flag; a record is refused by a model whose writes differ),
``layers``, ``heads``, ``head_dim``, ``dtype``, ``tokens`` (N; ``0`` without a write),
``next_step`` (after the record), ``writes_enabled`` (after the record), ``path`` (``fused``,
``torch``, ``none``), ``integrity``: the snapshot's tag (BLAKE3, keyed with the store's snapshot
key) over ``RECORD_DOMAIN``, the canonical header without ``integrity``, a newline and the data.

``decode_record`` is the only way in and checks as ``decode_snapshot`` does: the header strictly,
the model fields and the writer, the tensor table, the tag, finite values, the bookkeeping; every
refusal is a ``SnapshotMismatch`` / ``InvalidSnapshot`` naming the part.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from t2mem_sessions.errors import InvalidArgument, InvalidSnapshot, SnapshotMismatch
from t2mem_sessions.owners import PRINCIPAL_NAME
from t2mem_sessions.session import MAX_NEXT_STEP
from t2mem_sessions.snapshot import (
    _HEADER_LEN_BYTES,
    _ITEMSIZE,
    _SAFETENSORS_DTYPES,
    MAX_HEADER_BYTES,
    ReplyCheck,
    _canonical,
    _check_finite,
    _check_integrity,
    _check_principal_arg,
    _dtype_name,
    _Entry,
    _entry_json,
    _integrity,
    _integrity_placeholder,
    _load_reply,
    _padded,
    _parse_header,
    _parse_next_step,
    _short,
)
from t2mem_sessions.spec import StateSpec

FORMAT = "t2mem.sessions.write"
FORMAT_VERSION = "1"
RECORD_DOMAIN = b"t2mem.sessions.write/1\n"
KINDS = ("step", "reset")
PATHS = ("fused", "torch", "none")
MAX_TOKENS = 4096
_META_KEYS = frozenset(
    {
        "format",
        "format_version",
        "kind",
        "fingerprint",
        "writer",
        "layers",
        "heads",
        "head_dim",
        "dtype",
        "tokens",
        "next_step",
        "writes_enabled",
        "path",
        "integrity",
    }
)
_OPTIONAL_META_KEYS = frozenset({"principal"})  # a reset record's: the episode's owner


@dataclass(frozen=True)
class WriteRecord:
    """A decoded record. ``keys``/``values``: per layer ``[1, H, N, d]`` CPU tensors, or None
    (no write: ``path == "none"``)."""

    kind: str
    next_step: int
    reply: bytes | None
    writes_enabled: bool
    path: str
    keys: list[torch.Tensor] | None
    values: list[torch.Tensor] | None
    principal: str | None = None  # a reset record's: the episode's owner, when it has one

    @property
    def wrote(self) -> bool:
        return self.keys is not None


# =============================================================================================
# Encoding


def encode_step(
    spec: StateSpec,
    writer: str,
    next_step: int,
    reply: bytes | None,
    writes_enabled: bool,
    path: str,
    keys: Sequence[torch.Tensor] | None,
    values: Sequence[torch.Tensor] | None,
    *,
    key: bytes | None = None,
) -> bytearray:
    """The record of a committed step (``next_step`` after it): ``keys``/``values`` per layer
    ``[1, H, N, d]`` (any device) when it wrote with ``path``, else None and ``path="none"``.
    Cost: one copy of K and V (2.25 MiB at the reference size) and one hash pass over them."""
    if (keys is None) != (values is None) or (keys is None) != (path == "none"):
        raise InvalidArgument("path", "'none' exactly when there are no keys and values", path)
    if path not in PATHS:
        raise InvalidArgument("path", f"one of {list(PATHS)}", path)
    if not 1 <= next_step <= MAX_NEXT_STEP:
        raise InvalidArgument("next_step", f"an integer in [1, {MAX_NEXT_STEP}] after a step", next_step)
    tokens = 0 if keys is None else int(keys[0].shape[-2])
    tensors: list[tuple[str, torch.Tensor]] = []
    if keys is not None and values is not None:
        if len(keys) != spec.layers or len(values) != spec.layers:
            raise InvalidArgument("keys", f"{spec.layers} layers", f"{len(keys)} and {len(values)}")
        want = (1, spec.heads, tokens, spec.head_dim)
        for layer, (k, v) in enumerate(zip(keys, values)):
            for name, t in (("k", k), ("v", v)):
                if tuple(t.shape) != want:
                    raise InvalidArgument(f"layers.{layer}.{name}", f"shape {list(want)}", list(t.shape))
                tensors.append((f"layers.{layer}.{name}", t[0]))
    return _encode(spec, writer, "step", next_step, reply, writes_enabled, path, tokens, tensors, key)


def encode_reset(
    spec: StateSpec,
    writer: str,
    next_step: int,
    reply: bytes | None,
    writes_enabled: bool,
    *,
    key: bytes | None = None,
    principal: str | None = None,
) -> bytearray:
    """A base that says: the state is W0, with this next step, reply and flag (a Reset), and the
    episode's owner (``principal``, covered by the integrity tag; None for none)."""
    if not 0 <= next_step <= MAX_NEXT_STEP:
        raise InvalidArgument("next_step", f"an integer in [0, {MAX_NEXT_STEP}]", next_step)
    _check_principal_arg(principal)
    return _encode(spec, writer, "reset", next_step, reply, writes_enabled, "none", 0, [], key, principal)


def _encode(
    spec: StateSpec,
    writer: str,
    kind: str,
    next_step: int,
    reply: bytes | None,
    writes_enabled: bool,
    path: str,
    tokens: int,
    tensors: list[tuple[str, torch.Tensor]],
    key: bytes | None,
    principal: str | None = None,
) -> bytearray:
    if reply is not None and not isinstance(reply, bytes):
        raise InvalidArgument("reply", "bytes or None", type(reply).__name__)
    table = _layout(spec, tokens, None if reply is None else len(reply))
    meta = _meta(spec, writer)
    meta.update(
        kind=kind,
        tokens=str(tokens),
        next_step=str(next_step),
        writes_enabled="true" if writes_enabled else "false",
        path=path,
        integrity=_integrity_placeholder(key),
    )
    if principal is not None:
        meta["principal"] = principal
    header = {"__metadata__": meta, **{name: _entry_json(e) for name, e in table}}
    head = _padded(_canonical(header))
    base = _HEADER_LEN_BYTES + len(head)
    out = bytearray(base + (table[-1][1].stop if table else 0))
    for (_, entry), (_, tensor) in zip(table, tensors):
        target = torch.frombuffer(
            out, dtype=torch.uint8, count=entry.stop - entry.start, offset=base + entry.start
        )
        target.view(spec.dtype).view(entry.shape).copy_(tensor)
    if reply:
        out[base + table[-1][1].start :] = reply
    meta["integrity"] = _integrity(header, memoryview(out)[base:], key, domain=RECORD_DOMAIN)
    head = _padded(_canonical(header))
    out[:base] = len(head).to_bytes(_HEADER_LEN_BYTES, "little") + head
    return out


def _meta(spec: StateSpec, writer: str) -> dict[str, str]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "fingerprint": spec.fingerprint,
        "writer": writer,
        "layers": str(spec.layers),
        "heads": str(spec.heads),
        "head_dim": str(spec.head_dim),
        "dtype": _dtype_name(spec.dtype),
    }


def _layout(spec: StateSpec, tokens: int, reply_len: int | None) -> list[tuple[str, _Entry]]:
    """The canonical table: ``layers.{l}.k``, ``.v`` (with a write), then ``reply``."""
    dtype = _SAFETENSORS_DTYPES.get(spec.dtype)
    if dtype is None:
        raise InvalidArgument("dtype", f"one of {sorted(str(d) for d in _SAFETENSORS_DTYPES)}", spec.dtype)
    table, offset = [], 0
    if tokens:
        shape = (spec.heads, tokens, spec.head_dim)
        size = spec.heads * tokens * spec.head_dim * _ITEMSIZE[dtype]
        for layer in range(spec.layers):
            for name in ("k", "v"):
                table.append((f"layers.{layer}.{name}", _Entry(dtype, shape, offset, offset + size)))
                offset += size
    if reply_len is not None:
        table.append(("reply", _Entry("U8", (reply_len,), offset, offset + reply_len)))
    return table


# =============================================================================================
# Decoding


def record_format(data: bytes | bytearray | memoryview) -> str | None:
    """The ``format`` a stored base names (``t2mem.sessions.snapshot`` or this module's), read from
    its header alone; None when the bytes have no readable header (``decode_*`` then says why)."""
    view = memoryview(data).cast("B")
    if len(view) < _HEADER_LEN_BYTES:
        return None
    length = int.from_bytes(view[:_HEADER_LEN_BYTES], "little")
    if not 2 <= length <= min(len(view) - _HEADER_LEN_BYTES, MAX_HEADER_BYTES):
        return None
    try:
        header = json.loads(bytes(view[_HEADER_LEN_BYTES : _HEADER_LEN_BYTES + length]))
    except (ValueError, RecursionError):
        return None
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    value = meta.get("format") if isinstance(meta, dict) else None
    return value if isinstance(value, str) else None


def decode_record(
    spec: StateSpec,
    writer: str,
    data: bytes | bytearray | memoryview,
    *,
    key: bytes | None = None,
    check_reply: ReplyCheck | None = None,
) -> WriteRecord:
    """Validate ``data`` completely, then load it (``SnapshotMismatch`` / ``InvalidSnapshot``).

    ``writer``: this model's writer digest (a record of another one is refused: its write would
    not be the one that was made). Cost: one hash pass, one copy of K and V, one finiteness pass."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidSnapshot("format", "write record bytes", type(data).__name__)
    header, body = _parse_header(memoryview(data).cast("B"))
    meta = header.pop("__metadata__")
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        got = (meta.get("format"), meta.get("format_version"))
        raise SnapshotMismatch([("format", f"{FORMAT} version {FORMAT_VERSION}", got)])
    expected = _meta(spec, writer)
    differences = [(n, want, meta.get(n)) for n, want in expected.items() if meta.get(n) != want]
    if differences:
        raise SnapshotMismatch(differences)
    missing, extra = sorted(_META_KEYS - set(meta)), sorted(set(meta) - _META_KEYS - _OPTIONAL_META_KEYS)
    if missing or extra:
        got = "; ".join(p for p in (missing and f"missing {missing}", extra and f"unknown {extra[:8]}") if p)
        raise InvalidSnapshot("__metadata__", f"exactly the keys {sorted(_META_KEYS)}", got)
    kind, path = meta["kind"], meta["path"]
    if kind not in KINDS:
        raise InvalidSnapshot("kind", f"one of {list(KINDS)}", _short(kind))
    principal = meta.get("principal")
    if principal is not None and (kind != "reset" or PRINCIPAL_NAME.fullmatch(principal) is None):
        raise InvalidSnapshot(
            "principal", "only in a reset record: 1 to 64 of [A-Za-z0-9:._-]", _short(principal)
        )
    if path not in PATHS or (kind == "reset" and path != "none"):
        raise InvalidSnapshot("path", f"one of {list(PATHS)} ('none' for a reset)", _short(path))
    tokens = int(meta["tokens"]) if re.fullmatch(r"0|[1-9][0-9]{0,3}", meta["tokens"]) else -1
    if (tokens == 0) != (path == "none") or not 0 <= tokens <= MAX_TOKENS:
        raise InvalidSnapshot("tokens", f"0 without a write, else 1..{MAX_TOKENS}", _short(meta["tokens"]))
    reply_entry = header.get("reply")
    table = _layout(spec, tokens, None if reply_entry is None else reply_entry.stop - reply_entry.start)
    if [name for name, _ in table] != sorted(header, key=lambda n: header[n].start) or any(
        header[name] != want for name, want in table
    ):
        want = [f"{n} {e.dtype} {list(e.shape)}" for n, e in table]
        raise InvalidSnapshot("tensors", f"exactly {want[:4]}... in canonical order", _short(sorted(header)))
    _check_integrity(
        {"__metadata__": meta, **{k: _entry_json(e) for k, e in header.items()}},
        body,
        meta,
        key,
        domain=RECORD_DOMAIN,
    )
    next_step = _parse_next_step(meta["next_step"])
    if kind == "step" and next_step == 0:
        raise InvalidSnapshot("next_step", "at least 1 after a step", "0")
    if meta["writes_enabled"] not in ("true", "false"):
        raise InvalidSnapshot("writes_enabled", "'true' or 'false'", repr(meta["writes_enabled"]))
    keys = values = None
    if tokens:
        keys, values = [], []
        for layer in range(spec.layers):
            for name, out in (("k", keys), ("v", values)):
                entry = header[f"layers.{layer}.{name}"]
                raw = bytearray(body[entry.start : entry.stop])
                tensor = torch.frombuffer(raw, dtype=spec.dtype).view(entry.shape)
                _check_finite(f"layers.{layer}.{name}", tensor)
                out.append(tensor.unsqueeze(0))
    reply = None if reply_entry is None else _load_reply(body, reply_entry, next_step, check_reply)
    return WriteRecord(
        kind, next_step, reply, meta["writes_enabled"] == "true", path, keys, values, principal
    )
