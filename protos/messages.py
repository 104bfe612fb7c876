"""The replies of the protocol as frozen dataclasses: the server builds them, both transports carry them.

Field names are the proto's (``protos/t2mem.proto``); the HTTP front-end uses the same names, so
one ``reply_to_proto`` / ``reply_to_mapping`` pair encodes a reply for either transport (the
server's side) and one ``reply_from_proto`` / ``reply_from_mapping`` pair decodes it (the SDK's).
``timings`` is a ``{stage: ms}`` dict (``queue_ms`` ... ``total_ms``); ``actions`` a float32
``[prediction_horizon, action_dim]`` array.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos.wire import WireError, tensor_from_proto, tensor_to_proto

TIMING_FIELDS: tuple[str, ...] = tuple(f.name for f in pb.Timings.DESCRIPTOR.fields)


@dataclass(frozen=True)
class CameraSpec:
    name: str
    height: int  # the model's input size; other sizes are resized with padding by the server
    width: int
    channels: int = 3
    dtype: str = "uint8"


@dataclass(frozen=True)
class SessionBudget:
    device_sessions: int = 0
    host_sessions: int = 0
    disk_sessions: int = 0
    idle_ttl_s: float = 0.0


@dataclass(frozen=True)
class WriteRange:
    min_batch: int
    max_batch: int  # 0: no upper limit
    path: str  # "fused" | "torch"


@dataclass(frozen=True)
class WriteTiming:
    batch: int
    fused_ms: float | None = None  # None: not timed (the path cannot run there)
    torch_ms: float | None = None


@dataclass(frozen=True)
class WritePlan:
    """Which memory write serves each batch size, chosen at start-up (by measurement under auto)."""

    mode: str = ""
    ranges: tuple[WriteRange, ...] = ()
    measured: tuple[WriteTiming, ...] = ()
    reason: str = ""
    cpu: str = ""
    isa: str = ""
    kernel: str = ""
    threads: int = 0

    def path_for(self, batch: int) -> str:
        for r in self.ranges:
            if batch >= r.min_batch and (r.max_batch == 0 or batch <= r.max_batch):
                return r.path
        return self.ranges[-1].path if self.ranges else ""


@dataclass(frozen=True)
class Metadata:
    """What the server serves: model, cameras, dims, horizons, limits."""

    protocol_version: int
    server_version: str
    model_name: str
    model_fingerprint: str
    cameras: tuple[CameraSpec, ...]
    proprio_dim: int
    action_dim: int
    prediction_horizon: int
    execution_horizon: int
    write_stride: int
    max_prompt_tokens: int
    state_bytes: int
    session_budget: SessionBudget
    max_batch: int
    max_request_bytes: int
    max_restore_bytes: int
    max_episode_id_length: int
    action_pad_dim: int = 0  # width of an Act's initial noise (the noise_seed recipe)
    write_plan: WritePlan = field(default_factory=WritePlan)
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ResetReply:
    episode_id: str
    next_step: int
    writes_enabled: bool
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ObserveReply:
    episode_id: str
    step: int
    wrote: bool
    replayed: bool
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ActReply:
    episode_id: str
    step: int
    actions: np.ndarray  # float32 [prediction_horizon, action_dim]
    wrote: bool
    replayed: bool
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class EndReply:
    episode_id: str
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class SnapshotReply:
    episode_id: str
    data: bytes  # safetensors bytes (t2mem.sessions.snapshot)
    next_step: int
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class RestoreReply:
    episode_id: str
    next_step: int
    writes_enabled: bool
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class SetWritesReply:
    episode_id: str
    enabled: bool
    timings: dict[str, float] = field(default_factory=dict)


Reply = (
    Metadata | ResetReply | ObserveReply | ActReply | EndReply | SnapshotReply | RestoreReply | SetWritesReply
)

R = TypeVar("R")


def reply_type(method: str) -> type:
    """The reply dataclass of ``method``, as its ``CallSpec`` declares it (``t2mem_protos.calls``,
    which imports this module: looked up when called)."""
    from t2mem_protos.calls import CALLS

    return CALLS[method].reply


def _timings_from_proto(msg: pb.Timings) -> dict[str, float]:
    return {name: float(getattr(msg, name)) for name in TIMING_FIELDS}


def _timings_from_mapping(value: Mapping[str, Any]) -> dict[str, float]:
    return {name: float(value.get(name, 0.0)) for name in TIMING_FIELDS}


def _actions_from_mapping(value: object) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise WireError("actions", "a float32 [prediction_horizon, action_dim] array", type(value).__name__)
    return value if value.flags.writeable else value.copy()


def _nested(cls: type[R]) -> Callable[[Any], R]:
    def build(value: Any) -> R:
        if isinstance(value, Mapping):
            return cls(**{f.name: value[f.name] for f in dataclasses.fields(cls) if f.name in value})
        return cls(**{f.name: getattr(value, f.name) for f in dataclasses.fields(cls)})

    return build


def _cameras(value: Any) -> tuple[CameraSpec, ...]:
    return tuple(_nested(CameraSpec)(c) for c in value)


def _write_plan(value: Any) -> WritePlan:
    """From a ``WritePlan`` message or its mapping (an HTTP body)."""
    get = value.get if isinstance(value, Mapping) else lambda k, d=None: getattr(value, k, d)

    def timing(t: Any) -> WriteTiming:
        if isinstance(t, Mapping):
            return WriteTiming(int(t["batch"]), t.get("fused_ms"), t.get("torch_ms"))
        present = {k: getattr(t, k) if t.HasField(k) else None for k in ("fused_ms", "torch_ms")}
        return WriteTiming(t.batch, **present)

    ranges = tuple(_nested(WriteRange)(r) for r in get("ranges", ()))
    measured = tuple(timing(t) for t in get("measured", ()))
    scalars = {k: get(k, "") for k in ("mode", "reason", "cpu", "isa", "kernel")}
    return WritePlan(ranges=ranges, measured=measured, threads=int(get("threads", 0) or 0), **scalars)


_FROM_PROTO: dict[str, Callable[[Any], Any]] = {
    "timings": _timings_from_proto,
    "actions": lambda t: tensor_from_proto(t, "actions", copy=True),
    "cameras": _cameras,
    "session_budget": _nested(SessionBudget),
    "write_plan": _write_plan,
    "data": bytes,
}
_FROM_MAPPING: dict[str, Callable[[Any], Any]] = {
    "timings": _timings_from_mapping,
    "actions": _actions_from_mapping,
    "cameras": _cameras,
    "session_budget": _nested(SessionBudget),
    "write_plan": _write_plan,
    "data": bytes,
}


def reply_from_proto(method: str, msg: Any) -> Any:
    """The reply dataclass of ``method`` from its gRPC response message."""
    cls = reply_type(method)
    return cls(
        **{f.name: _FROM_PROTO.get(f.name, _same)(getattr(msg, f.name)) for f in dataclasses.fields(cls)}
    )


def reply_from_mapping(method: str, body: Mapping[str, Any]) -> Any:
    """The reply dataclass of ``method`` from a decoded HTTP body (a missing field: its proto default)."""
    cls = reply_type(method)
    default = getattr(pb, f"{method}Response")()
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in body:
            values[f.name] = _FROM_MAPPING.get(f.name, _same)(body[f.name])
        else:
            values[f.name] = _FROM_PROTO.get(f.name, _same)(getattr(default, f.name))
    return cls(**values)


def _same(value: Any) -> Any:
    return value


# ---------------------------------------------------------------------------------------------
# Encoding (the server's side)


def reply_to_mapping(reply: Any) -> dict[str, Any]:
    """A reply as the HTTP body's mapping: field names of the proto, nested messages as mappings,
    arrays as arrays and bytes as bytes (the codec writes both as JSON base64 text)."""
    return {f.name: _plain(getattr(reply, f.name)) for f in dataclasses.fields(reply)}


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def reply_to_proto(method: str, reply: Any) -> Any:
    """A reply as its gRPC response message (``<method>Response``).

    A flat reply (scalars, bytes, one array, the timings dict: every reply but Metadata) is built
    by one constructor call; one with nested messages is filled field by field."""
    cls = getattr(pb, f"{method}Response")
    values: dict[str, Any] = {}
    for name in _field_names(type(reply)):
        item = getattr(reply, name)
        if item is None or (name == "timings" and not item):  # no timings: no submessage
            continue
        if isinstance(item, np.ndarray):
            values[name] = tensor_to_proto(item, name)
        elif isinstance(item, tuple) or dataclasses.is_dataclass(item):
            msg = cls()
            _fill(msg, reply)
            return msg
        else:
            values[name] = item  # the timings dict initializes its submessage
    return cls(**values)


@functools.cache
def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def _fill(msg: Any, value: Any) -> None:
    for f in dataclasses.fields(value):
        item = getattr(value, f.name)
        if item is None:
            continue
        if f.name == "timings":
            for key, ms in item.items():
                setattr(msg.timings, key, ms)
        elif isinstance(item, np.ndarray):
            tensor_to_proto(item, f.name, getattr(msg, f.name))
        elif dataclasses.is_dataclass(item):
            _fill(getattr(msg, f.name), item)
        elif isinstance(item, tuple):
            repeated = getattr(msg, f.name)
            for element in item:
                _fill(repeated.add(), element)
        else:
            setattr(msg, f.name, item)
