"""What one request document may contain, checked on its bytes before it is parsed (numpy-free).

A request within the size limit can still cost a parser far more than its size: 16 MiB of msgpack
nils is a list of 16.7 M Python objects, 16 MiB of protobuf map entries half a million messages.
The bounds below are far above what a request needs (an Act is about 30 keys and values) and far
below what costs: every front-end checks them before a parser builds anything.

    MAX_DEPTH    maps and lists nested in one document                      16
    MAX_ITEMS    items of one list, entries of one map, occurrences of one
                 repeated protobuf field (a camera map, a shape)              64
    MAX_VALUES   keys and values in one document (msgpack, JSON), fields
                 in one protobuf message tree                               4096

Arrays and snapshots travel as bytes (msgpack bin, base64 text, protobuf bytes) and count as one
value, whatever their size. Every refusal is a ``WireError`` (``invalid_argument``) naming the
field where the bound was crossed.

* ``scan_msgpack`` reads the framing of one msgpack document (headers only; string, bin and
  number payloads are skipped) and refuses extension types (no request has one), reserved bytes,
  truncated documents and trailing bytes. Cost: O(values) <= O(MAX_VALUES) steps.
* ``check_json_size`` bounds a JSON document's values by counting its separators (a C-speed pass
  of ``bytes.count``); the parsed tree is then held to the item bounds by the wire codec.
* ``scan_proto`` walks a serialized protobuf message with its descriptor: counts fields, map
  entries and repeated occurrences (packed ones by their elements), checks that every string is
  UTF-8 (protobuf's own parser names no field), refuses groups. Cost: O(fields) <= O(MAX_VALUES).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from t2mem_protos.errors import InvalidArgument

MAX_DEPTH = 16
MAX_ITEMS = 64
MAX_VALUES = 4096


class WireError(InvalidArgument):
    """A value that cannot travel or does not match what was expected: names field, expected, got."""

    def __init__(self, field: str, expected: str, got: object) -> None:
        got_text = short(got)
        super().__init__(
            f"{field}: expected {expected}, got {got_text}", {"field": field, "expected": expected}
        )
        self.expected = expected
        self.got = got_text


def short(value: object, limit: int = 120) -> str:
    text = str(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def child(parent: str, key: str, root: str) -> str:
    """The field name of ``key`` inside ``parent`` (``observation.images``; top level: ``key``)."""
    return key if parent == root else f"{parent}.{key}"


def item(parent: str, index: int) -> str:
    return f"{parent}[{index}]"


# ---------------------------------------------------------------------------------------------
# msgpack

# first byte -> (kind, size of the length or payload that follows the byte)
#   kinds: "v" a scalar with a fixed payload, "s" str, "b" bin, "e" ext, "a" array, "m" map
_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}
_FIXED.update({0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8})
_LENGTH = {
    0xD9: ("s", 1), 0xDA: ("s", 2), 0xDB: ("s", 4),
    0xC4: ("b", 1), 0xC5: ("b", 2), 0xC6: ("b", 4),
    0xDC: ("a", 2), 0xDD: ("a", 4), 0xDE: ("m", 2), 0xDF: ("m", 4),
}  # fmt: skip
_EXT = frozenset({0xC7, 0xC8, 0xC9, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8})


def _truncated(root: str) -> WireError:
    return WireError(root, "one msgpack document", "truncated bytes")


def scan_msgpack(data: bytes | bytearray | memoryview, root: str = "body") -> None:
    """Check the framing of one msgpack document against the bounds (see the module docstring);
    raises ``WireError`` naming the field (``root`` for the document itself)."""
    view = memoryview(data)
    end = len(view)
    pos = 0
    values = 0
    # open containers: [items left, path, is a map, next item index, expecting a key]
    stack: list[list[Any]] = []
    path = root
    key_text: str | None = None
    while True:
        # the field of the value about to be read
        if stack:
            top = stack[-1]
            if top[2]:
                path = top[1] if top[4] else child(top[1], key_text if key_text is not None else "?", root)
            else:
                path = item(top[1], top[3])
        values += 1
        if values > MAX_VALUES:
            raise WireError(path, f"a document of at most {MAX_VALUES} keys and values", "more")
        if pos >= end:
            raise _truncated(root)
        byte = view[pos]
        pos += 1
        kind = "v"
        length = 0
        if byte <= 0x7F or byte >= 0xE0:
            pass
        elif 0x80 <= byte <= 0x8F:
            kind, length = "m", byte & 0x0F
        elif 0x90 <= byte <= 0x9F:
            kind, length = "a", byte & 0x0F
        elif 0xA0 <= byte <= 0xBF:
            kind, length = "s", byte & 0x1F
        elif byte in _FIXED:
            pos += _FIXED[byte]
            if pos > end:
                raise _truncated(root)
        elif byte in _LENGTH:
            kind, size = _LENGTH[byte]
            if pos + size > end:
                raise _truncated(root)
            length = int.from_bytes(view[pos : pos + size], "big")
            pos += size
        elif byte in _EXT:
            raise WireError(path, "no msgpack extension types", f"type byte 0x{byte:02x}")
        else:  # 0xc1
            raise WireError(root, "one msgpack document", "the reserved byte 0xc1")
        text: str | None = None
        if kind in "sb":
            if pos + length > end:
                raise _truncated(root)
            if kind == "s" and stack and stack[-1][2] and stack[-1][4]:  # a map key names its value
                text = bytes(view[pos : min(pos + length, pos + 64)]).decode("utf-8", "replace")
            pos += length
        elif kind in "am":
            if len(stack) >= MAX_DEPTH:
                raise WireError(path, f"a document nested at most {MAX_DEPTH} levels deep", "deeper")
            if kind == "a" and length > MAX_ITEMS:
                raise WireError(path, f"a list of at most {MAX_ITEMS} items", length)
            if kind == "m" and length > MAX_ITEMS:
                raise WireError(path, f"a map of at most {MAX_ITEMS} entries", length)
        # the value is read: advance the container it belongs to
        if stack:
            top = stack[-1]
            if top[2]:
                if top[4]:
                    key_text = text
                    top[4] = False
                else:
                    top[4] = True
                    top[0] -= 1
            else:
                top[3] += 1
                top[0] -= 1
        if kind in "am" and length:
            stack.append([length, path, kind == "m", 0, True])
        while stack and stack[-1][0] == 0:
            stack.pop()
        if not stack:
            break
    if pos != end:
        raise WireError(root, "one msgpack document", f"{end - pos} bytes after it")


# ---------------------------------------------------------------------------------------------
# JSON


def json_value_bound(data: bytes | str) -> int:
    """An upper bound of the keys and values of a JSON document: every value but the root follows a
    ``,``, ``:`` or ``[`` (separators inside strings only raise the bound). Cost: three C passes."""
    if isinstance(data, str):
        return data.count(",") + data.count(":") + data.count("[") + 1
    return data.count(b",") + data.count(b":") + data.count(b"[") + 1


def check_json_size(data: bytes | str, root: str = "body") -> None:
    """Refuse a JSON document that may hold more than ``MAX_VALUES`` keys and values, unparsed."""
    bound = json_value_bound(data)
    if bound > MAX_VALUES:
        raise WireError(
            root,
            f"a JSON document of at most {MAX_VALUES} keys and values",
            f"up to {bound} (by its separators)",
        )


# ---------------------------------------------------------------------------------------------
# protobuf

_TYPE_STRING = 9  # FieldDescriptor.TYPE_STRING
_TYPE_GROUP = 10
_TYPE_MESSAGE = 11
_TYPE_BYTES = 12
_FIXED32_TYPES = frozenset({2, 7, 15})  # float, fixed32, sfixed32
_FIXED64_TYPES = frozenset({1, 6, 16})  # double, fixed64, sfixed64
_HIGH_BYTES = bytes(range(0x80, 0x100))


class _Undecodable(Exception):
    pass


def _varint(view: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = 0
    shift = 0
    while True:
        if pos >= end or shift > 63:
            raise _Undecodable
        b = view[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7


def scan_proto(data: bytes | bytearray | memoryview, descriptor: Any, root: str = "request") -> None:
    """Check a serialized message of ``descriptor`` (a protobuf ``Descriptor``) against the bounds
    and its strings for UTF-8 before protobuf parses it; raises ``WireError`` naming the field."""
    view = memoryview(data)
    counter = [0]
    try:
        _scan_message(view, 0, len(view), descriptor, root, root, counter, 0)
    except _Undecodable:
        raise WireError(root, f"a serialized {descriptor.name}", "undecodable bytes") from None


@dataclass(frozen=True)
class _Field:
    name: str
    type: int
    repeated: bool
    message: Any  # the Descriptor of a message field, else None
    counted_as: str  # "entries" (a map) or "occurrences"


_LAYOUTS: dict[str, tuple[dict[int, _Field], bool]] = {}


def _layout(descriptor: Any) -> tuple[dict[int, _Field], bool]:
    """(field number -> ``_Field``, whether it is a map entry) of a message type, cached."""
    known = _LAYOUTS.get(descriptor.full_name)
    if known is None:
        fields = {}
        for number, f in descriptor.fields_by_number.items():
            is_map = f.message_type is not None and f.message_type.GetOptions().map_entry
            fields[number] = _Field(
                f.name, f.type, f.is_repeated, f.message_type, "entries" if is_map else "occurrences"
            )
        known = (fields, descriptor.GetOptions().map_entry)
        _LAYOUTS[descriptor.full_name] = known
    return known


def _scan_message(
    view: memoryview,
    pos: int,
    end: int,
    descriptor: Any,
    path: str,
    root: str,
    counter: list[int],
    depth: int,
) -> None:
    if depth > MAX_DEPTH:
        raise WireError(path, f"a message nested at most {MAX_DEPTH} levels deep", "deeper")
    fields, is_map_entry = _layout(descriptor)
    occurrences: dict[int, int] = {}
    map_key: str | None = None
    while pos < end:
        tag, pos = _varint(view, pos, end)
        number, wire_type = tag >> 3, tag & 7
        if number == 0:
            raise _Undecodable
        counter[0] += 1
        if counter[0] > MAX_VALUES:
            raise WireError(root, f"a message of at most {MAX_VALUES} fields and values", "more")
        if wire_type == 0:
            _, pos = _varint(view, pos, end)
            length, start = 0, pos
        elif wire_type == 1:
            pos += 8
            start, length = pos, 0
        elif wire_type == 5:
            pos += 4
            start, length = pos, 0
        elif wire_type == 2:
            length, start = _varint(view, pos, end)
            pos = start + length
        else:
            raise WireError(root, "a protobuf message without groups", f"wire type {wire_type}")
        if pos > end:
            raise _Undecodable
        field = fields.get(number)
        if field is None or field.type == _TYPE_GROUP:
            continue  # an unknown field: counted, skipped (protobuf keeps it aside)
        name = field.name
        if is_map_entry:
            where = path if name == "key" or map_key is None else child(path, map_key, root)
        else:
            where = child(path, name, root)
        if field.repeated:
            count = 1
            if wire_type == 2 and field.type not in (_TYPE_MESSAGE, _TYPE_STRING, _TYPE_BYTES):
                if field.type in _FIXED32_TYPES:  # packed scalars: counted by their elements
                    count = length // 4
                elif field.type in _FIXED64_TYPES:
                    count = length // 8
                else:
                    count = len(bytes(view[start : start + length]).translate(None, _HIGH_BYTES))
            occurrences[number] = occurrences.get(number, 0) + count
            if occurrences[number] > MAX_ITEMS:
                raise WireError(where, f"at most {MAX_ITEMS} {field.counted_as}", "more")
        if wire_type != 2:
            continue
        if field.type == _TYPE_STRING:
            raw = bytes(view[start : start + length])
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as err:
                raise WireError(where, "UTF-8 text", f"invalid UTF-8 at byte {err.start}") from None
            if is_map_entry and name == "key":
                map_key = text[:64]
        elif field.type == _TYPE_MESSAGE:
            _scan_message(view, start, start + length, field.message, where, root, counter, depth + 1)
