"""Restore trusts nothing: every refusal is a typed ``SnapshotMismatch`` naming what is wrong, and a
refused import changes nothing (state, step, reply, flags, tier, idle time).

Hostile snapshots are forged the way a client could forge them: without a server key the digest is
public, so ``_sign`` recomputes it and only the validation stands between the bytes and the episode.
"""

from __future__ import annotations

import json
import math
import struct

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from t2mem_sessions import InvalidArgument, InvalidSnapshot, SessionStore, SnapshotMismatch, StoreConfig, Tier
from t2mem_sessions.session import MAX_NEXT_STEP
from t2mem_sessions.snapshot import _integrity, decode_snapshot, encode_snapshot
from t2mem_sessions.spec import MAX_STATE_ABS

KEY = b"0123456789abcdef-test-key"
PROPERTY = settings(
    max_examples=200,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


def _randomize(store, episode_id, seed):
    generator = torch.Generator().manual_seed(seed)
    with store.use(episode_id) as session:
        for layer in session.state:
            for tensor in layer:
                tensor.copy_(torch.randn(tensor.shape, generator=generator))


def _split(data: bytes) -> tuple[dict, bytes]:
    n = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def _join(header_text: bytes, body: bytes) -> bytes:
    header_text += b" " * (-len(header_text) % 8)
    return len(header_text).to_bytes(8, "little") + header_text + body


def _sign(header: dict, body: bytes, key: bytes | None = None) -> bytes:
    """``header`` and ``body`` with a fresh integrity tag (what a forger can do without a key)."""
    header = json.loads(json.dumps(header))
    if isinstance(header.get("__metadata__"), dict):
        header["__metadata__"]["integrity"] = _integrity(header, memoryview(body), key)
    return _join(json.dumps(header, sort_keys=True, separators=(",", ":")).encode(), body)


def _snapshot(store, episode_id="donor", seed=7, steps=2) -> bytes:
    store.reset(episode_id)
    _randomize(store, episode_id, seed)
    with store.use(episode_id) as session:
        for step in range(steps):
            session.commit(step, f"reply-{step}".encode())
    return store.export_snapshot(episode_id)


def _decoded_equal(a, b) -> bool:
    same_states = all(
        torch.equal(x.view(torch.int32), y.view(torch.int32))
        for la, lb in zip(a.states, b.states)
        for x, y in zip(la, lb)
    )
    return same_states and (a.next_step, a.reply, a.writes_enabled) == (
        b.next_step,
        b.reply,
        b.writes_enabled,
    )


def _episode(store, episode_id):
    """Everything a refused import must leave as it was."""
    tier = store.tier_of(episode_id)
    with store.use(episode_id) as session:
        state = [layer.map(lambda t: t.detach().clone()) for layer in session.state]
        fields = (session.next_step, session.cached_reply, session.writes_enabled)
    return tier, state, fields


def _same_episode(a, b) -> bool:
    return (
        a[0] == b[0]
        and a[2] == b[2]
        and all(torch.equal(x, y) for la, lb in zip(a[1], b[1]) for x, y in zip(la, lb))
    )


# ---------------------------------------------------------------------------------------------
# Determinism and the format itself


def test_the_same_episode_gives_the_same_bytes(make_store, spec, init):
    store = make_store(device=3)
    data = _snapshot(store)
    assert store.export_snapshot("donor") == data
    store.import_snapshot("clone", data)
    assert store.export_snapshot("clone") == data
    other = SessionStore(spec, init, StoreConfig(max_sessions=1))
    other.import_snapshot("x", data)
    assert other.export_snapshot("x") == data
    other.close()
    header, _ = _split(data)
    n = int.from_bytes(data[:8], "little")
    assert n % 8 == 0 and list(header["__metadata__"]) == sorted(header["__metadata__"])
    assert list(header) == sorted(header)


def test_snapshots_stay_readable_by_safetensors(make_store):
    from safetensors.numpy import load

    data = _snapshot(make_store(device=1))
    tensors = load(data)
    assert tensors["reply"].tobytes() == b"reply-1" and tensors["layers.1.w2"].shape == (2, 8, 4)


def test_keyed_snapshots_carry_a_keyed_tag(make_store, spec, init):
    keyed = SessionStore(spec, init, StoreConfig(max_sessions=2, snapshot_key=KEY))
    data = _snapshot(keyed)
    assert _split(data)[0]["__metadata__"]["integrity"].startswith("blake3-keyed:")
    keyed.import_snapshot("clone", data)
    assert keyed.export_snapshot("clone") == data
    assert KEY.decode() not in repr(keyed.config)
    keyed.close()


@pytest.mark.parametrize(("key", "algorithm"), [(None, "sha256"), (KEY, "hmac-sha256")])
def test_snapshots_of_the_sha256_era_stay_readable(spec, init, key, algorithm):
    """Written before BLAKE3: the same bytes with a sha256 digest or HMAC-SHA256 tag load, bit for
    bit the same episode; one flipped bit in them is refused as before."""
    store = SessionStore(spec, init, StoreConfig(max_sessions=2, snapshot_key=key))
    data = _snapshot(store)
    header, body = _split(data)
    header["__metadata__"]["integrity"] = _integrity(header, memoryview(body), key, algorithm)
    old = _join(json.dumps(header, sort_keys=True, separators=(",", ":")).encode(), body)
    assert old != data and _split(old)[0]["__metadata__"]["integrity"].startswith(algorithm + ":")
    store.import_snapshot("old", old)
    assert store.export_snapshot("old") == data  # re-exported with today's tag
    damaged = bytearray(old)
    damaged[-3] ^= 0x10
    with pytest.raises(InvalidSnapshot, match="integrity: .* got one that does not match"):
        store.import_snapshot("damaged", bytes(damaged))
    assert "damaged" not in store
    store.close()


# ---------------------------------------------------------------------------------------------
# Integrity


def test_a_flipped_bit_in_the_data_is_refused(make_store):
    store = make_store(device=2)
    data = bytearray(_snapshot(store))
    data[-40] ^= 0x04
    with pytest.raises(
        InvalidSnapshot,
        match=r"integrity: expected a digest \(blake3, or sha256 before it\), got one that does not match",
    ):
        store.import_snapshot("a", bytes(data))
    assert "a" not in store


@pytest.mark.parametrize(
    ("source_key", "target_key", "message"),
    [
        (None, KEY, "got an unkeyed blake3 digest"),
        (KEY, None, "got a keyed blake3-keyed tag"),
        (b"another-key-of-16-bytes", KEY, "signed with another key"),
    ],
)
def test_keys_must_agree(spec, init, source_key, target_key, message):
    source = SessionStore(spec, init, StoreConfig(max_sessions=1, snapshot_key=source_key))
    target = SessionStore(spec, init, StoreConfig(max_sessions=1, snapshot_key=target_key))
    data = _snapshot(source)
    with pytest.raises(InvalidSnapshot, match=message) as err:
        target.import_snapshot("x", data)
    assert err.value.part == "integrity" and "x" not in target
    source.close()
    target.close()


def test_a_forged_snapshot_does_not_pass_a_keyed_store(spec, init):
    store = SessionStore(spec, init, StoreConfig(max_sessions=1, snapshot_key=KEY))
    header, body = _split(_snapshot(store))
    header["__metadata__"]["integrity"] = "blake3-keyed:" + "0" * 64
    with pytest.raises(InvalidSnapshot, match="integrity"):
        store.import_snapshot("x", _join(json.dumps(header).encode(), body))
    store.close()


@pytest.mark.parametrize("short_key", [b"", b"too-short", "a-text-key-of-20-chars"])
def test_snapshot_keys_are_checked_without_showing_them(spec, init, short_key):
    with pytest.raises(InvalidArgument, match="snapshot_key") as err:
        SessionStore(spec, init, StoreConfig(max_sessions=1, snapshot_key=short_key))
    assert not short_key or str(short_key) not in str(err.value)


# ---------------------------------------------------------------------------------------------
# Values and bookkeeping (forged with a valid digest: only the validation refuses them)


def _with_value(body: bytes, header: dict, name: str, index: int, value: float) -> bytes:
    start = header[name]["data_offsets"][0] + 4 * index
    return body[:start] + struct.pack("<f", value) + body[start + 4 :]


@pytest.mark.parametrize(
    ("value", "what"),
    [
        (math.nan, "1 NaN, 0 infinite and 0 beyond (the first at flat index 3: nan)"),
        (-math.inf, "0 NaN, 1 infinite and 0 beyond (the first at flat index 3: -inf)"),
        (1e30, "0 NaN, 0 infinite and 1 beyond (the first at flat index 3: 1e+30)"),
        (-10000.5, "0 NaN, 0 infinite and 1 beyond (the first at flat index 3: -10000.5)"),
    ],
)
def test_a_state_outside_the_range_is_refused_naming_the_tensor(make_store, value, what):
    store = make_store(device=2)
    header, body = _split(_snapshot(store))
    forged = _sign(header, _with_value(body, header, "layers.1.b2", 3, value))
    with pytest.raises(InvalidSnapshot) as err:
        store.import_snapshot("a", forged)
    assert (
        err.value.message
        == f"data: snapshot refused: layers.1.b2: expected finite values within ±10000, got {what}"
    )
    assert "a" not in store


def test_a_state_at_the_bound_is_accepted(make_store):
    store = make_store(device=2)
    header, body = _split(_snapshot(store))
    body = _with_value(body, header, "layers.1.b2", 3, -MAX_STATE_ABS)
    store.import_snapshot("a", _sign(header, _with_value(body, header, "layers.0.w1", 0, MAX_STATE_ABS)))
    assert "a" in store


def test_a_store_refuses_an_initial_state_outside_the_range(spec, init):
    big = [s.map(lambda t: t.clone()) for s in init]
    big[1].w2.view(-1)[5] = 2e4
    with pytest.raises(InvalidArgument, match=r"^init: expected finite values within ±10000, got 20000.0$"):
        SessionStore(spec, big, StoreConfig(max_sessions=1))


def test_encoding_a_nan_state_gives_a_snapshot_that_import_refuses(make_store, spec, init):
    states = [layer.map(lambda t: t.clone()) for layer in init]
    states[0].w1[0, 1, 2, 3] = math.nan
    data = encode_snapshot(spec, states, 0, None, True)
    with pytest.raises(InvalidSnapshot, match=r"layers\.0\.w1: expected finite values"):
        decode_snapshot(spec, data)


@pytest.mark.parametrize(
    "text",
    ["-1", "01", "1.0", "1e3", " 1", "", "0x10", str(2**63), str(2**64), "18446744073709551616", "١"],
)
def test_next_step_out_of_range_or_malformed_is_refused(make_store, text):
    store = make_store(device=2)
    header, body = _split(_snapshot(store))
    header["__metadata__"]["next_step"] = text
    with pytest.raises(
        InvalidSnapshot, match=r"next_step: expected a decimal integer in \[0, 9223372036854775807\]"
    ):
        store.import_snapshot("a", _sign(header, body))


def test_the_largest_next_step_is_accepted_and_its_step_counter_is_exhausted(make_store):
    store = make_store(device=2)
    header, body = _split(_snapshot(store))
    header["__metadata__"]["next_step"] = str(MAX_NEXT_STEP)
    store.import_snapshot("a", _sign(header, body))
    with store.use("a") as session:
        assert session.next_step == MAX_NEXT_STEP
        assert session.classify(MAX_NEXT_STEP - 1).value == "repeat"
        with pytest.raises(InvalidArgument, match="step counter is exhausted"):
            session.classify(MAX_NEXT_STEP)
        with pytest.raises(InvalidArgument, match="step counter is exhausted"):
            session.commit(MAX_NEXT_STEP, b"x")
        assert session.next_step == MAX_NEXT_STEP
    assert _split(store.export_snapshot("a"))[0]["__metadata__"]["next_step"] == str(MAX_NEXT_STEP)


@pytest.mark.parametrize(
    ("meta", "match"),
    [
        ({"writes_enabled": "True"}, r"writes_enabled: expected 'true' or 'false'"),
        ({"writes_enabled": True}, r"__metadata__: expected an object of strings"),
        ({"next_step": 2}, r"__metadata__: expected an object of strings"),
        ({"extra": "x"}, r"__metadata__: expected exactly the keys .*unknown \['extra'\]"),
        ({"next_step": None}, r"__metadata__: expected an object of strings"),
    ],
)
def test_metadata_of_the_wrong_type_or_keys_is_refused(make_store, meta, match):
    store = make_store(device=1)
    header, body = _split(_snapshot(store))
    header["__metadata__"].update(meta)
    with pytest.raises(InvalidSnapshot, match=match):
        store.import_snapshot("a", _sign(header, body))


def test_a_missing_metadata_key_is_refused(make_store):
    store = make_store(device=1)
    header, body = _split(_snapshot(store))
    del header["__metadata__"]["writes_enabled"]
    with pytest.raises(InvalidSnapshot, match=r"missing \['writes_enabled'\]"):
        store.import_snapshot("a", _sign(header, body))


def test_a_reply_needs_a_completed_step(make_store):
    store = make_store(device=1)
    header, body = _split(_snapshot(store))
    header["__metadata__"]["next_step"] = "0"
    with pytest.raises(InvalidSnapshot, match="reply: expected no cached reply at next_step 0"):
        store.import_snapshot("a", _sign(header, body))


def test_the_reply_is_revalidated_by_the_check_the_store_was_given(make_store, spec, init):
    data = _snapshot(make_store(device=2))  # reply b"reply-1"
    seen = []

    def check(reply: bytes) -> None:
        seen.append(reply)
        if not reply.startswith(b"ok"):
            raise ValueError("expected a reply of this model, got 7 bytes of something else")

    store = SessionStore(spec, init, StoreConfig(max_sessions=1), reply_check=check)
    try:
        with pytest.raises(InvalidSnapshot, match="reply: expected a reply of this model, got 7 bytes"):
            store.import_snapshot("a", data)
        assert seen == [b"reply-1"] and "a" not in store
    finally:
        store.close()
    make_store(device=1).import_snapshot("a", data)  # a store without a check takes it


# ---------------------------------------------------------------------------------------------
# Damaged structure


def test_every_truncation_is_refused(make_store):
    store = make_store(device=1)
    data = _snapshot(store)
    for end in range(len(data)):
        with pytest.raises(SnapshotMismatch):
            decode_snapshot(store.spec, data[:end])


@pytest.mark.parametrize("delta", [-8, -1, 1, 8, 2**40, -(2**40)])
def test_a_wrong_header_length_is_refused(make_store, delta):
    store = make_store(device=1)
    data = _snapshot(store)
    n = int.from_bytes(data[:8], "little")
    damaged = ((n + delta) % 2**64).to_bytes(8, "little") + data[8:]
    with pytest.raises(SnapshotMismatch, match="format|header|data_offsets|integrity"):
        store.import_snapshot("a", damaged)


def _table_case(header: dict, case: str) -> None:
    w1, b1 = header["layers.0.w1"], header["layers.0.b1"]
    end = header["reply"]["data_offsets"][1]
    if case == "out of range":
        header["reply"]["data_offsets"] = [end - 7, end + 1]
        header["reply"]["shape"] = [8]
    elif case == "overlapping":
        b1["data_offsets"] = [b1["data_offsets"][0] - 4, b1["data_offsets"][1] - 4]
    elif case == "negative":
        w1["data_offsets"] = [-4, w1["data_offsets"][1]]
    elif case == "float offsets":
        w1["data_offsets"] = [0.0, w1["data_offsets"][1]]
    elif case == "bool shape":
        w1["shape"] = [True, 4, 8]
    elif case == "size differs from shape":
        w1["shape"] = [2, 4, 9]
    elif case == "unknown dtype":
        w1["dtype"] = "F8"
    elif case == "extra entry key":
        w1["extra"] = 1
    elif case == "not an object":
        header["layers.0.w1"] = [1, 2]
    elif case == "too many dims":
        w1["shape"] = [1] * 9 + [64]
    elif case == "wrong dtype":
        w1["dtype"] = "F16"
        w1["shape"] = [2, 4, 16]


TABLE_CASES = {
    "out of range": r"reply\.data_offsets: expected 0 <= start <= stop <= \d+",
    "overlapping": r"data_offsets: expected start \d+ \(tensors packed without gaps\), got overlaps",
    "negative": r"layers\.0\.w1\.data_offsets: expected \[start, stop\], integers >= 0",
    "float offsets": r"layers\.0\.w1\.data_offsets: expected \[start, stop\]",
    "bool shape": r"layers\.0\.w1\.shape: expected a list of at most 8 integers",
    "size differs from shape": r"w1\.data_offsets: expected 288 bytes for F32 \[2, 4, 9\], got 256",
    "unknown dtype": r"layers\.0\.w1\.dtype: expected one of",
    "extra entry key": r"layers\.0\.w1: expected an object with exactly dtype, shape, data_offsets",
    "not an object": r"layers\.0\.w1: expected an object with exactly",
    "too many dims": r"layers\.0\.w1\.shape: expected a list of at most 8",
    "wrong dtype": r"layers\.0\.w1: expected 'F32 \[2, 4, 8\]', got 'F16 \[2, 4, 16\]'",
}


@pytest.mark.parametrize("case", sorted(TABLE_CASES))
def test_a_damaged_tensor_table_is_refused_naming_the_entry(make_store, case):
    store = make_store(device=1)
    header, body = _split(_snapshot(store))
    _table_case(header, case)
    with pytest.raises(SnapshotMismatch, match=TABLE_CASES[case]):
        store.import_snapshot("a", _sign(header, body))
    assert "a" not in store


def test_gaps_trailing_bytes_and_extra_tensors_are_refused(make_store):
    store = make_store(device=1)
    header, body = _split(_snapshot(store))
    with pytest.raises(
        InvalidSnapshot, match=r"format: expected \d+ bytes of tensor data, got \d+ bytes \(trailing"
    ):
        store.import_snapshot("a", _sign(header, body + b"\0" * 8))
    gap = json.loads(json.dumps(header))
    start, stop = gap["reply"]["data_offsets"]
    gap["reply"]["data_offsets"] = [start + 1, stop + 1]
    with pytest.raises(InvalidSnapshot, match=r"reply\.data_offsets: expected start \d+ .*gap of 1 bytes"):
        store.import_snapshot("a", _sign(gap, body + b"\0"))
    extra = json.loads(json.dumps(header))
    extra["layers.9.w1"] = {"dtype": "U8", "shape": [4], "data_offsets": [stop, stop + 4]}
    with pytest.raises(SnapshotMismatch, match=r"tensors: expected 'only layers.*got \['layers\.9\.w1'\]"):
        store.import_snapshot("a", _sign(extra, body + b"1234"))


def test_tensors_out_of_the_canonical_order_are_refused(make_store):
    store = make_store(device=1)
    header, body = _split(_snapshot(store))
    a, b = header["layers.0.w1"], header["layers.0.b1"]  # swap the two regions (and their bytes)
    (a0, a1), (b0, b1) = a["data_offsets"], b["data_offsets"]
    swapped = body[b0:b1] + body[a0:a1] + body[b1:]
    a["data_offsets"], b["data_offsets"] = [b1 - b0, b1 - b0 + a1 - a0], [0, b1 - b0]
    with pytest.raises(
        InvalidSnapshot, match=r"layers\.0\.w1\.data_offsets: expected \[0, 256\] \(the canonical"
    ):
        store.import_snapshot("a", _sign(header, swapped))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (b'{"a":1,"a":2}', r"header: expected JSON without duplicate keys, got 'a' twice"),
        (b'{"__metadata__":{"format":"x","format":"y"}}', r"header: expected JSON without duplicate keys"),
        (b'{"x":NaN}', r"format: expected safetensors bytes \(a UTF-8 JSON header\)"),
        (b"[" * 100_000 + b"]" * 100_000, r"format: expected safetensors bytes \(a UTF-8 JSON header\)"),
        (b'{"x":' + b"9" * 5000 + b"}", r"format: expected safetensors bytes \(a UTF-8 JSON header\)"),
        (b'{"x":"\xff"}', r"format: expected safetensors bytes \(a UTF-8 JSON header\)"),
        (b"[1, 2]", r"format: expected safetensors bytes \(a JSON object as header\)"),
        (b'{"__metadata__":[]}', r"__metadata__: expected an object of strings"),
    ],
)
def test_malformed_header_json_is_refused(make_store, text, match):
    store = make_store(device=1)
    with pytest.raises(InvalidSnapshot, match=match):
        store.import_snapshot("a", _join(text, b""))


@pytest.mark.parametrize("data", [None, 17, "text", ["a"]])
def test_non_bytes_are_refused(make_store, data):
    with pytest.raises(InvalidSnapshot, match="format: expected safetensors bytes"):
        make_store(device=1).import_snapshot("a", data)


# ---------------------------------------------------------------------------------------------
# A refused import changes nothing


@pytest.mark.parametrize("tier", ["device", "host", "disk"])
def test_a_refused_import_changes_nothing_on_any_tier(make_store, fill, clock, tier):
    store = make_store(device=1, host=1, disk=2, ttl=10.0, clock=clock)
    fill(store, "a", 1.0)
    with store.use("a") as session:
        session.set_writes(False)
    fill(store, "b", 2.0)
    fill(store, "c", 3.0)  # tiers now: a disk, b host, c device
    target = {"disk": "a", "host": "b", "device": "c"}[tier]
    assert store.tier_of(target).value == tier
    header, body = _split(store.export_snapshot("c"))
    assert store.tier_of(target).value == tier
    header["__metadata__"]["next_step"] = str(2**64)
    forged = _sign(header, body)
    tiers_before = {e: store.tier_of(e) for e in "abc"}
    clock.advance(8.0)
    with pytest.raises(InvalidSnapshot):
        store.import_snapshot(target, forged, keep_step=True)
    with pytest.raises(InvalidSnapshot):
        store.import_snapshot(target, forged)
    assert {e: store.tier_of(e) for e in "abc"} == tiers_before
    clock.advance(3.0)  # the refused imports did not count as use: the idle time runs on
    assert store.expire_idle() == 3


def test_a_refused_import_leaves_the_episode_exactly_as_it_was(make_store, fill):
    store = make_store(device=2)
    fill(store, "a", 5.0)
    with store.use("a") as session:
        session.set_writes(False)
    before = _episode(store, "a")
    header, body = _split(_snapshot(store, "donor"))
    for forged in (
        _sign({**header, "__metadata__": {**header["__metadata__"], "next_step": str(2**64)}}, body),
        _sign(header, _with_value(body, header, "layers.0.w2", 0, math.nan)),
        _sign(header, body)[:-1],
    ):
        for keep_step in (False, True):
            with pytest.raises(SnapshotMismatch):
                store.import_snapshot("a", forged, keep_step=keep_step)
            assert _same_episode(_episode(store, "a"), before)


# ---------------------------------------------------------------------------------------------
# Properties over random damage


def _mutations():
    flip = st.tuples(st.just("flip"), st.integers(0, 10**9), st.integers(0, 7))
    put = st.tuples(st.just("put"), st.integers(0, 10**9), st.integers(0, 255))
    cut = st.tuples(st.just("cut"), st.integers(0, 10**9), st.integers(1, 64))
    insert = st.tuples(st.just("insert"), st.integers(0, 10**9), st.binary(min_size=1, max_size=16))
    truncate = st.tuples(st.just("truncate"), st.integers(0, 10**9), st.just(0))
    return st.lists(st.one_of(flip, put, cut, insert, truncate), min_size=1, max_size=4)


def _mutate(data: bytes, ops) -> bytes:
    out = bytearray(data)
    for op, where, arg in ops:
        i = where % (len(out) + 1)
        if op == "flip" and i < len(out):
            out[i] ^= 1 << arg
        elif op == "put" and i < len(out):
            out[i] = arg
        elif op == "cut":
            del out[i : i + arg]
        elif op == "insert":
            out[i:i] = arg
        elif op == "truncate":
            del out[i:]
    return bytes(out)


@pytest.mark.parametrize("key", [None, KEY], ids=["digest", "hmac"])
@PROPERTY
@given(ops=_mutations())
def test_random_damage_is_refused_or_restores_exactly_the_original(spec, init, key, ops):
    store = SessionStore(spec, init, StoreConfig(max_sessions=3, snapshot_key=key))
    try:
        data = _snapshot(store, "donor")
        store.reset("control")
        _randomize(store, "control", 11)
        control = _episode(store, "control")
        target = _episode(store, "donor")
        damaged = _mutate(data, ops)
        try:
            store.import_snapshot("donor", damaged)
        except SnapshotMismatch:
            pass
        assert _same_episode(_episode(store, "donor"), target)  # refused, or the very same content
        assert _same_episode(_episode(store, "control"), control)
    finally:
        store.close()


# Hostile headers: any JSON in any slot, re-signed (the digest is public), never passes unchecked.
_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)
_SLOTS = st.sampled_from(
    [
        ("__metadata__", "next_step"),
        ("__metadata__", "writes_enabled"),
        ("__metadata__", "layers"),
        ("__metadata__", "format_version"),
        ("__metadata__",),
        ("layers.0.w1",),
        ("layers.0.w1", "shape"),
        ("layers.1.b2", "data_offsets"),
        ("reply", "shape"),
        ("reply", "dtype"),
        ("reply",),
        ("layers.2.w1",),
    ]
)


@PROPERTY
@given(slot=_SLOTS, value=_JSON)
def test_any_value_in_any_header_slot_is_refused_or_equivalent(make_store, slot, value):
    store = make_store(device=1)
    original = _snapshot(store, "donor")
    header, body = _split(original)
    node = header
    for part in slot[:-1]:
        node = node[part]
    node[slot[-1]] = value
    try:
        forged = _sign(header, body)
    except (TypeError, ValueError):  # not JSON-encodable (NaN floats): the forger cannot send it either
        return
    try:
        decoded = decode_snapshot(store.spec, forged)
    except SnapshotMismatch:
        return
    assert _decoded_equal(decoded, decode_snapshot(store.spec, original))


def test_a_valid_snapshot_of_every_tier_decodes_to_its_episode(make_store, fill):
    store = make_store(device=1, host=1, disk=2)
    for i, name in enumerate("abc"):
        fill(store, name, float(i))
    assert store.tier_of("a") is Tier.DISK
    decoded = decode_snapshot(store.spec, store.export_snapshot("a"))
    assert all(bool((t == 0.0).all()) for layer in decoded.states for t in layer)
    assert decoded.next_step == 1 and decoded.reply == b"reply-a"
