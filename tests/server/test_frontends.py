"""Every call of the protocol (``t2mem_protos.calls.CALLS``) reaches the engine through every
front-end it applies to, and the engine answers it: a call added to the table but left out of a
front-end, or without its engine method, fails here."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path
from types import SimpleNamespace

import pytest

from t2mem_protos.calls import CALLS
from t2mem_server import openpi_ws
from t2mem_server.engine import Engine
from t2mem_server.grpc_service import SERVICE_NAME, policy_handlers
from t2mem_server.http_app import build_app
from t2mem_server.http_schema import path_items
from t2mem_server.steps import StepRunner


@pytest.mark.parametrize("name", sorted(CALLS))
def test_every_call_is_a_grpc_method(name):
    handlers = policy_handlers(None)  # the runner is only used when a call runs
    details = SimpleNamespace(method=f"/{SERVICE_NAME}/{name}", invocation_metadata=())
    handler = handlers.service(details)
    assert handler is not None and handler.unary_unary is not None, name


def test_every_call_is_an_http_route_and_in_the_openapi_document():
    app = build_app(None, None, None)
    routes = {(r.path, m) for r in app.routes for m in getattr(r, "methods", ()) or ()}
    documented = path_items()
    for call in CALLS.values():
        path = f"/v1/{call.path}"
        assert (path, call.http_method) in routes, call.name
        assert call.http_method.lower() in documented[path], call.name


def _openpi_calls_made() -> set[str]:
    """The calls ``openpi_ws`` makes: every ``CALLS["..."]`` in its source."""
    tree = ast.parse(Path(inspect.getfile(openpi_ws)).read_text())
    return {
        node.slice.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Subscript)
        and isinstance(node.value, ast.Name)
        and node.value.id == "CALLS"
        and isinstance(node.slice, ast.Constant)
    }


def test_every_call_is_decided_for_openpi_and_the_served_ones_are_made():
    assert set(openpi_ws.OPENPI_CALLS) == set(CALLS)
    served = {name for name, how in openpi_ws.OPENPI_CALLS.items() if how is not None}
    assert _openpi_calls_made() == served


@pytest.mark.parametrize("name", sorted(CALLS))
def test_every_call_has_its_engine_method_returning_its_reply(name):
    call = CALLS[name]
    if call.step_call:  # batched: the step runner's part that answers them
        assert callable(getattr(StepRunner, call.entry, None)), call.entry
        return
    method = getattr(Engine, call.entry, None)
    assert callable(method), f"Engine.{call.entry}"
    assert inspect.signature(method).return_annotation in (call.reply.__name__, call.reply), call.entry
