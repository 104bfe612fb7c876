"""Snapshots: bit-exact round trip, import into new episodes, typed mismatches that change nothing."""

from __future__ import annotations

import json

import pytest
import torch

from t2mem_protos.errors import ErrorCode
from t2mem_sessions import SessionStore, SnapshotMismatch, StateSpec, StoreConfig, decode_snapshot
from t2mem_sessions.snapshot import FORMAT, FORMAT_VERSION


def _randomize(store, episode_id, seed):
    generator = torch.Generator().manual_seed(seed)
    with store.use(episode_id) as session:
        for layer in session.state:
            for tensor in layer:
                tensor.copy_(torch.randn(tensor.shape, generator=generator))


def _metadata(data: bytes) -> dict:
    length = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + length])["__metadata__"]


def test_round_trip_into_a_new_episode_is_bit_exact(make_store, fill, read_state, states_equal):
    store = make_store(device=2, host=1, disk=2)
    fill(store, "donor", 0.0)
    _randomize(store, "donor", 7)
    data = store.export_snapshot("donor")
    meta = _metadata(data)
    assert meta["format"] == FORMAT and meta["format_version"] == FORMAT_VERSION
    assert meta["fingerprint"] == "cfg-test-1" and meta["next_step"] == "1" and meta["heads"] == "2"
    store.import_snapshot("clone", data)
    assert states_equal(read_state(store, "clone"), read_state(store, "donor"))
    with store.use("clone") as session:
        assert session.next_step == 1 and session.cached_reply == b"reply-donor"
        assert session.classify(0).value == "repeat"


def test_import_into_another_store_with_the_same_config(
    make_store, spec, init, fill, read_state, states_equal
):
    source = make_store(device=1)
    fill(source, "a", 0.0)
    _randomize(source, "a", 3)
    target = SessionStore(spec, init, StoreConfig(max_sessions=3))
    target.import_snapshot("migrated", source.export_snapshot("a"))
    assert states_equal(read_state(target, "migrated"), read_state(source, "a"))
    target.close()


def test_keep_step_replaces_only_the_memory(make_store, fill, read_state, states_equal):
    store = make_store(device=2)
    fill(store, "donor", 3.0)
    store.reset("target")
    with store.use("target") as session:
        for step in range(4):
            session.commit(step, f"t{step}".encode())
    store.import_snapshot("target", store.export_snapshot("donor"), keep_step=True)
    assert states_equal(read_state(store, "target"), read_state(store, "donor"))
    with store.use("target") as session:
        assert session.next_step == 4 and session.cached_reply == b"t3"


def test_a_non_bytes_reply_is_left_out(make_store):
    store = make_store(device=1)
    store.reset("a")
    with store.use("a") as session:
        session.commit(0, {"actions": [1, 2]})
    decoded = decode_snapshot(store.spec, store.export_snapshot("a"))
    assert decoded.reply is None and decoded.next_step == 1 and decoded.writes_enabled


def test_writes_enabled_travels_with_the_snapshot(make_store):
    store = make_store(device=2)
    store.reset("a", writes_enabled=False)
    store.import_snapshot("b", store.export_snapshot("a"))
    with store.use("b") as session:
        assert session.writes_enabled is False


def test_fingerprint_mismatch_changes_nothing(make_store, spec, init, fill, read_state, states_equal):
    other = SessionStore(
        StateSpec(2, 2, 4, 8, fingerprint="another-model"), init, StoreConfig(max_sessions=1)
    )
    other.reset("x")
    data = other.export_snapshot("x")
    other.close()
    store = make_store(device=2)
    fill(store, "a", 9.0)
    before = read_state(store, "a")
    with pytest.raises(SnapshotMismatch) as err:
        store.import_snapshot("a", data)
    assert err.value.code is ErrorCode.INVALID_ARGUMENT and err.value.field == "data"
    assert err.value.differences == [("fingerprint", "cfg-test-1", "another-model")]
    assert "fingerprint: expected 'cfg-test-1', got 'another-model'" in str(err.value)
    assert states_equal(read_state(store, "a"), before)
    with store.use("a") as session:
        assert session.next_step == 1
    with pytest.raises(SnapshotMismatch):
        store.import_snapshot("new", data)
    assert "new" not in store


def test_shape_mismatch_names_the_sizes(make_store, init):
    wide = StateSpec(2, 3, 4, 8, fingerprint="cfg-test-1")
    wide_init = [layer.map(lambda t: torch.zeros(1, 3, *t.shape[2:])) for layer in init]
    other = SessionStore(wide, wide_init, StoreConfig(max_sessions=1))
    other.reset("x")
    data = other.export_snapshot("x")
    other.close()
    store = make_store(device=1)
    with pytest.raises(SnapshotMismatch, match="heads: expected '2', got '3'"):
        store.import_snapshot("a", data)
    assert "a" not in store


def test_tampered_tensor_shape_is_caught_before_loading(make_store):
    store = make_store(device=1)
    store.reset("a")
    data = store.export_snapshot("a")
    length = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + length])
    header["layers.1.w2"]["shape"] = [2, 4, 8]  # same byte count, transposed shape
    text = json.dumps(header, separators=(",", ":")).encode()
    assert len(text) <= length
    text += b" " * (length - len(text))
    tampered = data[:8] + text + data[8 + length :]
    with pytest.raises(
        SnapshotMismatch, match=r"layers\.1\.w2: expected 'F32 \[2, 8, 4\]', got 'F32 \[2, 4, 8\]'"
    ):
        store.import_snapshot("a", tampered)


@pytest.mark.parametrize("blob", [b"", b"\x00" * 4, b"not a snapshot at all", (10**6).to_bytes(8, "little")])
def test_foreign_bytes_are_a_format_mismatch(make_store, blob):
    store = make_store(device=1)
    with pytest.raises(SnapshotMismatch, match="format"):
        store.import_snapshot("a", blob)


def test_a_plain_safetensors_file_is_a_format_mismatch(make_store):
    from safetensors.torch import save

    store = make_store(device=1)
    with pytest.raises(SnapshotMismatch, match="format: expected 't2mem.sessions.snapshot', got None"):
        store.import_snapshot("a", save({"x": torch.zeros(2)}))
