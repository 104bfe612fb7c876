"""Owners, against a real ``t2mem-serve`` with a token file of three tokens (Alice, Bob, and an admin)
on gRPC, HTTP and the openpi port: an episode belongs to the token that started it; every call of
another token naming it is answered ``not_found`` word for word as for an ID nobody used, and
changes nothing; the admin token acts on every episode, and its audit lines say so; snapshots
carry the owner's fingerprint; a named openpi episode of a dropped connection is resumed only by
its owner's token.
"""

from __future__ import annotations

import hashlib
import re
import time

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect as ws_connect

ALICE = "alice-token-0123456789abcdef"
BOB = "bob-token-fedcba9876543210xyz"
ADMIN = "admin-token-5555aaaa5555aaaa"
CALLS = ("observe", "act", "snapshot", "set_writes", "end", "restore", "reset")

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")


def _fp(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()[:8]


@pytest.fixture(scope="module")
def server(serve, tmp_path_factory):
    tokens = tmp_path_factory.mktemp("owners") / "tokens"
    tokens.write_text(f"{ALICE}\n{BOB}  # another robot\n{ADMIN} admin  # operators\n")
    server = serve("--token-file", str(tokens), "--openpi-port", "0", "--openpi-preset", "native")
    yield server
    server.terminate()


@pytest.fixture(scope="module")
def clients(server, connect):
    made = {(who, fe): connect(server, fe, token=token) for who, token in
            (("alice", ALICE), ("bob", BOB), ("admin", ADMIN)) for fe in ("grpc", "http")}  # fmt: skip
    yield made
    for c in made.values():
        c.close()


def _call(client, name: str, ep: str, obs, data: bytes):
    return {
        "observe": lambda: client.observe(ep, 1, obs),
        "act": lambda: client.act(ep, 1, obs, write=True),
        "snapshot": lambda: client.snapshot(ep),
        "set_writes": lambda: client.set_writes(ep, False),
        "end": lambda: client.end(ep),
        "restore": lambda: client.restore(ep, data),
        "reset": lambda: client.reset(ep),
    }[name]()


def _error(call_error, call, *args):
    with pytest.raises(call_error) as err:
        call(*args)
    return err.value


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_another_tokens_episode_is_not_found_like_an_unknown_one(
    clients, frontend, make_obs, call_error, snapshot_content
):
    alice, bob = clients["alice", "grpc"], clients["bob", frontend]
    ep = f"alices-{frontend}"
    alice.reset(ep)
    alice.act(ep, 0, make_obs(1), write=True, noise_seed=1)
    before = snapshot_content(alice.snapshot(ep)["data"])
    data = alice.snapshot(ep)["data"]
    for name in CALLS:
        if name == "reset":  # a Reset of an unknown ID creates it: compared with Observe's answer below
            continue
        # (a Restore of an unknown ID creates it: compared with Snapshot's answer)
        probe = "snapshot" if name == "restore" else name
        unknown = _error(call_error, _call, bob, probe, f"never-{name}", make_obs(2), data)
        theirs = _error(call_error, _call, bob, name, ep, make_obs(2), data)
        assert (theirs.code, theirs.status) == (unknown.code, unknown.status), name
        assert theirs.code == "not_found"
        assert theirs.message == unknown.message.replace(f"never-{name}", ep), (name, theirs.message)
    theirs = _error(call_error, bob.reset, ep)
    assert theirs.code == "not_found" and theirs.message == (
        f"episode_id: no episode {ep!r} (expected an ID passed to reset and not yet ended)"
    )
    tensors, meta = snapshot_content(alice.snapshot(ep)["data"])  # nothing changed
    assert meta == before[1] and meta["principal"] == f"token:{_fp(ALICE)}"
    assert all(np.array_equal(tensors[k], before[0][k]) for k in before[0])
    other = clients["alice", "http" if frontend == "grpc" else "grpc"]  # the same token elsewhere
    assert other.observe(ep, 1, make_obs(3))["step"] == 1
    alice.end(ep)


def test_the_admin_token_acts_on_every_episode_and_its_audit_lines_say_so(clients, server, make_obs):
    alice, admin = clients["alice", "http"], clients["admin", "grpc"]
    ep = "audited"
    alice.reset(ep)
    data = admin.snapshot(ep)["data"]
    admin.set_writes(ep, False)
    assert alice.observe(ep, 0, make_obs(4))["wrote"] is False  # the admin's change took effect
    admin.restore(ep, data)  # back to Alice's state (writes enabled, step 0)
    assert alice.act(ep, 0, make_obs(5), write=True)["wrote"] is True
    admin.restore("migrated", data)  # an admin's migration keeps the owner
    with pytest.raises(Exception) as err:
        clients["bob", "grpc"].snapshot("migrated")
    assert "no episode 'migrated'" in str(err.value)
    alice.end("migrated")
    admin.end(ep)

    def audited(out: str) -> list[str]:
        return [line for line in out.splitlines() if "t2mem.audit" in line and '"audited"' in line]

    lines = audited(server.output_when(lambda out: len(audited(out)) >= 3))
    calls = [(re.search(r"call=(\w+)", line)[1], re.search(r"identity=(\S+)", line)[1],
              " admin=true" in line) for line in lines]  # fmt: skip
    assert calls == [
        ("set_writes", f"token:{_fp(ADMIN)}", True),
        ("restore", f"token:{_fp(ADMIN)}", True),
        ("end", f"token:{_fp(ADMIN)}", True),
    ], lines
    assert all(token not in server.output for token in (ALICE, BOB, ADMIN))
    assert f"fingerprints {_fp(ALICE)}, {_fp(BOB)}, {_fp(ADMIN)} admin" in server.output


def test_a_restore_by_another_token_makes_its_own_copy(clients, make_obs, snapshot_content):
    alice, bob = clients["alice", "grpc"], clients["bob", "http"]
    alice.reset("original")
    data = alice.snapshot("original")["data"]
    bob.restore("bobs-copy", data)
    assert snapshot_content(bob.snapshot("bobs-copy")["data"])[1]["principal"] == f"token:{_fp(BOB)}"
    with pytest.raises(Exception, match="no episode 'bobs-copy'"):
        alice.snapshot("bobs-copy")
    bob.end("bobs-copy")
    alice.end("original")


# ---------------------------------------------------------------------------------------------
# The openpi port


def _nd(a: np.ndarray) -> dict:
    return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}


def _frame(obs: dict, **keys) -> bytes:
    body = {"images": {k: _nd(v) for k, v in obs["images"].items()}, "state": _nd(obs["state"]),
            "prompt": obs["prompt"], **keys}  # fmt: skip
    return msgpack.packb(body, use_bin_type=True)


def _openpi(server, token: str):
    port = int(re.search(r"openpi listening on ws://127\.0\.0\.1:(\d+)", server.output)[1])
    return ws_connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": f"Api-Key {token}"})


def _step(reply) -> int:
    assert isinstance(reply, bytes), reply
    return msgpack.unpackb(reply, raw=False)["t2mem/step"]


def _first_answer(server, token: str, frame: bytes) -> bytes | str:
    """The answer to ``frame`` on a new connection of ``token``, once the server has seen the last
    connection that drove the episode close (until then it answers that another connection
    drives it)."""
    deadline = time.monotonic() + 10
    while True:
        with _openpi(server, token) as ws:
            ws.recv()
            ws.send(frame)
            answer = ws.recv()
        if not (isinstance(answer, str) and "an episode no other connection is driving" in answer):
            return answer
        assert time.monotonic() < deadline, answer
        time.sleep(0.05)


def test_a_dropped_openpi_episode_is_resumed_by_its_owner_only(server, clients, make_obs, snapshot_content):
    with _openpi(server, ALICE) as ws:
        ws.recv()
        ws.send(_frame(make_obs(6), episode_id="named-openpi"))
        assert _step(ws.recv()) == 0
        ws.send(_frame(make_obs(7)))
        assert _step(ws.recv()) == 1
    alice = clients["alice", "grpc"]
    before = alice.snapshot("named-openpi")["data"]
    text = _first_answer(server, BOB, _frame(make_obs(8), episode_id="named-openpi"))
    assert text == (
        "t2mem not_found: episode_id: no episode 'named-openpi' (expected an ID passed to reset and not "
        "yet ended)"
    ), text
    assert alice.snapshot("named-openpi")["data"] == before  # unchanged (memory, step)
    assert _step(_first_answer(server, ALICE, _frame(make_obs(9), episode_id="named-openpi"))) == 2
    meta = snapshot_content(alice.snapshot("named-openpi")["data"])[1]
    assert meta["next_step"] == "3" and meta["principal"] == f"token:{_fp(ALICE)}"
    alice.end("named-openpi")
