"""Restore through both front-ends of a real ``t2mem-serve``: hostile or damaged snapshots are refused
as ``invalid_argument`` on ``data`` (never ``internal``), and a refused Restore changes nothing, in
the target episode or any other. Also, on a server with a snapshot key and a small spill tier: only
its own snapshots restore, and disk-tier failures are typed, path-free, logged once per cause, and
move nothing (the failures are real: the spill directory replaced by a plain file, spill files that
are symlinks to ``/dev/full``, a spill file removed under the server).

Snapshots are forged as a client can forge them: a server without a key protects its snapshots
with a public BLAKE3 digest, which ``_sign`` recomputes, so only the server's validation stands
between the bytes and the episode.
"""

from __future__ import annotations

import json
import math
import struct

import grpc
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from t2mem_protos import wire
from t2mem_sessions.snapshot import _integrity

KEY = b"a-secret-snapshot-key-for-tests"
MIB = 1 << 20
INVALID = (grpc.StatusCode.INVALID_ARGUMENT, 422)


@pytest.fixture(scope="module")
def server(serve):
    server = serve()
    yield server
    server.terminate()


@pytest.fixture(scope="module")
def keyed_server(serve, reference_policy, tmp_path_factory):
    """A server with a snapshot key and a small spill tier: one device slot, one host buffer (plus
    the transfer reserve), two spill files. Yields the server, the spill root and its spill dir."""
    from t2mem_server.engine import Engine

    key_file = tmp_path_factory.mktemp("key") / "snapshot.key"
    key_file.write_bytes(KEY + b"\n")
    nbytes = Engine.state_spec(reference_policy).nbytes
    root = tmp_path_factory.mktemp("spill-root")
    room = f"{2.5 * nbytes / MIB:.6f}"
    server = serve(
        "--snapshot-key-file", str(key_file),
        "--max-sessions", "1", "--host-mb", room, "--disk-mb", room, "--spill-dir", str(root),
    )  # fmt: skip
    (spill,) = root.glob("t2mem-spill-*")
    yield server, root, spill
    server.terminate()


@pytest.fixture(scope="module", params=["grpc", "http"])
def client(request, server, connect):
    c = connect(server, request.param)
    yield c
    c.close()


def _split(data: bytes) -> tuple[dict, bytes]:
    n = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def _sign(header: dict, body: bytes) -> bytes:
    header = json.loads(json.dumps(header))
    header["__metadata__"]["integrity"] = _integrity(header, memoryview(body), None)
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + body


def _with_reply(data: bytes, reply: bytes) -> bytes:
    header, body = _split(data)
    start, stop = header["reply"]["data_offsets"]
    header["reply"] = {"dtype": "U8", "shape": [len(reply)], "data_offsets": [start, start + len(reply)]}
    return _sign(header, body[:start] + reply)


def _with_value(data: bytes, name: str, index: int, value: float) -> bytes:
    header, body = _split(data)
    at = header[name]["data_offsets"][0] + 4 * index
    return _sign(header, body[:at] + struct.pack("<f", value) + body[at + 4 :])


def _with_meta(data: bytes, **meta: str) -> bytes:
    header, body = _split(data)
    header["__metadata__"].update(meta)
    return _sign(header, body)


@pytest.fixture(scope="module")
def episodes(client, make_obs):
    """A donor (two steps: its snapshot caches an Act reply), a target and a control episode."""
    fe = client.frontend
    names = {"donor": f"donor-{fe}", "target": f"target-{fe}", "control": f"control-{fe}"}
    for i, ep in enumerate(names.values()):
        client.reset(ep)
        client.act(ep, 0, make_obs(10 + i), write=True, noise_seed=1)
        client.act(ep, 1, make_obs(20 + i), write=True, noise_seed=2)
    names["snapshot"] = client.snapshot(names["donor"])["data"]
    return names


def _refused(client, call_error, ep, data, *, keep_step=False):
    with pytest.raises(call_error) as err:
        client.restore(ep, data, keep_step=keep_step)
    e = err.value
    assert e.code == "invalid_argument" and e.status in INVALID, (e.code, e.status, e.message)
    assert e.message.startswith("data: "), e.message
    return e.message


def _unchanged(client, episodes, before):
    for role in ("target", "control"):
        assert client.snapshot(episodes[role])["data"] == before[role], role


def _before(client, episodes):
    return {role: client.snapshot(episodes[role])["data"] for role in ("target", "control")}


def test_snapshots_are_deterministic_over_the_wire(client, episodes):
    assert client.snapshot(episodes["donor"])["data"] == episodes["snapshot"]


@pytest.mark.parametrize(("value", "what"), [(math.nan, "1 NaN"), (math.inf, "1 infinite")])
def test_a_non_finite_state_is_refused_naming_the_tensor(client, episodes, call_error, value, what):
    before = _before(client, episodes)
    forged = _with_value(episodes["snapshot"], "layers.0.w2", 5, value)
    for keep_step in (False, True):
        message = _refused(client, call_error, episodes["target"], forged, keep_step=keep_step)
        assert "layers.0.w2: expected finite values" in message and what in message, message
    _refused(client, call_error, "fresh-episode", forged)
    with pytest.raises(call_error) as err:
        client.snapshot("fresh-episode")
    assert err.value.code == "not_found"  # a refused Restore created nothing
    _unchanged(client, episodes, before)


@pytest.mark.parametrize("next_step", [str(2**64 - 1), str(2**64), str(2**63), "-3", "1e9"])
def test_next_step_out_of_range_is_refused_on_both_front_ends(
    client, episodes, call_error, make_obs, next_step
):
    before = _before(client, episodes)
    message = _refused(
        client, call_error, episodes["target"], _with_meta(episodes["snapshot"], next_step=next_step)
    )
    assert "next_step: expected a decimal integer in [0, 9223372036854775807]" in message
    _unchanged(client, episodes, before)
    assert client.snapshot(episodes["target"])["next_step"] == 2  # the episode still answers


def test_the_largest_next_step_restores_and_answers(client, episodes, call_error, make_obs):
    ep = f"far-{client.frontend}"
    r = client.restore(ep, _with_meta(episodes["snapshot"], next_step=str(2**63 - 1)))
    assert r["next_step"] == 2**63 - 1
    assert client.act(ep, 2**63 - 2, make_obs(10))["replayed"]  # the cached reply answers
    with pytest.raises(call_error) as err:
        client.act(ep, 2**63 - 1, make_obs(10))
    assert err.value.code == "invalid_argument" and "step counter is exhausted" in err.value.message
    assert client.snapshot(ep)["next_step"] == 2**63 - 1
    client.end(ep)


def _reply_cases(data: bytes) -> dict[str, bytes]:
    _, body = _split(data)
    header, _ = _split(data)
    start, stop = header["reply"]["data_offsets"]
    good = wire.unpackb(body[start:stop])
    h, a = good["actions"].shape
    nan = good["actions"].copy()
    nan[3, 1] = np.nan
    return {
        "other shape": wire.packb(
            {"call": "act", "actions": np.zeros((h, a + 1), np.float32), "wrote": True}
        ),
        "float64 actions": wire.packb(
            {"call": "act", "actions": good["actions"].astype(np.float64), "wrote": True}
        ),
        "NaN actions": wire.packb({"call": "act", "actions": nan, "wrote": True}),
        "no actions": wire.packb({"call": "act", "wrote": True}),
        "observe with actions": wire.packb({"call": "observe", "actions": good["actions"], "wrote": True}),
        "unknown call": wire.packb({"call": "reset", "wrote": True}),
        "wrote not a bool": wire.packb({"call": "observe", "wrote": 1}),
        "not a map": wire.packb([1, 2, 3]),
        "not msgpack": b"\xc1\xc1\xc1",
        "deep nesting": b"\x91" * 100_000 + b"\xc0",
        "truncated": body[start : stop - 5],
    }


REPLY_MESSAGES = {
    "other shape": "reply: expected actions float32",
    "float64 actions": "reply: expected actions float32",
    "NaN actions": "reply: expected finite actions",
    "no actions": "reply: expected the keys of an act or observe reply",
    "observe with actions": "reply: expected the keys of an act or observe reply",
    "unknown call": "reply: expected the keys of an act or observe reply",
    "wrote not a bool": "reply: expected a bool 'wrote'",
    "not a map": "reply: expected the keys of an act or observe reply",
    "not msgpack": "reply: expected a msgpack reply",
    "deep nesting": "reply: expected a msgpack reply",
    "truncated": "reply: expected a msgpack reply",
}


@pytest.mark.parametrize("case", sorted(REPLY_MESSAGES))
def test_a_crafted_cached_reply_is_refused(client, episodes, call_error, case):
    before = _before(client, episodes)
    forged = _with_reply(episodes["snapshot"], _reply_cases(episodes["snapshot"])[case])
    message = _refused(client, call_error, episodes["target"], forged)
    assert REPLY_MESSAGES[case] in message, message
    _unchanged(client, episodes, before)


def _damaged(data: bytes) -> dict[str, bytes]:
    header, body = _split(data)
    n = int.from_bytes(data[:8], "little")
    overlap = json.loads(json.dumps(header))
    a, b = overlap["layers.0.b1"]["data_offsets"]
    overlap["layers.0.b1"]["data_offsets"] = [a - 4, b - 4]
    wrong_type = json.loads(json.dumps(header))
    wrong_type["__metadata__"]["writes_enabled"] = True
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x10
    return {
        "empty": b"",
        "truncated header": data[: 8 + n // 2],
        "truncated data": data[:-3],
        "header length too large": (n + 8).to_bytes(8, "little") + data[8:],
        "header length huge": (2**63).to_bytes(8, "little") + data[8:],
        "trailing bytes": data + b"\0" * 8,
        "flipped bit": bytes(flipped),
        "overlapping offsets": _sign(overlap, body),
        "metadata of the wrong type": _sign(wrong_type, body),
        "not a snapshot": b"PK\x03\x04 a zip file",
        "other format version": _with_meta(data, format_version="1"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "empty",
        "truncated header",
        "truncated data",
        "header length too large",
        "header length huge",
        "trailing bytes",
        "flipped bit",
        "overlapping offsets",
        "metadata of the wrong type",
        "not a snapshot",
        "other format version",
    ],
)
def test_damaged_bytes_are_invalid_argument_never_internal(client, episodes, call_error, case):
    before = _before(client, episodes)
    _refused(client, call_error, episodes["target"], _damaged(episodes["snapshot"])[case])
    _unchanged(client, episodes, before)


def test_a_flipped_bit_names_the_integrity_check(client, episodes, call_error):
    data = bytearray(episodes["snapshot"])
    data[-100] ^= 0x01
    message = _refused(client, call_error, episodes["target"], bytes(data))
    expected = "integrity: expected a digest (blake3, or sha256 before it), got one that does not match"
    assert expected in message, message


@settings(
    max_examples=40,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    ops=st.lists(
        st.tuples(
            st.sampled_from(["flip", "put", "cut", "truncate"]), st.integers(0, 10**9), st.integers(0, 255)
        ),
        min_size=1,
        max_size=3,
    )
)
def test_random_damage_is_refused_or_restores_the_original(client, episodes, call_error, ops):
    data = bytearray(episodes["snapshot"])
    for op, where, arg in ops:
        i = where % (len(data) + 1)
        if op == "flip" and i < len(data):
            data[i] ^= 1 << (arg % 8)
        elif op == "put" and i < len(data):
            data[i] = arg
        elif op == "cut":
            del data[i : i + 1 + arg % 16]
        elif op == "truncate":
            del data[i:]
    control = client.snapshot(episodes["control"])["data"]
    ep = f"fuzz-{client.frontend}"
    try:
        client.restore(ep, bytes(data))
    except call_error as err:
        assert err.code == "invalid_argument" and err.status in INVALID, (err.code, err.message)
    else:
        assert client.snapshot(ep)["data"] == episodes["snapshot"]  # accepted only if it is the original
    assert client.snapshot(episodes["control"])["data"] == control


# ---------------------------------------------------------------------------------------------
# A server with a snapshot key


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_a_keyed_server_accepts_only_its_own_snapshots(server, keyed_server, connect, call_error, frontend):
    keyed_server, _, _ = keyed_server
    plain, keyed = connect(server, frontend), connect(keyed_server, frontend)
    ep = f"keyed-{frontend}"
    for c in (plain, keyed):
        c.reset(ep)
    own = keyed.snapshot(ep)["data"]
    assert _split(own)[0]["__metadata__"]["integrity"].startswith("blake3-keyed:")
    assert keyed.restore(f"{ep}-copy", own)["next_step"] == 0
    message = _refused(keyed, call_error, ep, plain.snapshot(ep)["data"])
    keyed_tag = "a keyed tag (blake3-keyed, or hmac-sha256 before it) made with this server's snapshot key"
    assert f"integrity: expected {keyed_tag}" in message
    message = _refused(plain, call_error, ep, own)
    assert "got a keyed blake3-keyed tag" in message
    header, body = _split(own)
    header["__metadata__"]["next_step"] = "5"
    header["__metadata__"]["integrity"] = "blake3-keyed:" + "0" * 64
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    _refused(keyed, call_error, ep, len(text).to_bytes(8, "little") + text + body)
    assert keyed.snapshot(ep)["next_step"] == 0
    assert KEY.decode() not in keyed_server.output
    for c, names in ((plain, [ep]), (keyed, [ep, f"{ep}-copy"])):
        for name in names:
            c.end(name)
    plain.close()
    keyed.close()


# ---------------------------------------------------------------------------------------------
# Disk-tier failures (the keyed server's spill tier)


def _tiers(http, metric_value) -> dict[str, float]:
    text = http.http.get("/metrics").text
    return {
        t: metric_value(text, f't2mem_sessions_episodes{{tier="{t}"}}') for t in ("device", "host", "disk")
    }


def _no_paths(message: str, root) -> None:
    assert "/" not in message and str(root) not in message and "t2mem-spill" not in message, message


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_spill_failures_are_typed_logged_once_and_move_nothing(
    keyed_server, connect, call_error, make_obs, metric_value, frontend
):
    server, root, spill = keyed_server
    client, http = connect(server, frontend), connect(server, "http")
    names = [f"spill-{frontend}-{i}" for i in range(3)]
    for i, ep in enumerate(names):
        client.reset(ep)
        client.act(ep, 0, make_obs(i), write=True, noise_seed=i)
    states = {}
    for ep in reversed(names):  # snapshot brings each to the device: afterwards the oldest is on disk
        states[ep] = client.snapshot(ep)["data"]
    assert _tiers(http, metric_value) == {"device": 1.0, "host": 1.0, "disk": 1.0}
    on_disk = names[2]

    # 1. The spill directory turns into a plain file: the next spill cannot be written.
    spill.rename(spill.with_name("moved-away"))
    spill.write_bytes(b"")
    for _ in range(2):
        with pytest.raises(call_error) as err:
            client.reset(f"spill-{frontend}-new")  # needs a slot: device -> host -> disk
        e = err.value
        assert e.code == "unavailable" and e.status in (grpc.StatusCode.UNAVAILABLE, 503), e.message
        assert e.message == "disk tier: spill write failed (Not a directory)", e.message
        _no_paths(e.message, root)
    assert _tiers(http, metric_value) == {"device": 1.0, "host": 1.0, "disk": 1.0}
    spill.unlink()
    spill.with_name("moved-away").rename(spill)

    # 2. The file system is full: a typed budget refusal, nothing moves.
    for i in range(64):  # every name a new spill file may take
        if not (spill / f"{i:08d}.state").exists():
            (spill / f"{i:08d}.state").symlink_to("/dev/full")
    with pytest.raises(call_error) as err:
        client.reset(f"spill-{frontend}-new")
    e = err.value
    assert e.code == "session_budget_exhausted", (e.code, e.message)
    assert "disk tier: no space left on the spill file system" in e.message
    _no_paths(e.message, root)
    for link in spill.iterdir():
        if link.is_symlink():
            link.unlink()

    # 3. A spill file removed under the server: its episode answers a typed error and stays put.
    for spilled in spill.glob("*.state"):  # the disk episode's file (and any spare)
        spilled.unlink()
    for _ in range(2):
        with pytest.raises(call_error) as err:
            client.act(on_disk, 1, make_obs(9))
        e = err.value
        assert (
            e.code == "unavailable"
            and e.message == "disk tier: spill read failed (No such file or directory)"
        )
        _no_paths(e.message, root)
    assert _tiers(http, metric_value) == {"device": 1.0, "host": 1.0, "disk": 1.0}
    for ep in names[:2]:  # the others are intact
        assert client.snapshot(ep)["data"] == states[ep]
    assert client.reset(on_disk)["next_step"] == 0  # a reset needs no old state
    assert client.act(on_disk, 0, make_obs(3))["step"] == 0

    out = server.output
    for operation, cause in (("write", "ENOTDIR"), ("write", "ENOSPC"), ("read", "ENOENT")):
        lines = [
            line for line in out.splitlines() if f"spill {operation} failed under" in line and cause in line
        ]
        assert len(lines) == 1, (operation, cause, out[-3000:])  # once per cause for the server's life
    for ep in names + [f"spill-{frontend}-new"]:
        try:
            client.end(ep)
        except call_error:
            pass
    client.close()
    http.close()
