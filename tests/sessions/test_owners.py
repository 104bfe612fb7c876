"""Owners of episodes in the store: an episode belongs to the principal that created it; every other
principal gets ``NotFound``, word for word the answer for an unknown ID, whether the episode is
live or expired, and nothing changes; an admin (and the server itself, principal None) uses every
episode. Snapshots carry the owner (``principal`` metadata, covered by the integrity tag); a
Restore that creates an episode makes it the caller's, an admin's or the server's keeps the
snapshot's owner."""

from __future__ import annotations

import json

import pytest

from t2mem_sessions import Expired, InvalidSnapshot, NotFound, decode_snapshot, encode_snapshot
from t2mem_sessions.owners import Principal, creator

ALICE = Principal("token:aaaaaaaa")
BOB = Principal("token:bbbbbbbb")
ADMIN = Principal("token:cccccccc", admin=True)


def _not_found_message(store, episode_id: str) -> str:
    with pytest.raises(NotFound) as err:
        with store.use(episode_id, BOB):
            pass
    return err.value.message


def _meta(data: bytes) -> dict[str, str]:
    n = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + n])["__metadata__"]


def test_another_principals_episode_is_not_found_exactly_like_an_unknown_one(
    make_store, fill, read_state, states_equal
):
    store = make_store(device=3)
    fill(store, "ep", 2.0)
    with store.use("ep") as session:
        session.owner = ALICE.name  # as a Reset by ALICE leaves it (tested below)
    before = read_state(store, "ep")
    unknown = _not_found_message(store, "nobody-has-this")
    refusals = [
        lambda: store.use("ep", BOB).__enter__(),
        lambda: store.reset("ep", principal=BOB),
        lambda: store.reset("ep", keep_step=True, principal=BOB),
        lambda: store.end("ep", BOB),
        lambda: store.export_snapshot("ep", BOB),
        lambda: store.import_snapshot("ep", store.export_snapshot("ep"), principal=BOB),
    ]
    for refuse in refusals:
        with pytest.raises(NotFound) as err:
            refuse()
        assert err.value.message == unknown.replace("nobody-has-this", "ep")
    assert states_equal(read_state(store, "ep"), before)
    with store.use("ep", ALICE) as session:
        assert (session.next_step, session.owner) == (1, ALICE.name)  # nothing changed
    with store.use("ep", ADMIN) as session:  # an admin may use it
        assert session.owner == ALICE.name


def test_the_creator_owns_the_episode_and_the_server_itself_uses_every_one(make_store):
    store = make_store(device=3)
    store.reset("a", principal=ALICE)
    store.reset("mine", principal=ADMIN)
    store.reset("anyones")  # the server itself: no owner
    with store.use("a", ALICE) as session:
        assert session.owner == ALICE.name
    with store.use("a") as session:  # the server itself
        assert session.owner == ALICE.name
    with store.use("mine", ADMIN) as session:
        assert session.owner == ADMIN.name  # an admin's own episode is the admin's
    with pytest.raises(NotFound):
        store.reset("mine", principal=ALICE)
    for who in (ALICE, BOB, ADMIN):
        with store.use("anyones", who) as session:
            assert session.owner is None
    store.end("a", ALICE)
    store.reset("a", principal=BOB)  # ended: the ID is free again
    with store.use("a", BOB) as session:
        assert session.owner == BOB.name


def test_an_expired_episode_is_expired_to_its_owner_only(make_store):
    now = [0.0]
    store = make_store(device=2, ttl=10.0, clock=lambda: now[0])
    store.reset("ep", principal=ALICE)
    now[0] = 100.0
    store.expire_idle()
    for who in (ALICE, ADMIN, None):
        with pytest.raises(Expired):
            store.use("ep", who).__enter__()
    with pytest.raises(NotFound) as err:
        store.use("ep", BOB).__enter__()
    assert err.value.message == _not_found_message(store, "never").replace("never", "ep")
    with pytest.raises(NotFound):
        store.end("ep", BOB)
    with pytest.raises(Expired):  # the marker is still there for its owner
        store.use("ep", ALICE).__enter__()


def test_snapshots_carry_the_owner_and_a_restore_picks_the_owner(make_store):
    store = make_store(device=5)
    store.reset("a", principal=ALICE)
    data = store.export_snapshot("a", ALICE)
    assert _meta(data)["principal"] == ALICE.name
    store.reset("anyones")
    assert "principal" not in _meta(store.export_snapshot("anyones"))
    store.import_snapshot("by-bob", data, principal=BOB)  # Bob's copy is Bob's
    store.import_snapshot("by-admin", data, principal=ADMIN)  # an admin's migration keeps the owner
    store.import_snapshot("by-server", data)  # a fleet's restore-on-miss keeps the owner
    owners = {}
    for ep in ("by-bob", "by-admin", "by-server"):
        with store.use(ep) as session:
            owners[ep] = session.owner
    assert owners == {"by-bob": BOB.name, "by-admin": ALICE.name, "by-server": ALICE.name}
    store.import_snapshot("a", store.export_snapshot("by-bob"), principal=ALICE)  # into her own
    with store.use("a") as session:
        assert session.owner == ALICE.name  # an existing episode keeps its owner


def test_the_creator_rule():
    assert creator(ALICE) == creator(ALICE, BOB.name) == ALICE.name
    assert creator(ADMIN) == ADMIN.name and creator(ADMIN, BOB.name) == BOB.name
    assert creator(None) is None and creator(None, BOB.name) == BOB.name


def test_a_principal_name_is_checked_everywhere(spec, init):
    with pytest.raises(ValueError, match=r"^name: expected 1 to 64 of \[A-Za-z0-9:._-\], got 'a b'$"):
        Principal("a b")
    with pytest.raises(Exception, match=r"principal: expected None or 1 to 64"):
        encode_snapshot(spec, init, 0, None, True, principal="x\ny")
    data = encode_snapshot(spec, init, 0, None, True, principal=ALICE.name)
    assert decode_snapshot(spec, data).principal == ALICE.name
    assert decode_snapshot(spec, encode_snapshot(spec, init, 0, None, True)).principal is None


def test_the_owner_in_a_keyed_snapshot_cannot_be_changed(spec, init):
    key = b"0123456789abcdef-owner-key"
    data = encode_snapshot(spec, init, 0, None, True, key=key, principal=ALICE.name)
    forged = data.replace(ALICE.name.encode(), BOB.name.encode())  # same length: the layout holds
    assert forged != data and len(forged) == len(data)
    assert decode_snapshot(spec, data, key=key).principal == ALICE.name
    with pytest.raises(InvalidSnapshot, match=r"^data: snapshot refused: integrity"):
        decode_snapshot(spec, forged, key=key)


def test_a_forged_principal_of_the_wrong_form_is_refused(spec, init):
    data = encode_snapshot(spec, init, 0, None, True, principal="token:aaaaaaaa")
    forged = data.replace(b"token:aaaaaaaa", b"token:aaaa\\naa")  # still valid JSON, same length
    with pytest.raises(InvalidSnapshot, match=r"principal: expected 1 to 64 of \[A-Za-z0-9:._-\]"):
        decode_snapshot(spec, _resigned(forged))


def _resigned(data: bytes) -> bytes:
    """The snapshot with its unkeyed digest recomputed (only validation stands in the way)."""
    from t2mem_sessions.snapshot import _integrity

    n = int.from_bytes(data[:8], "little")
    header, body = json.loads(data[8 : 8 + n]), data[8 + n :]
    header["__metadata__"]["integrity"] = _integrity(header, memoryview(body), None)
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + body
