"""The HTTP front-end's OpenAPI document, generated from the call table."""

from __future__ import annotations

from t2mem_protos.calls import CALLS
from t2mem_server.http_schema import component_schemas, path_items


def test_every_call_has_its_path_method_body_and_replies():
    items = path_items()
    assert set(items) == {f"/v1/{c.path}" for c in CALLS.values()}
    schemas = component_schemas()
    for call in CALLS.values():
        (method, operation), *rest = items[f"/v1/{call.path}"].items()
        assert not rest and method == call.http_method.lower()
        assert operation["summary"] == call.summary and operation["operationId"] == call.label
        assert operation["responses"]["default"]["content"]["application/json"]["schema"] == {
            "$ref": "#/components/schemas/Error"
        }
        if call.http_method == "GET":
            assert "requestBody" not in operation
        else:
            ref = operation["requestBody"]["content"]["application/msgpack"]["schema"]["$ref"]
            assert ref.rsplit("/", 1)[1] in schemas  # every referenced body is a component


def test_the_error_schema_names_what_every_error_reply_carries():
    error = component_schemas()["Error"]["properties"]["error"]
    assert set(error["required"]) == {"code", "message", "details"}
