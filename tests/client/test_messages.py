"""Replies from gRPC messages and from HTTP bodies become the same dataclasses."""

from __future__ import annotations

import numpy as np
import pytest

from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos.messages import TIMING_FIELDS, ActReply, SessionBudget, reply_from_mapping, reply_from_proto
from t2mem_protos.wire import WireError, tensor_to_proto

ACTIONS = np.arange(64 * 5, dtype=np.float32).reshape(64, 5)


def test_act_reply_from_proto_and_from_mapping_agree() -> None:
    msg = pb.ActResponse(episode_id="e", step=3, wrote=True, replayed=False, timings=pb.Timings(total_ms=2.5))
    tensor_to_proto(ACTIONS, "actions", msg.actions)
    body = {
        "episode_id": "e",
        "step": 3,
        "actions": ACTIONS,
        "wrote": True,
        "replayed": False,
        "timings": {"total_ms": 2.5},
    }
    for reply in (reply_from_proto("Act", msg), reply_from_mapping("Act", body)):
        assert isinstance(reply, ActReply)
        assert (reply.episode_id, reply.step, reply.wrote, reply.replayed) == ("e", 3, True, False)
        np.testing.assert_array_equal(reply.actions, ACTIONS)
        assert set(reply.timings) == set(TIMING_FIELDS) and reply.timings["total_ms"] == 2.5


def test_metadata_nested_fields_and_unknown_keys() -> None:
    body = {
        "protocol_version": 1, "server_version": "0.1.0", "model_name": "tiny", "model_fingerprint": "ab",
        "cameras": [{"name": "front", "height": 64, "width": 64, "channels": 3, "dtype": "uint8"}],
        "proprio_dim": 5, "action_dim": 5, "action_pad_dim": 32, "prediction_horizon": 64,
        "execution_horizon": 32, "write_stride": 16, "max_prompt_tokens": 48, "state_bytes": 10,
        "session_budget": {"device_sessions": 4, "host_sessions": 0, "disk_sessions": 0, "idle_ttl_s": 0.0},
        "max_batch": 16, "max_request_bytes": 1, "max_restore_bytes": 2, "max_episode_id_length": 256,
    }  # fmt: skip
    meta = reply_from_mapping("Metadata", {**body, "added_later": 1})  # unknown keys are ignored
    assert meta.cameras[0].name == "front" and meta.cameras[0].height == 64 and meta.action_pad_dim == 32
    assert meta.session_budget == SessionBudget(4, 0, 0, 0.0)
    assert meta.timings["total_ms"] == 0.0  # missing: the proto default
    msg = pb.MetadataResponse(cameras=[pb.CameraSpec(name="wrist", height=8, width=8)], write_stride=16)
    meta = reply_from_proto("Metadata", msg)
    assert meta.cameras[0].name == "wrist" and meta.write_stride == 16


def test_a_reply_without_actions_is_refused() -> None:
    with pytest.raises(WireError, match="actions"):
        reply_from_mapping("Act", {"episode_id": "e", "step": 0})
    with pytest.raises(WireError, match="actions"):
        reply_from_mapping("Act", {"episode_id": "e", "step": 0, "actions": [1.0, 2.0]})
