"""The OpenAPI document of the HTTP calls, generated from the call table (``t2mem_protos.calls``).

Nothing here validates: a body's fields go through the same ``parse_request`` as a gRPC request.
The schemas only document the calls (``GET /openapi.json``, ``/docs``): one path item per call
(``path_items``) and one component per request message (``ActBody``, ``ResetBody``, ...) plus the
shared ``Observation``, ``NDArray`` and ``Error``.
"""

from __future__ import annotations

from typing import Any

from t2mem_protos.calls import CALLS, MAX_EPISODE_ID_LENGTH, CallSpec, FieldSpec

MSGPACK = "application/msgpack"
JSON = "application/json"
_REF = "#/components/schemas/{}"

NDARRAY_SCHEMA: dict[str, Any] = {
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
OBSERVATION_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        "images": {
            "type": "object",
            "description": "camera name -> uint8 [H, W, 3]; every camera of Metadata",
            "additionalProperties": {"$ref": _REF.format("NDArray")},
        },
        "state": {"$ref": _REF.format("NDArray"), "description": "float32 [proprio_dim], finite"},
        "prompt": {"type": "string", "default": ""},
    },
    "required": ["images", "state"],
    "additionalProperties": False,
}
ERROR_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "Every error reply (protos/README.md lists the codes and their HTTP statuses).",
    "properties": {
        "error": {
            "type": "object",
            "properties": {
                "code": {"type": "string", "examples": ["invalid_argument", "wrong_step"]},
                "message": {"type": "string"},
                "details": {"type": "object", "description": "field, expected step, limits (by code)"},
            },
            "required": ["code", "message", "details"],
        }
    },
    "required": ["error"],
}
_KINDS: dict[str, dict[str, Any]] = {
    "episode_id": {"type": "string", "minLength": 1, "maxLength": MAX_EPISODE_ID_LENGTH},
    "step": {"type": "integer", "minimum": 0, "maximum": 2**64 - 1},
    "seed": {"type": "integer", "minimum": 0, "maximum": 2**64 - 1},
    "bool": {"type": "boolean"},
    "observation": {"$ref": _REF.format("Observation")},
    "bytes": {"type": "string", "format": "binary", "description": "msgpack bin, or base64 text in JSON"},
}


def body_name(call: CallSpec) -> str:
    return f"{call.name}Body"


def _field_schema(spec: FieldSpec) -> dict[str, Any]:
    schema = dict(_KINDS[spec.kind])
    if spec.doc and "$ref" not in schema:
        schema["description"] = spec.doc
    if not spec.required and spec.default is not None:
        schema["default"] = spec.default
    return schema


def body_schema(call: CallSpec) -> dict[str, Any]:
    return {
        "type": "object",
        "title": body_name(call),
        "properties": {f.name: _field_schema(f) for f in call.fields},
        "required": [f.name for f in call.fields if f.required],
        "additionalProperties": False,
    }


def component_schemas() -> dict[str, Any]:
    """Every request body's schema and the shared ones, by component name."""
    out: dict[str, Any] = {"NDArray": NDARRAY_SCHEMA, "Observation": OBSERVATION_SCHEMA}
    out["Error"] = ERROR_SCHEMA
    out.update({body_name(c): body_schema(c) for c in CALLS.values() if c.fields})
    return out


def request_body_doc(call: CallSpec) -> dict[str, Any]:
    """A POST call's ``requestBody`` (in its ``path_items`` entry): the body schema in both media types."""
    ref = {"schema": {"$ref": _REF.format(body_name(call))}}
    return {"requestBody": {"required": True, "content": {MSGPACK: ref, JSON: ref}}}


def path_items() -> dict[str, Any]:
    """Every call's OpenAPI path item (``/v1/<path>``): its summary, request body (POST) and
    replies: the reply message in either media type, or an ``Error``."""
    items: dict[str, Any] = {}
    for call in CALLS.values():
        reply = {"schema": {"type": "object", "description": f"the fields of {call.name}Response"}}
        operation: dict[str, Any] = {
            "summary": call.summary,
            "operationId": call.label,
            "responses": {
                "200": {"description": f"{call.name}Response", "content": {MSGPACK: reply, JSON: reply}},
                "default": {
                    "description": "an error, with the HTTP status of its code",
                    "content": {JSON: {"schema": {"$ref": _REF.format("Error")}}},
                },
            },
        }
        if call.http_method != "GET":
            operation.update(request_body_doc(call))
        items[f"/v1/{call.path}"] = {call.http_method.lower(): operation}
    return items
