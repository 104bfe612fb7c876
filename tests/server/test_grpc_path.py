"""The per-call shortcuts of the gRPC path keep what they replace: a reply built by one constructor
encodes to the same bytes as one filled field by field, cached dtypes and metric children give the
same results as fresh lookups, and profiler regions exist exactly while a profiler records."""

from __future__ import annotations

from contextlib import nullcontext

import numpy as np
import pytest
import torch

from t2mem_protos import messages, wire
from t2mem_protos.calls import CALLS
from t2mem_server import profiling

TIMINGS = {name: float(i) * 0.5 for i, name in enumerate(messages.TIMING_FIELDS)}  # queue_ms 0.0: unset


def _filled(method: str, reply: object) -> bytes:
    msg = CALLS[method].grpc_response()
    messages._fill(msg, reply)
    return msg.SerializeToString()


REPLIES = {
    "Reset": messages.ResetReply("ep", 3, True, TIMINGS),
    "Observe": messages.ObserveReply("ep", 4, True, False, TIMINGS),
    "Act": messages.ActReply(
        "ep", 5, np.linspace(-1, 1, 12, dtype=np.float32).reshape(4, 3), False, True, TIMINGS
    ),
    "End": messages.EndReply("ep"),
    "Snapshot": messages.SnapshotReply("ep", b"\x00\x01snapshot", 7, TIMINGS),
    "Restore": messages.RestoreReply("ep", 0, False, {}),
    "SetWrites": messages.SetWritesReply("ep", False, TIMINGS),
}


@pytest.mark.parametrize("method", sorted(REPLIES))
def test_flat_replies_encode_as_filled(method: str) -> None:
    reply = REPLIES[method]
    msg = messages.reply_to_proto(method, reply)
    assert msg.SerializeToString() == _filled(method, reply)
    back = messages.reply_from_proto(method, msg)
    if method == "Act":
        np.testing.assert_array_equal(back.actions, reply.actions)
    assert back.episode_id == "ep"


def test_metadata_reply_with_nested_messages_encodes_as_filled() -> None:
    meta = messages.Metadata(
        protocol_version=1,
        server_version="1.0",
        model_name="tiny",
        model_fingerprint="abc",
        cameras=(messages.CameraSpec("front", 8, 8), messages.CameraSpec("wrist", 8, 8)),
        proprio_dim=5,
        action_dim=3,
        prediction_horizon=4,
        execution_horizon=2,
        write_stride=2,
        max_prompt_tokens=16,
        state_bytes=1024,
        session_budget=messages.SessionBudget(1, 2, 3, 4.0),
        max_batch=4,
        max_request_bytes=1 << 20,
        max_restore_bytes=2 << 20,
        max_episode_id_length=256,
        action_pad_dim=4,
        write_plan=messages.WritePlan(
            mode="auto", ranges=(messages.WriteRange(1, 0, "torch"),), measured=(), reason="r"
        ),
    )
    msg = messages.reply_to_proto("Metadata", meta)
    assert msg.SerializeToString() == _filled("Metadata", meta)
    assert [c.name for c in msg.cameras] == ["front", "wrist"]


def test_wrong_field_type_is_still_refused() -> None:
    with pytest.raises(TypeError):
        messages.reply_to_proto("End", messages.EndReply(episode_id=7))  # type: ignore[arg-type]


def test_cached_dtypes_match_fresh_ones_and_refusals_repeat() -> None:
    for name in ("float32", "<f4", ">f4", "uint8", "bool", "int64"):
        first = wire.wire_dtype(name, "x")
        assert wire.wire_dtype(name, "x") == first == wire._wire_dtype(name, "x")
        assert first.byteorder in ("<", "=", "|")
    assert wire.wire_dtype(np.dtype(">i4"), "x") == np.dtype("<i4")
    for _ in range(2):  # a refused name is refused every time, never cached as accepted
        with pytest.raises(wire.WireError, match="x: expected a bool, integer or floating dtype"):
            wire.wire_dtype("complex64", "x")
        with pytest.raises(wire.WireError):
            wire.wire_dtype("object", "x")


def test_profiler_regions_only_while_recording() -> None:
    assert isinstance(profiling.region("t2mem.act"), nullcontext)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        with profiling.region("t2mem.test-region"):
            torch.ones(2) + 1
    assert "t2mem.test-region" in {e.name for e in prof.events()}
    assert isinstance(profiling.region("t2mem.act"), nullcontext)


def test_metric_children_cached_and_counted(reference_policy) -> None:
    from t2mem_server.engine import Engine
    from t2mem_server.metrics import ServerMetrics
    from t2mem_sessions import SessionStore, StoreConfig

    store = SessionStore(
        Engine.state_spec(reference_policy), reference_policy.init_states(), StoreConfig(max_sessions=1)
    )
    try:
        metrics = ServerMetrics(store)
        for _ in range(3):
            metrics.count("grpc", "act", "ok")
            metrics.observe_timings("act", {"decode_ms": 2.0, "queue_ms": 0.0})
        text = metrics.render()[0].decode()
    finally:
        store.close()
    assert 't2mem_requests_total{call="act",code="ok",frontend="grpc"} 3.0' in text
    assert 't2mem_stage_seconds_count{call="act",stage="decode"} 3.0' in text
    assert 'stage="queue"' not in text  # zero stages are not recorded
