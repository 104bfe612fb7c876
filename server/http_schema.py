"""Request bodies of the HTTP front-end (pydantic): validation of the decoded body and the OpenAPI schemas.

Field names are those of ``protos/t2mem.proto``. Array fields accept the wire codec's array
objects (already decoded to numpy arrays when validated); ``client.wire.check_observation``
checks their dtypes and shapes afterwards.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema

from server.engine import MAX_EPISODE_ID_LENGTH

NDARRAY_SCHEMA = {
    "type": "object",
    "description": "An array: msgpack data as bin, JSON data as base64 text (C order, little-endian).",
    "properties": {
        "__ndarray__": {"const": True},
        "dtype": {"type": "string", "examples": ["uint8", "float32"]},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "data": {"type": "string", "format": "binary"},
    },
    "required": ["__ndarray__", "dtype", "shape", "data"],
}
NDArray = Annotated[Any, WithJsonSchema(NDARRAY_SCHEMA)]
EpisodeId = Annotated[str, Field(min_length=1, max_length=MAX_EPISODE_ID_LENGTH)]
Step = Annotated[int, Field(ge=0, lt=2**64)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class ObservationBody(_Body):
    images: dict[str, NDArray] = Field(description="camera name -> uint8 [H, W, 3]; every camera of Metadata")
    state: NDArray = Field(description="float32 [proprio_dim], finite")
    prompt: str = ""


class ResetBody(_Body):
    episode_id: EpisodeId
    disable_writes: bool = False
    keep_step: bool = False


class ObserveBody(_Body):
    episode_id: EpisodeId
    step: Step
    observation: ObservationBody


class ActBody(_Body):
    episode_id: EpisodeId
    step: Step
    observation: ObservationBody
    write: bool = False
    noise_seed: Annotated[int, Field(ge=0, lt=2**64)] | None = None


class EpisodeBody(_Body):
    """End and Snapshot."""

    episode_id: EpisodeId


class RestoreBody(_Body):
    episode_id: EpisodeId
    data: bytes | str = Field(description="snapshot bytes: msgpack bin, or base64 text in JSON")
    keep_step: bool = False


class SetWritesBody(_Body):
    episode_id: EpisodeId
    enabled: bool


BODIES: tuple[type[_Body], ...] = (
    ObservationBody,
    ResetBody,
    ObserveBody,
    ActBody,
    EpisodeBody,
    RestoreBody,
    SetWritesBody,
)
