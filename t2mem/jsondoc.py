"""JSON files read within bounds: a size cap, a nesting cap, and every parse failure one error type.

``json.loads`` alone turns hostile files into untyped failures: nesting a few thousand levels deep
raises ``RecursionError``, an integer of more than 4300 digits a bare ``ValueError``, bytes that
are not UTF-8 a ``UnicodeDecodeError``. ``read`` refuses all of these, and a file larger than its
cap, as ``DocumentError`` (what was expected, what was found) before or instead of parsing.

Cost: one read of at most ``max_bytes`` bytes, one regular-expression pass over the text to
measure the nesting, then ``json.loads``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

MAX_DEPTH = 32  # objects / arrays inside one another; t2mem's own documents need at most 5

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_BRACKET = re.compile(r"[\[\]{}]")


class DocumentError(ValueError):
    """A JSON file that cannot be read: ``what`` went wrong, ``expected`` / ``got`` say how."""

    def __init__(self, what: str, expected: str, got: str):
        self.what, self.expected, self.got = what, expected, got
        super().__init__(f"{what}: expected {expected}, got {got}")


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, as an error message quotes a value it refuses
    (a hostile value is not echoed whole)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def nesting(text: str) -> int:
    """The deepest nesting of objects and arrays in JSON ``text`` (brackets inside strings do not
    count); 0 for a bare number or string. Cost: linear in len(text)."""
    depth = deepest = 0
    for m in _BRACKET.finditer(_STRING.sub("", text)):
        depth += 1 if m.group() in "[{" else -1
        deepest = max(deepest, depth)
    return deepest


def parse(raw: bytes, *, max_depth: int = MAX_DEPTH) -> Any:
    """The document in ``raw`` (UTF-8 JSON, nested at most ``max_depth`` deep)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise DocumentError(
            "encoding", "UTF-8 text", f"undecodable bytes ({err.reason} at {err.start})"
        ) from None
    depth = nesting(text)
    if depth > max_depth:
        raise DocumentError("nesting", f"objects and arrays at most {max_depth} deep", f"{depth} deep")
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise DocumentError("json", "valid JSON", f"a parse error ({err})") from None
    except (ValueError, RecursionError) as err:  # e.g. an integer past Python's 4300-digit limit
        raise DocumentError(
            "json", "valid JSON within Python's limits", f"{type(err).__name__} ({err})"
        ) from None


def read(path: str | Path, *, max_bytes: int, max_depth: int = MAX_DEPTH) -> Any:
    """The document in file ``path``, refused unread when it is larger than ``max_bytes``.
    A missing file raises ``FileNotFoundError``; an unreadable one ``OSError``."""
    p = Path(path)
    size = p.stat().st_size
    if size > max_bytes:
        raise DocumentError("size", f"at most {max_bytes:,} bytes", f"{size:,} bytes")
    with p.open("rb") as f:
        raw = f.read(max_bytes + 1)  # the file may have grown since stat
    if len(raw) > max_bytes:
        raise DocumentError("size", f"at most {max_bytes:,} bytes", f"more than {max_bytes:,} bytes")
    return parse(raw, max_depth=max_depth)
