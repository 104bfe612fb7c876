"""The call table of the protocol: every call declared once, with its request fields and their rules.

Each ``CallSpec`` names a ``PolicyService`` call (``"Act"``), its HTTP route (``POST /v1/act``),
its gRPC messages, its request type (a frozen dataclass below) and its reply type
(``t2mem_protos.messages``), and the server's engine method that answers it (``entry``).
``parse_request`` is the one validation of a request: every front-end turns what it received
into a plain mapping of field names to values and hands it here (through the server's call
runner, which adds the model's own rules for an observation); the SDK uses the same rules to fail
early. A failure is an ``invalid_argument`` naming the field and what was expected.

A call is declared once, here: adding one is one ``CallSpec`` (with its request and reply
dataclasses and its messages in ``t2mem.proto``), one engine method named by its ``entry``, and
their tests. The gRPC service, the HTTP routes, the OpenAPI document and the SDK's transports
are generated from ``CALLS`` (protos/README.md, "Adding a call").

Field rules (the proto's types, enforced the same on every transport):

    episode_id   a string of 1 to MAX_EPISODE_ID_LENGTH characters
    step         an integer in [0, 2**64)            noise_seed  the same, or absent
    write, keep_step, disable_writes, enabled        booleans (no 0/1, no strings)
    observation  an observation (``t2mem_protos.wire.check_observation`` and the model's checks)
    data         snapshot bytes (base64 text in JSON)
"""

from __future__ import annotations

import base64
import binascii
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from t2mem_protos import messages
from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos.errors import invalid
from t2mem_protos.wire import WireError, observation_from_proto

PROTOCOL_VERSION = 1
MAX_EPISODE_ID_LENGTH = 256
STEP_LIMIT = 1 << 64  # steps and seeds are uint64 on the wire


# ---------------------------------------------------------------------------------------------
# Requests


@dataclass(frozen=True)
class MetadataRequest:
    pass


@dataclass(frozen=True)
class ResetRequest:
    episode_id: str
    disable_writes: bool = False
    keep_step: bool = False


@dataclass(frozen=True)
class ObserveRequest:
    episode_id: str
    step: int
    observation: Any  # a checked observation (the engine's form)


@dataclass(frozen=True)
class ActRequest:
    episode_id: str
    step: int
    observation: Any
    write: bool = False
    noise_seed: int | None = None


@dataclass(frozen=True)
class EndRequest:
    episode_id: str


@dataclass(frozen=True)
class SnapshotRequest:
    episode_id: str


@dataclass(frozen=True)
class RestoreRequest:
    episode_id: str
    data: bytes
    keep_step: bool = False


@dataclass(frozen=True)
class SetWritesRequest:
    episode_id: str
    enabled: bool


Request = (
    MetadataRequest | ResetRequest | ObserveRequest | ActRequest | EndRequest | SnapshotRequest
    | RestoreRequest | SetWritesRequest
)  # fmt: skip

# ---------------------------------------------------------------------------------------------
# Fields


@dataclass(frozen=True)
class FieldSpec:
    """One request field: its name, kind (the rule it follows), whether it is required, its default."""

    name: str
    kind: str  # "episode_id" | "step" | "seed" | "bool" | "observation" | "bytes"
    required: bool = False
    default: Any = None
    doc: str = ""


_EPISODE = FieldSpec("episode_id", "episode_id", True, doc="the episode's ID (the client names it)")
_STEP = FieldSpec("step", "step", True, doc="the episode's next step, or the last one to repeat it")
_OBSERVATION = FieldSpec("observation", "observation", True, doc="images, state, prompt")


@dataclass(frozen=True)
class CallSpec:
    """One call of the protocol: everything the server and the SDK need to know of it.

    ``fields`` are the request's rules, ``request`` the typed request they build, ``reply`` the
    reply dataclass (built with the call's result; both transports encode it). ``entry`` names
    the server's engine method that answers it, and how the engine runs it follows from the
    fields: a call without ``episode_id`` is answered at once; one with a ``step`` (Observe, Act)
    is batched with other episodes' steps and answered exactly once per step; any other runs
    alone, in its episode's order. ``changes``: the call changes an episode from outside its robot
    loop (audited, and on a fleet replica answered once the episode is stored)."""

    name: str  # the gRPC method, e.g. "Act"
    path: str  # the HTTP route under /v1/, e.g. "act"
    http_method: str  # "GET" | "POST"
    fields: tuple[FieldSpec, ...]
    request: type
    reply: type
    summary: str
    changes: bool = False

    @property
    def label(self) -> str:
        """The call's name in metrics, limits and logs (the HTTP path)."""
        return self.path

    @property
    def entry(self) -> str:
        """The engine method that answers the call (``t2mem_server.engine.Engine``): its label."""
        return self.path

    @cached_property
    def field_names(self) -> frozenset[str]:
        """The request's field names, computed once per call (every request checks them)."""
        return frozenset(f.name for f in self.fields)

    @cached_property
    def episode_call(self) -> bool:
        """The call names an episode (it runs in the engine's worker, in the episode's order)."""
        return "episode_id" in self.field_names

    @cached_property
    def step_call(self) -> bool:
        """The call carries a step (batched; exactly once per step, a repeat answered from cache)."""
        return "step" in self.field_names

    @cached_property
    def grpc_request(self) -> type:
        return getattr(pb, f"{self.name}Request")

    @cached_property
    def grpc_response(self) -> type:
        return getattr(pb, f"{self.name}Response")


CALLS: dict[str, CallSpec] = {
    c.name: c
    for c in (
        CallSpec(
            "Metadata", "metadata", "GET", (), MetadataRequest, messages.Metadata,
            "Model, cameras, dims, horizons, budgets and limits",
        ),
        CallSpec(
            "Reset", "reset", "POST",
            (
                _EPISODE,
                FieldSpec("disable_writes", "bool", default=False, doc="start with every write skipped"),
                FieldSpec("keep_step", "bool", default=False, doc="existing episode: reset only the state"),
            ),
            ResetRequest, messages.ResetReply, "Start or restart an episode (its state becomes W0)",
            changes=True,
        ),
        CallSpec(
            "Observe", "observe", "POST", (_EPISODE, _STEP, _OBSERVATION), ObserveRequest,
            messages.ObserveReply, "Read-then-write of one observation",
        ),
        CallSpec(
            "Act", "act", "POST",
            (
                _EPISODE,
                _STEP,
                _OBSERVATION,
                FieldSpec("write", "bool", default=False, doc="commit its write after the reply"),
                FieldSpec("noise_seed", "seed", doc="fixed initial noise of the sampler"),
            ),
            ActRequest, messages.ActReply, "Actions for one observation",
        ),
        CallSpec(
            "End", "end", "POST", (_EPISODE,), EndRequest, messages.EndReply, "Free an episode's state",
            changes=True,
        ),
        CallSpec(
            "Snapshot", "snapshot", "POST", (_EPISODE,), SnapshotRequest, messages.SnapshotReply,
            "An episode's state and bookkeeping as bytes",
        ),
        CallSpec(
            "Restore", "restore", "POST",
            (
                _EPISODE,
                FieldSpec("data", "bytes", True, doc="snapshot bytes (base64 text in JSON)"),
                FieldSpec("keep_step", "bool", default=False, doc="replace only the state (donor memory)"),
            ),
            RestoreRequest, messages.RestoreReply, "Load a snapshot into an episode",
            changes=True,
        ),
        CallSpec(
            "SetWrites", "set_writes", "POST",
            (_EPISODE, FieldSpec("enabled", "bool", True, doc="whether later writes land")),
            SetWritesRequest, messages.SetWritesReply, "Enable or disable the episode's writes",
            changes=True,
        ),
    )
}  # fmt: skip
BY_PATH: dict[str, CallSpec] = {c.path: c for c in CALLS.values()}


# ---------------------------------------------------------------------------------------------
# Validation


ObservationCheck = Callable[[object, str], Any]


def check_episode_id(value: object, field: str = "episode_id") -> str:
    if isinstance(value, str) and 1 <= len(value) <= MAX_EPISODE_ID_LENGTH:
        return value
    if isinstance(value, str):
        got = repr(value) if len(value) <= 80 else f"{len(value)} characters"
    else:
        got = type(value).__name__
    raise invalid(field, f"a string of 1 to {MAX_EPISODE_ID_LENGTH} characters", got)


def check_uint64(value: object, field: str) -> int:
    is_int = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if is_int and 0 <= value < STEP_LIMIT:
        return int(value)
    if not is_int:
        got = type(value).__name__
    elif abs(int(value)).bit_length() > 64:
        got = f"an integer of {abs(int(value)).bit_length()} bits"
    else:
        got = str(int(value))
    raise invalid(field, "an integer in [0, 2**64)", got)


def check_bool(value: object, field: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise invalid(field, "a boolean", type(value).__name__)
    return bool(value)


def _check_bytes(value: object, field: str) -> bytes:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    if isinstance(value, str):
        try:
            return base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError):
            raise invalid(field, "base64 text (JSON) or bytes (msgpack)", "invalid base64") from None
    raise invalid(field, "bytes (base64 text in JSON)", type(value).__name__)


def parse_request(call: CallSpec, fields: Mapping[str, Any], check_observation: ObservationCheck) -> Any:
    """The typed request of ``call`` from a mapping of field names, or ``invalid_argument``.

    Unknown fields are refused, required ones must be present, the others take their defaults.
    ``check_observation(value, field)`` validates an observation (the server's adds the model's
    prompt-length rule and returns the model's form).
    """
    if not isinstance(fields, Mapping):
        raise invalid("body", f"an object with the fields of {call.name}Request", type(fields).__name__)
    known = call.field_names
    unknown = [k for k in fields if k not in known]
    if unknown:
        names = sorted(str(k)[:40] for k in unknown)[:5]
        raise invalid(str(names[0]), f"a field of {call.name}Request ({sorted(known)})", f"unknown {names}")
    values = {}
    for spec in call.fields:
        if spec.name not in fields or (fields[spec.name] is None and not spec.required):
            if spec.required:
                raise invalid(spec.name, f"a value ({spec.doc})", "nothing")
            values[spec.name] = spec.default
            continue
        values[spec.name] = _check_field(spec, fields[spec.name], check_observation)
    return call.request(**values)


def _check_field(spec: FieldSpec, value: object, check_observation: ObservationCheck) -> Any:
    if spec.kind == "episode_id":
        return check_episode_id(value, spec.name)
    if spec.kind in ("step", "seed"):
        return check_uint64(value, spec.name)
    if spec.kind == "bool":
        return check_bool(value, spec.name)
    if spec.kind == "bytes":
        return _check_bytes(value, spec.name)
    if spec.kind == "observation":
        return check_observation(value, spec.name)
    raise AssertionError(f"field kind {spec.kind!r}")  # the table above names only these


def fields_from_proto(call: CallSpec, msg: Any) -> dict[str, Any]:
    """A gRPC request message as the mapping ``parse_request`` takes (an unset optional: absent)."""
    out: dict[str, Any] = {}
    for spec in call.fields:
        if spec.kind == "observation":
            if msg.HasField("observation"):
                out[spec.name] = observation_from_proto(msg.observation, spec.name)
        elif spec.kind == "seed":
            if msg.HasField(spec.name):
                out[spec.name] = getattr(msg, spec.name)
        else:
            out[spec.name] = getattr(msg, spec.name)
    return out


def request_fields(call: CallSpec, values: Mapping[str, Any]) -> dict[str, Any]:
    """The SDK's side: the fields of ``call`` it sends (None and unknown names left out)."""
    names = {f.name for f in call.fields}
    extra = sorted(set(values) - names)
    if extra:
        raise WireError(call.name, f"fields of {call.name}Request ({sorted(names)})", f"unknown {extra}")
    return {k: v for k, v in values.items() if v is not None}
