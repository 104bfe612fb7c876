"""Numbers: no accepted input gives non-finite actions or a state outside the documented range.

Against a real ``t2mem-serve`` on both front-ends (and its openpi port): a state past ±1e9 (robot
units) and a restored state past ±1e4 are refused at validation, naming the field, the range and
the first bad value, and change nothing; a state at its bound gives finite actions and a snapshot
that restores. Outputs are checked: a write whose result would leave the state range (an
episode restored near its bound) fails with ``out_of_range`` and the episode stays bit-identical,
step not advanced, whether the write was an Observe's or an Act's (whose reply was already sent:
the episode's next step call is answered with the failure); a checkpoint whose actions overflow
(a poisoned ``action_out.bias``) answers ``out_of_range`` on every front-end and the SDK raises
``OutOfRange``. In process: in a batch, only the row whose write left the range is refused, whether
the batch's states were views of the slot pool (consecutive slots) or staged copies.
"""

from __future__ import annotations

import asyncio
import json
import re

import grpc
import msgpack
import numpy as np
import pytest
import torch
from websockets.sync.client import connect as ws_connect

from t2mem_client import T2MemClient
from t2mem_client.errors import OutOfRange
from t2mem_protos.calls import CALLS, ObserveRequest, ResetRequest, RestoreRequest, SnapshotRequest
from t2mem_protos.messages import TIMING_FIELDS
from t2mem_server.engine import Engine, EngineConfig
from t2mem_server.metrics import ServerMetrics
from t2mem_server.observations import ObservationRules
from t2mem_server.replies import ReplyCache
from t2mem_sessions import SessionStore, StoreConfig
from t2mem_sessions.snapshot import _integrity

STATE_BOUND = 1e9  # |observation.state|, robot units
WEIGHT_BOUND = 1e4  # |fast-state value|
NEAR = 9000.0  # a restored state this close to the bound: its next write leaves the range
INVALID = (grpc.StatusCode.INVALID_ARGUMENT, 422)
OUT_OF_RANGE = (grpc.StatusCode.OUT_OF_RANGE, 422)


@pytest.fixture(scope="module")
def server(serve):
    server = serve("--openpi-port", "0", "--openpi-preset", "native")
    yield server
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
    """The snapshot with its (public, unkeyed) digest recomputed: only validation stands in the way."""
    header = json.loads(json.dumps(header))
    header["__metadata__"]["integrity"] = _integrity(header, memoryview(body), None)
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + body


def _with_value(data: bytes, name: str, index: int, value: float) -> bytes:
    header, body = _split(data)
    at = header[name]["data_offsets"][0] + 4 * index
    return _sign(header, body[:at] + np.float32(value).tobytes() + body[at + 4 :])


def _near_the_bound(data: bytes, seed: int = 0) -> bytes:
    """Every fast-state value set to +-NEAR (random signs): inside the range, one write from leaving it."""
    header, body = _split(data)
    out = bytearray(body)
    rng = np.random.default_rng(seed)
    for name, entry in header.items():
        if name.startswith("layers."):
            start, stop = entry["data_offsets"]
            signs = rng.choice(np.array([-1.0, 1.0], np.float32), (stop - start) // 4)
            out[start:stop] = (signs * np.float32(NEAR)).astype("<f4").tobytes()
    return _sign(header, bytes(out))


def _refused(call_error, codes, call, *args, **kwargs):
    with pytest.raises(call_error) as err:
        call(*args, **kwargs)
    e = err.value
    assert (e.code, e.status) in codes, (e.code, e.status, e.message)
    return e


# ---------------------------------------------------------------------------------------------
# Validation: the state's range, the restored state's range


@pytest.mark.parametrize("value", [3.4e38, -1.5e9, 1e10])
def test_a_huge_state_is_refused_naming_the_range_and_changes_nothing(client, make_obs, call_error, value):
    ep = f"huge-{client.frontend}-{value:g}"
    client.reset(ep)
    obs = make_obs(1)
    obs["state"] = obs["state"].copy()
    obs["state"][2] = value
    for call in (client.act, client.observe):
        e = _refused(call_error, {("invalid_argument", s) for s in INVALID}, call, ep, 0, obs)
        assert e.message == (
            f"observation.state: expected finite values within ±1e+09 (robot units), "
            f"got {np.float32(value)} at index 2"
        ), e.message
    assert client.snapshot(ep)["next_step"] == 0
    assert client.act(ep, 0, make_obs(1), write=True)["step"] == 0  # the step still runs
    client.end(ep)


def test_a_state_at_its_bound_gives_finite_actions_and_a_restorable_snapshot(client, make_obs):
    ep = f"bound-{client.frontend}"
    obs = make_obs(2)
    obs["state"] = np.array([STATE_BOUND, -STATE_BOUND, 0, STATE_BOUND, -STATE_BOUND], np.float32)
    client.reset(ep)
    acted = client.act(ep, 0, obs, write=True, noise_seed=1)
    assert np.isfinite(acted["actions"]).all()
    client.observe(ep, 1, obs)
    copy = f"{ep}-copy"
    client.restore(copy, client.snapshot(ep)["data"])  # the episode's own snapshot restores
    again = client.act(copy, 2, obs, noise_seed=1)
    assert np.isfinite(again["actions"]).all()
    for e in (ep, copy):
        client.end(e)


@pytest.fixture(scope="module")
def donor(client, make_obs):
    ep = f"donor-{client.frontend}"
    client.reset(ep)
    client.act(ep, 0, make_obs(3), write=True, noise_seed=2)
    return ep, client.snapshot(ep)["data"]


@pytest.mark.parametrize(
    ("name", "index", "value"),
    [("layers.0.w1", 7, 1e30), ("layers.1.b2", 0, -2e4), ("layers.2.w2", 3, 10001.0)],
)
def test_restored_values_outside_the_range_are_refused(client, donor, call_error, name, index, value):
    target = f"target-{client.frontend}"
    client.restore(target, donor[1])
    before = client.snapshot(target)["data"]
    forged = _with_value(donor[1], name, index, value)
    for ep in (target, f"fresh-{client.frontend}"):
        e = _refused(call_error, {("invalid_argument", s) for s in INVALID}, client.restore, ep, forged)
        assert e.message == (
            f"data: snapshot refused: {name}: expected finite values within ±10000, got 0 NaN, "
            f"0 infinite and 1 beyond (the first at flat index {index}: {float(np.float32(value)):g})"
        ), e.message
    assert client.snapshot(target)["data"] == before
    with pytest.raises(call_error) as err:
        client.snapshot(f"fresh-{client.frontend}")
    assert err.value.code == "not_found"  # a refused Restore created nothing


def test_restored_values_at_the_bound_are_accepted(client, donor, make_obs):
    ep = f"at-bound-{client.frontend}"
    client.restore(ep, _with_value(_with_value(donor[1], "layers.0.w1", 0, 1e4), "layers.1.b1", 2, -1e4))
    assert np.isfinite(client.act(ep, 1, make_obs(4), noise_seed=3)["actions"]).all()
    client.end(ep)


# ---------------------------------------------------------------------------------------------
# Outputs: a write that would leave the range, non-finite actions


def test_a_write_leaving_the_range_fails_and_the_episode_stays_as_it_was(
    client, donor, make_obs, call_error, snapshot_content
):
    ep = f"near-{client.frontend}"
    client.restore(ep, _near_the_bound(donor[1]))  # accepted: inside the range
    before = snapshot_content(client.snapshot(ep)["data"])
    codes = {("out_of_range", s) for s in OUT_OF_RANGE}

    def unchanged() -> None:
        tensors, meta = snapshot_content(client.snapshot(ep)["data"])
        assert meta["next_step"] == before[1]["next_step"] == "1"
        assert tensors.keys() == before[0].keys()
        assert all(np.array_equal(tensors[k], before[0][k]) for k in tensors)

    e = _refused(call_error, codes, client.observe, ep, 1, make_obs(5))
    assert re.fullmatch(
        r"state: the write of step 1 \(observe\) gave values outside ±10000 \(largest magnitude "
        r"[0-9.e+]+\); it did not land and step 1 is not committed \(the episode's next step is 1\): "
        r"repeat it with writes disabled \(SetWrites\) or reset the episode",
        e.message,
    ), e.message
    unchanged()
    acted = client.act(ep, 1, make_obs(6), write=True, noise_seed=4)  # the reply comes first
    assert np.isfinite(acted["actions"]).all() and acted["wrote"]
    e = _refused(call_error, codes, client.observe, ep, 2, make_obs(7))
    assert e.message.startswith("state: the write of step 1 (act) gave values outside ±10000"), e.message
    assert "repeat it with write: false" in e.message, e.message
    unchanged()
    again = client.act(ep, 1, make_obs(6), write=False, noise_seed=4)  # the step runs again
    assert (again["step"], again["replayed"], again["wrote"]) == (1, False, False)
    np.testing.assert_array_equal(again["actions"], acted["actions"])
    assert client.snapshot(ep)["next_step"] == 2
    client.set_writes(ep, False)
    assert client.observe(ep, 2, make_obs(7))["wrote"] is False
    client.end(ep)


@pytest.fixture(scope="module")
def poisoned(serve, tmp_path_factory):
    """A server of a checkpoint whose actions overflow (finite weights: it loads)."""
    from t2mem.checkpoint import save
    from t2mem.testing import tiny_policy

    policy = tiny_policy(0)
    with torch.no_grad():
        policy.action_out.bias.fill_(3e38)
    ckpt = save(policy, tmp_path_factory.mktemp("poisoned") / "tiny")
    server = serve("--ckpt", str(ckpt), "--openpi-port", "0", "--openpi-preset", "native")
    yield server
    server.terminate()


def _openpi_port(server) -> int:
    match = re.search(r"openpi listening on ws://127\.0\.0\.1:(\d+)", server.output)
    assert match, server.output
    return int(match.group(1))


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_non_finite_actions_fail_the_act_and_change_nothing(
    poisoned, connect, make_obs, call_error, frontend
):
    client = connect(poisoned, frontend)
    ep = f"poisoned-{frontend}"
    client.reset(ep)
    before = client.snapshot(ep)["data"]
    e = _refused(
        call_error, {("out_of_range", s) for s in OUT_OF_RANGE}, client.act, ep, 0, make_obs(8),
        write=True,
    )  # fmt: skip
    assert re.fullmatch(
        r"actions: expected finite values, got \d+ NaN and \d+ infinite of \d+; step 0 was not run "
        r"\(the episode's next step is 0\): its state and this observation give no usable actions",
        e.message,
    ), e.message
    assert client.snapshot(ep)["data"] == before  # not written, step not advanced
    assert client.observe(ep, 0, make_obs(8))["step"] == 0  # an Observe (no actions) still runs
    client.end(ep)


def test_out_of_range_reaches_the_openpi_port_and_the_sdk(poisoned, make_obs):
    port = _openpi_port(poisoned)
    with ws_connect(f"ws://127.0.0.1:{port}") as ws:
        ws.recv()  # metadata
        obs = make_obs(9)
        ws.send(msgpack.packb(_openpi_native(obs), use_bin_type=True))
        text = ws.recv()
    assert isinstance(text, str) and text.startswith("t2mem out_of_range: actions: expected finite values")
    for transport, address in (("grpc", poisoned.grpc_target), ("http", poisoned.http_url)):
        with T2MemClient(address, transport=transport) as policy:
            policy.reset()
            with pytest.raises(OutOfRange) as err:
                policy.infer(make_obs(9), write=False)
            assert err.value.code.label == "out_of_range" and err.value.field == "actions"
            policy.end()


def _openpi_native(obs: dict) -> dict:
    def nd(a: np.ndarray) -> dict:
        return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}

    return {"images": {k: nd(v) for k, v in obs["images"].items()}, "state": nd(obs["state"]),
            "prompt": obs["prompt"]}  # fmt: skip


def test_a_huge_state_is_refused_on_the_openpi_port(server, make_obs):
    obs = make_obs(10)
    obs["state"] = np.full(5, 3.4e38, np.float32)
    with ws_connect(f"ws://127.0.0.1:{_openpi_port(server)}") as ws:
        ws.recv()
        ws.send(msgpack.packb(_openpi_native(obs), use_bin_type=True))
        text = ws.recv()
    assert text.startswith(
        "t2mem invalid_argument: observation.state: expected finite values within ±1e+09 (robot units)"
    ), text


# ---------------------------------------------------------------------------------------------
# In process: one row of a batch leaves the range (pool views and staged copies)


class BatchSizes(ServerMetrics):
    """The server's metrics, also keeping the size of every batch the worker ran."""

    def __init__(self, store) -> None:
        super().__init__(store)
        self.sizes: list[int] = []

    def observe_batch(self, size: int) -> None:
        self.sizes.append(size)
        super().observe_batch(size)


@pytest.fixture
def engine(reference_policy, one_thread):
    replies = ReplyCache.for_model(reference_policy.cfg)
    store = SessionStore(
        Engine.state_spec(reference_policy),
        reference_policy.init_states(),
        StoreConfig(max_sessions=4),
        reply_check=replies.check,
    )
    engine = Engine(
        reference_policy, store, EngineConfig(max_batch=4, max_queue_delay_ms=300), BatchSizes(store),
        replies=replies,
    )  # fmt: skip
    engine.start()
    yield engine
    asyncio.run(engine.drain())
    store.close()


def _timings() -> dict[str, float]:
    return dict.fromkeys(TIMING_FIELDS, 0.0)


async def _submit(engine, call: str, request):
    try:
        return await engine.submit(CALLS[call], request, _timings())
    except Exception as exc:  # the protocol error the front-ends send
        return exc


@pytest.mark.parametrize(("partner", "staged"), [("b", False), ("c", True)])
def test_only_the_row_that_left_the_range_is_refused(
    engine, reference_policy, make_obs, snapshot_state, partner, staged
):
    """Episodes a, b, c in slots 0, 1, 2: a batch of a and b is a view of the pool (its writes land in
    place), one of a and c is staged (copies written back)."""
    rules = ObservationRules.for_policy(reference_policy)
    obs = rules.check(make_obs(11))

    async def scenario():
        for ep in ("a", "b", "c", "solo"):
            await _submit(engine, "Reset", ResetRequest(ep))
        slots = {}
        for ep in ("a", "b", "c"):
            with engine.store.use(ep) as session:
                slots[ep] = session.slot
        assert slots == {"a": 0, "b": 1, "c": 2}  # (a, c): slots 0 and 2, not consecutive: staged
        assert staged == (slots[partner] != slots["a"] + 1)
        data = (await _submit(engine, "Snapshot", SnapshotRequest("a"))).data
        await _submit(engine, "Restore", RestoreRequest("a", _near_the_bound(data)))
        before = (await _submit(engine, "Snapshot", SnapshotRequest("a"))).data
        engine.metrics.sizes.clear()
        results = await asyncio.gather(
            _submit(engine, "Observe", ObserveRequest("a", 0, obs)),
            _submit(engine, "Observe", ObserveRequest(partner, 0, obs)),
        )
        assert engine.metrics.sizes == [2]  # one batch of both
        solo = await _submit(engine, "Observe", ObserveRequest("solo", 0, obs))
        after = {}
        for ep in ("a", partner, "solo"):
            after[ep] = (await _submit(engine, "Snapshot", SnapshotRequest(ep))).data
        return before, results, solo, after

    before, (failed, written), solo, after = asyncio.run(scenario())
    assert getattr(failed, "code", None) is not None and failed.code.label == "out_of_range", failed
    assert after["a"] == before  # bit-identical: state, step, cached reply
    assert written.wrote and solo.wrote, (written, solo)
    mine, theirs = snapshot_state(after[partner]), snapshot_state(after["solo"])
    assert mine.keys() == theirs.keys()
    for name in mine:  # the partner's write landed as if it had run alone
        np.testing.assert_allclose(mine[name], theirs[name], rtol=1e-4, atol=1e-5, err_msg=name)
