"""What a checkpoint may hold: every ``config.json`` field bounded, the weights' header checked
against the config, before anything is allocated. ``t2mem.checkpoint.load`` calls these.

Every refusal is a ``CheckpointError`` naming the file, the field (a JSON path such as
``config.vision.patch_size``, or ``tensor 'vlm.0.attn.q.weight'``), what was expected and what was
found. The limits (``LIMITS`` per field, the totals below) sit far above every configuration in
use (the reference, π0.5's sizes, is given in brackets) and bound what a hostile file can make a
loader build or allocate:

    config.json, norm_stats.json   at most 1 MiB each, JSON nested at most 32 deep
    tokenizer.model                at most 64 MiB (Gemma's SentencePiece model: 4.2 MiB)
    model.safetensors header       at most 16 MiB of JSON (the reference's: about 0.3 MiB)
    image tokens per camera        at most 4,096 [256]
    prefix tokens                  image tokens x cameras + max_prompt_tokens, at most 8,192 [816]
    parameters                     at most 10,000,000,000 [3,421,330,210], counted on the meta
                                   device (no memory) before any weight is read

and every weight is finite. Norm stats are checked by ``t2mem.normalize`` (finite, at most
``MAX_ABS`` in magnitude, std > 0 or q01 <= q99 for the mode in use).

Cost: a few milliseconds for the config and the header; the finite check reads each weight once
as it is loaded.
"""

from __future__ import annotations

import dataclasses
import math
import re
import struct
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from t2mem import jsondoc
from t2mem.config import EULER_TAUS, LORA_TARGETS, TIME_EMBEDDING_DTYPES, PolicyConfig
from t2mem.jsondoc import shown
from t2mem.tokenizer import FILE_TOKENIZERS, TOKENIZER_FILE
from t2mem.tokenizer import names as tokenizer_names

MIB = 1 << 20
MAX_JSON_BYTES = 1 * MIB  # config.json, norm_stats.json
MAX_TOKENIZER_BYTES = 64 * MIB
MAX_HEADER_BYTES = 16 * MIB  # model.safetensors' JSON header
MAX_IMAGE_TOKENS = 4096  # per camera
MAX_PREFIX_TOKENS = 8192
MAX_PARAMETERS = 10_000_000_000
MAX_CAMERAS = 16
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")  # camera names
_SAFETENSORS_ITEMSIZE = {
    "BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
    "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8,
}  # fmt: skip


class CheckpointError(Exception):
    """A checkpoint that cannot be loaded. ``path``, ``field``, ``expected``, ``got`` say why."""

    def __init__(self, path: Path | str, field: str, expected: str, got: str):
        self.path, self.field, self.expected, self.got = str(path), field, expected, got
        super().__init__(f"{path}: {field}: expected {expected}, got {got}")


def read_json(path: Path, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """The JSON document in ``path``, within ``max_bytes`` and ``jsondoc.MAX_DEPTH``."""
    if not path.is_file():
        raise CheckpointError(path, "file", "an existing file", "missing")
    try:
        return jsondoc.read(path, max_bytes=max_bytes)
    except jsondoc.DocumentError as err:
        raise CheckpointError(path, err.what, err.expected, err.got) from None
    except OSError as err:
        raise CheckpointError(path, "file", "a readable file", f"{type(err).__name__} ({err})") from None


def refuse_unknown_keys(doc: Mapping[str, Any], path: Path, known: Iterable[str], where: str) -> None:
    """``doc`` (at JSON path ``where``, "" or ending in ".") has no key outside ``known``."""
    unknown = sorted(set(doc) - set(known))
    if unknown:
        first = unknown[0]
        raise CheckpointError(
            path,
            where + (first if first.isprintable() and len(first) <= 60 else shown(first)),
            f"only the keys {sorted(known)}",
            f"unknown key(s) {shown(unknown)}",
        )


# ---------------------------------------------------------------------------------------------
# config.json: one limit per field


@dataclass(frozen=True)
class Limit:
    """A number in [lo, hi] (an end excluded when ``open_lo`` / ``open_hi``); finite always."""

    lo: float
    hi: float
    open_lo: bool = False
    open_hi: bool = False
    even: bool = False

    def admits(self, x: float) -> bool:
        if not math.isfinite(x):
            return False
        above = x > self.lo if self.open_lo else x >= self.lo
        below = x < self.hi if self.open_hi else x <= self.hi
        return above and below and (not self.even or x % 2 == 0)

    def describe(self, kind: type) -> str:
        ends = f"{'(' if self.open_lo else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.open_hi else ']'}"
        what = "an even integer" if self.even else ("an integer" if kind is int else "a finite number")
        return f"{what} in {ends}"


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e7 else f"{x:g}"


def _count(lo: int, hi: int, even: bool = False) -> Limit:
    return Limit(lo, hi, even=even)


_POSITIVE_SMALL = Limit(0.0, 1.0, open_lo=True)  # epsilons
_STD = Limit(0.0, 10.0)  # initialization scales
_PERIOD = Limit(0.0, 1e6, open_lo=True)
_BASE = Limit(0.0, 1e12, open_lo=True)  # RoPE bases
_WIDTH, _MLP, _DEPTH, _HEADS = _count(1, 16384), _count(1, 65536), _count(1, 64), _count(1, 256)
_STACK = {"width": _WIDTH, "depth": _DEPTH, "mlp_dim": _MLP, "num_heads": _HEADS, "num_kv_heads": _HEADS,
          "head_dim": _count(2, 1024, even=True)}  # fmt: skip

LIMITS: dict[str, Limit] = {
    "vision.image_size": _count(1, 2048),
    "vision.patch_size": _count(1, 2048),
    "vision.width": _WIDTH,
    "vision.depth": _DEPTH,
    "vision.mlp_dim": _MLP,
    "vision.num_heads": _HEADS,
    **{f"vlm.{k}": v for k, v in _STACK.items()},
    **{f"expert.{k}": v for k, v in _STACK.items()},
    "memory.num_tokens": _count(1, 256),
    "memory.heads": _HEADS,
    "memory.head_dim": _count(2, 1024, even=True),
    "memory.hidden": _WIDTH,
    "memory.adapter_rank": _count(0, 1024),
    "memory.gate_init": Limit(-1.0, 1.0, open_lo=True, open_hi=True),  # tanh(alpha)
    "memory.rho_init": Limit(-100.0, 100.0),
    "memory.init_std": _STD,
    "memory.embed_std": _STD,
    "memory.proj_std": _STD,
    "memory.rope_base": _BASE,
    "memory.norm_eps": _POSITIVE_SMALL,
    "vocab_size": _count(1, 1 << 20),
    "max_prompt_tokens": _count(1, 4096),
    "proprio_dim": _count(1, 1024),
    "action_dim": _count(1, 1024),
    "state_pad_dim": _count(1, 1024),
    "action_pad_dim": _count(1, 1024),
    "proprio_tokens": _count(1, 64),
    "horizon": _count(1, 1024),
    "num_steps": _count(1, 1000),
    "time_beta_alpha": Limit(0.0, 1e3, open_lo=True),
    "time_min_period": _PERIOD,
    "time_max_period": _PERIOD,
    "rope_base": _BASE,
    "norm_eps": _POSITIVE_SMALL,
    "vlm_lora.rank": _count(0, 1024),
    "vlm_lora.alpha": Limit(0.0, 1e6, open_lo=True),
}


def _check_name(v: str) -> str | None:
    return None if 1 <= len(v) <= 128 and v.isprintable() else "a printable name of 1 to 128 characters"


def _check_tokenizer(v: str) -> str | None:
    known = sorted(tokenizer_names())
    return None if v in known else f"one of {known}"


def _check_cameras(v: tuple) -> str | None:
    names_ok = all(isinstance(c, str) and _NAME.fullmatch(c) for c in v)
    if 1 <= len(v) <= MAX_CAMERAS and names_ok and len(set(v)) == len(v):
        return None
    return (
        f"1 to {MAX_CAMERAS} distinct camera names (letters, digits, '_', '.', '-'; at most 64 "
        "characters; not starting with a punctuation mark)"
    )


def _check_targets(v: tuple) -> str | None:
    ok = all(isinstance(t, str) and t in LORA_TARGETS for t in v) and len(set(v)) == len(v)
    return None if ok else f"distinct names from {list(LORA_TARGETS)}"


def _one_of(choices: tuple[str, ...]) -> Callable[[Any], str | None]:
    return lambda v: None if v in choices else f"one of {list(choices)}"


TEXT_CHECKS: dict[str, Callable[[Any], str | None]] = {
    "name": _check_name,
    "time_embedding_dtype": _one_of(TIME_EMBEDDING_DTYPES),
    "euler_taus": _one_of(EULER_TAUS),
    "tokenizer": _check_tokenizer,
    "cameras": _check_cameras,
    "vlm_lora.targets": _check_targets,
}


def leaf_fields(cls: type = PolicyConfig, prefix: str = "") -> dict[str, type]:
    """Every leaf field of ``cls`` and its sub-configs by dotted name, with its type hint."""
    hints = typing.get_type_hints(cls)
    out: dict[str, type] = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            out.update(leaf_fields(hint, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = hint
    return out


def _leaf(path: Path, name: str, value: Any, hint: Any) -> Any:
    """``value`` of field ``name`` checked against its type and limit; returns it as the config
    holds it (an int given for a float as a float, a list as a tuple)."""
    field = f"config.{name}"
    if hint is bool:
        if not isinstance(value, bool):
            raise CheckpointError(path, field, "true or false", shown(value))
        return value
    if hint in (int, float):
        is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not is_number or (hint is int and not isinstance(value, int)):
            kind = "an integer" if hint is int else "a number"
            raise CheckpointError(path, field, kind, shown(value))
        limit = LIMITS.get(name)
        if limit is not None and not limit.admits(value):
            raise CheckpointError(path, field, limit.describe(hint), shown(value))
        return float(value) if hint is float else value
    if hint is str:
        if not isinstance(value, str):
            raise CheckpointError(path, field, "a string", shown(value))
    elif typing.get_origin(hint) is tuple:
        if not isinstance(value, list):
            raise CheckpointError(path, field, "a list", shown(value))
        value = tuple(value)
    check = TEXT_CHECKS.get(name)
    problem = check(value) if check is not None else None
    if problem:
        raise CheckpointError(path, field, problem, shown(value))
    return value


def _values(path: Path, cls: type, raw: Any, where: str) -> dict[str, Any]:
    """The fields of ``cls`` from ``raw`` (defaults where absent), each checked: a flat dict by
    dotted name (``vision.patch_size``)."""
    field = f"config.{where}".rstrip(".")
    if not isinstance(raw, dict):
        raise CheckpointError(path, field, "an object", type(raw).__name__)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    refuse_unknown_keys(raw, path, names, f"{field}.")
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        hint, name = hints[f.name], where + f.name
        if f.name in raw:
            value = raw[f.name]
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = (
                dataclasses.asdict(f.default_factory())
                if dataclasses.is_dataclass(hint)
                else f.default_factory()
            )
        else:
            raise CheckpointError(path, f"config.{name}", "a value (the field has no default)", "missing")
        if dataclasses.is_dataclass(hint):
            out.update(_values(path, hint, value, name + "."))
        else:
            out[name] = _leaf(path, name, list(value) if isinstance(value, tuple) else value, hint)
    return out


def _relations(path: Path, v: Mapping[str, Any]) -> None:
    """The constraints between fields (divisibility, equal sizes, totals), each naming its field."""
    per_image = (v["vision.image_size"] // v["vision.patch_size"]) ** 2
    prefix = per_image * len(v["cameras"]) + v["max_prompt_tokens"]
    memory_width = v["memory.heads"] * v["memory.head_dim"]
    rules = [  # (holds, field, expected)
        (v["vision.patch_size"] <= v["vision.image_size"], "vision.patch_size", "at most vision.image_size"),
        (
            v["vision.image_size"] % v["vision.patch_size"] == 0,
            "vision.image_size",
            f"a multiple of vision.patch_size ({v['vision.patch_size']})",
        ),
        (
            v["vision.width"] % v["vision.num_heads"] == 0,
            "vision.width",
            f"a multiple of vision.num_heads ({v['vision.num_heads']})",
        ),
    ]
    for s in ("vlm", "expert"):
        heads = v[f"{s}.num_heads"]
        rules.append((heads % v[f"{s}.num_kv_heads"] == 0, f"{s}.num_kv_heads", f"a divisor of {heads}"))
    for f in ("depth", "num_heads", "num_kv_heads", "head_dim"):
        same = v[f"expert.{f}"] == v[f"vlm.{f}"]
        rules.append((same, f"expert.{f}", f"vlm.{f} ({v[f'vlm.{f}']}; joint attention)"))
    rules += [
        (
            memory_width == v["expert.width"],
            "memory.heads",
            f"memory.heads * memory.head_dim = expert.width ({v['expert.width']}), not {memory_width}",
        ),
        (
            v["proprio_dim"] <= v["state_pad_dim"],
            "proprio_dim",
            f"at most state_pad_dim ({v['state_pad_dim']})",
        ),
        (
            v["action_dim"] <= v["action_pad_dim"],
            "action_dim",
            f"at most action_pad_dim ({v['action_pad_dim']})",
        ),
        (
            v["time_min_period"] < v["time_max_period"],
            "time_min_period",
            f"less than time_max_period ({v['time_max_period']:g})",
        ),
        (
            not v["vlm_lora.rank"] or len(v["vlm_lora.targets"]) > 0,
            "vlm_lora.targets",
            "at least one target when vlm_lora.rank > 0",
        ),
        (
            per_image <= MAX_IMAGE_TOKENS,
            "vision.patch_size",
            f"at most {MAX_IMAGE_TOKENS} tokens per image ((image_size / patch_size)^2 = {per_image})",
        ),
        (
            prefix <= MAX_PREFIX_TOKENS,
            "max_prompt_tokens",
            f"a prefix of at most {MAX_PREFIX_TOKENS} tokens (image tokens x cameras + max_prompt_tokens "
            f"= {prefix})",
        ),
    ]
    for holds, name, expected in rules:
        if not holds:
            raise CheckpointError(path, f"config.{name}", expected, shown(v[name]))


def check_config(raw: Any, path: Path) -> PolicyConfig:
    """The ``config`` object of config.json as a ``PolicyConfig``: every field of every sub-config
    typed and within ``LIMITS``, no unknown key, the relations between fields held."""
    values = _values(path, PolicyConfig, raw, "")
    _relations(path, values)
    try:
        return PolicyConfig.from_dict(raw)
    except (ValueError, TypeError) as err:  # a rule of PolicyConfig this module does not know
        raise CheckpointError(path, "config", "a valid PolicyConfig", str(err)) from None


def check_parameters(model: torch.nn.Module, path: Path) -> int:
    """The parameter count of ``model`` (built on the meta device), refused above MAX_PARAMETERS."""
    n = sum(p.numel() for p in model.parameters())
    if n > MAX_PARAMETERS:
        raise CheckpointError(
            path, "config (parameter count)", f"at most {MAX_PARAMETERS:,} parameters", f"{n:,}"
        )
    return n


def check_tokenizer_file(root: Path, tokenizer: str) -> None:
    """A file-backed tokenizer's model: present, and at most MAX_TOKENIZER_BYTES."""
    if tokenizer not in FILE_TOKENIZERS:
        return
    path = root / TOKENIZER_FILE
    if not path.is_file():
        raise CheckpointError(
            path, "file", f"an existing file (config.tokenizer is {tokenizer!r})", "missing"
        )
    size = path.stat().st_size
    if size > MAX_TOKENIZER_BYTES:
        raise CheckpointError(path, "size", f"at most {MAX_TOKENIZER_BYTES:,} bytes", f"{size:,} bytes")


# ---------------------------------------------------------------------------------------------
# model.safetensors: the header against the config


def read_header(path: Path) -> tuple[dict[str, dict[str, Any]], int]:
    """(tensor entries by name, body size in bytes) of a safetensors file, every entry checked:
    a known dtype, a shape of non-negative integers, in-bounds offsets that hold exactly the shape's
    bytes. Reads the header only."""
    size = path.stat().st_size
    with path.open("rb") as f:
        prefix = f.read(8)
        if len(prefix) < 8:
            raise CheckpointError(path, "header", "an 8-byte header length", f"a {size}-byte file")
        (n,) = struct.unpack("<Q", prefix)
        if not 2 <= n <= min(MAX_HEADER_BYTES, size - 8):
            raise CheckpointError(
                path, "header length",
                f"2 to {min(MAX_HEADER_BYTES, max(size - 8, 0)):,} bytes (at most {MAX_HEADER_BYTES:,} "
                f"and within the {size:,}-byte file)", f"{n:,}",
            )  # fmt: skip
        raw = f.read(n)
    try:
        header = jsondoc.parse(raw, max_depth=3)
    except jsondoc.DocumentError as err:
        raise CheckpointError(path, f"header {err.what}", err.expected, err.got) from None
    if not isinstance(header, dict):
        raise CheckpointError(path, "header", "a JSON object", type(header).__name__)
    body = size - 8 - n
    meta = header.pop("__metadata__", {})
    if not isinstance(meta, dict) or not all(isinstance(x, str) for x in meta.values()):
        raise CheckpointError(path, "header __metadata__", "an object of strings", shown(meta))
    for name, entry in header.items():
        where = f"tensor {shown(name)}"
        if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}:
            raise CheckpointError(path, where, "an object of dtype, shape and data_offsets", shown(entry))
        dtype, shape, offsets = entry["dtype"], entry["shape"], entry["data_offsets"]
        if dtype not in _SAFETENSORS_ITEMSIZE:
            raise CheckpointError(path, where, f"a dtype among {sorted(_SAFETENSORS_ITEMSIZE)}", shown(dtype))
        if not (isinstance(shape, list) and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0
                                                for d in shape)):  # fmt: skip
            raise CheckpointError(path, where, "a shape of non-negative integers", shown(shape))
        ok = isinstance(offsets, list) and len(offsets) == 2
        ok = ok and all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)
        if not ok or not 0 <= offsets[0] <= offsets[1] <= body:
            raise CheckpointError(path, where, f"data_offsets [start, end] within the {body:,}-byte body",
                                  shown(offsets))  # fmt: skip
        nbytes = math.prod(shape) * _SAFETENSORS_ITEMSIZE[dtype]
        if offsets[1] - offsets[0] != nbytes:
            raise CheckpointError(path, where, f"{nbytes:,} bytes ({dtype} {shape})",
                                  f"{offsets[1] - offsets[0]:,} bytes")  # fmt: skip
    return header, body


def check_layout(path: Path, header: Mapping[str, Mapping[str, Any]], body: int) -> None:
    """The entries of a checked header lie back to back over the whole body (the format's rule)."""
    spans = sorted((e["data_offsets"][0], e["data_offsets"][1], n) for n, e in header.items())
    end = 0
    for start, stop, name in spans:
        if start != end:
            raise CheckpointError(path, f"tensor {shown(name)}", f"data starting at byte {end:,} (entries "
                                  "back to back)", f"byte {start:,}")  # fmt: skip
        end = stop
    if end != body:
        raise CheckpointError(path, "body", f"{end:,} bytes (the tensors' total)", f"{body:,} bytes")


def check_weights(path: Path, expected: Mapping[str, tuple[tuple[int, ...], str]], config_name: str) -> None:
    """The safetensors header of ``path`` against ``expected`` (name -> (shape, safetensors dtype
    such as "F32")): no tensor missing, none unknown, every shape and dtype as the config says,
    the data laid out as the format requires."""
    header, body = read_header(path)
    for n in sorted(expected):
        if n not in header:
            raise CheckpointError(
                path, f"tensor {n!r}", f"shape {list(expected[n][0])} (from config.json)", "missing"
            )
    unknown = sorted(set(header) - set(expected))
    if unknown:
        raise CheckpointError(
            path, f"tensor {shown(unknown[0])}", f"no such tensor in config {config_name!r}",
            f"{len(unknown)} unknown tensor(s)",
        )  # fmt: skip
    for n, (shape, dtype) in expected.items():
        got_shape, got_dtype = tuple(header[n]["shape"]), header[n]["dtype"]
        if got_shape != shape:
            raise CheckpointError(
                path, f"tensor {n!r}", f"shape {list(shape)} (from config.json)", f"shape {list(got_shape)}"
            )
        if got_dtype != dtype:
            raise CheckpointError(path, f"tensor {n!r}", f"dtype {_torch_name(dtype)}", f"dtype {got_dtype}")
    check_layout(path, header, body)


_TORCH_DTYPES = {"F32": torch.float32, "BF16": torch.bfloat16, "F16": torch.float16, "F64": torch.float64}


def safetensors_dtype(dtype: torch.dtype) -> str:
    """The safetensors name of a float dtype ("F32", "BF16", ...)."""
    return next(k for k, v in _TORCH_DTYPES.items() if v == dtype)


def _torch_name(dtype: str) -> str:
    return str(_TORCH_DTYPES.get(dtype, dtype))


def check_finite(path: Path, name: str, tensor: torch.Tensor) -> None:
    """A weight with a NaN or an infinity is refused, naming the tensor and how many.

    Cost: one sum over the tensor (a NaN or an infinity makes the sum non-finite); only when the
    sum is not finite (a bad value, or finite values overflowing) is every element tested.
    """
    if bool(torch.isfinite(tensor.sum())):
        return
    finite = torch.isfinite(tensor)
    if not bool(finite.all()):
        bad = int((~finite).sum())
        raise CheckpointError(path, f"tensor {name!r}", "finite values", f"{bad:,} NaN or infinite value(s)")
