"""The call table: every call declared once; one validation of a request's fields for every transport."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos.calls import (
    CALLS,
    MAX_EPISODE_ID_LENGTH,
    ActRequest,
    ResetRequest,
    RestoreRequest,
    fields_from_proto,
    parse_request,
    request_fields,
)
from t2mem_protos.errors import InvalidArgument
from t2mem_protos.messages import ActReply, reply_from_proto, reply_to_mapping, reply_to_proto
from t2mem_protos.wire import WireError


def _obs(value: object, field: str) -> object:
    return ("checked", value, field)


def test_every_rpc_of_the_service_is_in_the_table_with_its_messages():
    service = pb.DESCRIPTOR.services_by_name["PolicyService"]
    assert set(CALLS) == {m.name for m in service.methods}
    for method in service.methods:
        call = CALLS[method.name]
        assert call.grpc_request.DESCRIPTOR.full_name == method.input_type.full_name
        assert call.grpc_response.DESCRIPTOR.full_name == method.output_type.full_name
        proto_fields = {f.name for f in call.grpc_request.DESCRIPTOR.fields}
        assert {f.name for f in call.fields} == proto_fields, method.name
        reply_fields = {f.name for f in dataclasses.fields(call.reply)}
        assert reply_fields == {f.name for f in call.grpc_response.DESCRIPTOR.fields}, method.name
    assert len({c.path for c in CALLS.values()}) == len(CALLS)


def test_parse_applies_defaults_and_the_observation_check():
    req = parse_request(CALLS["Act"], {"episode_id": "e", "step": 3, "observation": {"o": 1}}, _obs)
    assert req == ActRequest("e", 3, ("checked", {"o": 1}, "observation"), write=False, noise_seed=None)
    assert parse_request(CALLS["Reset"], {"episode_id": "e"}, _obs) == ResetRequest("e")
    restore = parse_request(CALLS["Restore"], {"episode_id": "e", "data": "AAE="}, _obs)
    assert restore == RestoreRequest("e", b"\x00\x01")


@pytest.mark.parametrize(
    ("call", "fields", "field", "expected"),
    [
        ("Reset", {}, "episode_id", "a value"),
        ("Reset", {"episode_id": ""}, "episode_id", "1 to 256 characters"),
        ("Reset", {"episode_id": "x" * (MAX_EPISODE_ID_LENGTH + 1)}, "episode_id", "1 to 256 characters"),
        ("Reset", {"episode_id": 7}, "episode_id", "a string"),
        ("Reset", {"episode_id": "e", "disable_writes": 1}, "disable_writes", "a boolean"),
        ("Reset", {"episode_id": "e", "keep": True}, "keep", "a field of ResetRequest"),
        ("Observe", {"episode_id": "e", "observation": {}}, "step", "a value"),
        ("Observe", {"episode_id": "e", "step": -1, "observation": {}}, "step", "[0, 2**64)"),
        ("Observe", {"episode_id": "e", "step": 2**64, "observation": {}}, "step", "[0, 2**64)"),
        ("Observe", {"episode_id": "e", "step": 10**5000, "observation": {}}, "step", "[0, 2**64)"),
        ("Observe", {"episode_id": "e", "step": True, "observation": {}}, "step", "[0, 2**64)"),
        ("Observe", {"episode_id": "e", "step": 1.0, "observation": {}}, "step", "[0, 2**64)"),
        (
            "Act",
            {"episode_id": "e", "step": 0, "observation": {}, "noise_seed": -3},
            "noise_seed",
            "[0, 2**64)",
        ),
        ("Restore", {"episode_id": "e", "data": "not base64!"}, "data", "base64"),
        ("Restore", {"episode_id": "e", "data": 5}, "data", "bytes"),
        ("SetWrites", {"episode_id": "e"}, "enabled", "a value"),
    ],
)
def test_bad_fields_are_invalid_arguments_naming_the_field(call, fields, field, expected):
    with pytest.raises(InvalidArgument) as err:
        parse_request(CALLS[call], fields, _obs)
    assert err.value.field == field and expected in err.value.message, err.value.message
    assert len(err.value.message) < 400  # an enormous value is described, not echoed


def test_a_body_that_is_not_a_mapping_is_refused():
    with pytest.raises(InvalidArgument, match="^body: expected an object"):
        parse_request(CALLS["End"], [1, 2], _obs)


def test_proto_fields_leave_an_unset_optional_out():
    msg = pb.ActRequest(episode_id="e", step=2, write=True)
    msg.observation.prompt = "p"
    msg.observation.state.dtype = "float32"
    msg.observation.state.shape[:] = [0]
    fields = fields_from_proto(CALLS["Act"], msg)
    assert "noise_seed" not in fields and fields["write"] is True and fields["observation"]["prompt"] == "p"
    msg.noise_seed = 0
    assert fields_from_proto(CALLS["Act"], msg)["noise_seed"] == 0
    no_obs = fields_from_proto(CALLS["Observe"], pb.ObserveRequest(episode_id="e", step=1))
    with pytest.raises(InvalidArgument, match="^observation: expected a value"):
        parse_request(CALLS["Observe"], no_obs, _obs)


def test_the_sdk_side_refuses_unknown_fields():
    with pytest.raises(WireError, match="unknown"):
        request_fields(CALLS["End"], {"episode_id": "e", "step": 1})
    assert request_fields(CALLS["Act"], {"episode_id": "e", "noise_seed": None}) == {"episode_id": "e"}


def test_replies_encode_for_both_transports_and_decode_back():
    actions = np.arange(12, dtype=np.float32).reshape(3, 4)
    timings = dict.fromkeys(("queue_ms", "total_ms"), 1.5)
    reply = ActReply("e", 4, actions, wrote=True, replayed=False, timings=timings)
    back = reply_from_proto("Act", reply_to_proto("Act", reply))
    np.testing.assert_array_equal(back.actions, actions)
    assert (back.episode_id, back.step, back.wrote, back.timings["total_ms"]) == ("e", 4, True, 1.5)
    mapping = reply_to_mapping(reply)
    assert mapping["actions"] is actions and mapping["timings"] == timings
