"""Write records replayed (``t2mem_server.write_replay``): a state rebuilt from a base and the
records of its steps is the served state bit for bit, for writes served in batches (B = 3, one row
with writes off) by the fused C kernel and by the torch form, Observe and Act alike; a damaged,
foreign or missing record is refused, naming it. In process, on the tiny config."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from t2mem.kernels import cpu_write
from t2mem.testing import random_observation, tiny_policy
from t2mem_server.engine import Engine
from t2mem_server.write_replay import WriteReplay
from t2mem_sessions import InvalidArgument, InvalidSnapshot, SnapshotMismatch
from t2mem_sessions.writelog import decode_record, encode_reset, encode_step

ROWS = 3
WRITES = [True, False, True]  # row 1 has its writes disabled


@pytest.fixture(scope="module")
def policy():
    torch.set_num_threads(1)
    return tiny_policy(0)


def serve(policy, mode: str, steps: int = 4):
    """``steps`` batched steps of ROWS episodes as the step runner serves them (Observe, then Act,
    alternating; writes in place by the plan's path): the final states and each row's records."""
    policy.plan_writes(mode, max_batch=4)
    spec, replay = Engine.state_spec(policy), WriteReplay(policy)
    states, rng = policy.new_state(ROWS), np.random.default_rng(3)
    mask = torch.tensor(WRITES)
    records: list[list[bytearray]] = [[] for _ in range(ROWS)]
    paths = set()
    for step in range(steps):
        obs = policy.prepare([random_observation(policy.cfg, rng) for _ in range(ROWS)])
        if step % 2 == 0:
            keys, values = policy.observe(obs, states, mask=mask, in_place=True).bindings
        else:
            pending = policy.act(
                obs,
                states,
                noise=torch.zeros(ROWS, policy.cfg.horizon, policy.cfg.action_pad_dim),
                write=mask,
            ).pending
            policy.commit_write(pending, in_place=True)
            keys, values = pending.keys, pending.values
        path = policy.write_path(states, keys)
        paths.add(path)
        for row in range(ROWS):
            wrote = WRITES[row]
            k = [t[row : row + 1] for t in keys] if wrote else None
            v = [t[row : row + 1] for t in values] if wrote else None
            reply = f"reply {row} {step}".encode()
            records[row].append(
                encode_step(spec, replay.writer, step + 1, reply, True, path if wrote else "none", k, v)
            )
    return spec, replay, states, records, paths


@pytest.mark.parametrize("threads", [1, 3], ids=["replay-1-thread", "replay-3-threads"])
@pytest.mark.parametrize("mode", ["on", "off"], ids=["fused", "torch"])
def test_a_replayed_log_is_the_served_state_bit_for_bit(policy, mode, threads):
    """Served with one intra-op thread, replayed with ``threads`` kernel threads (a restore takes
    every usable core): the same bits."""
    if mode == "on" and not cpu_write.available():
        pytest.skip(f"the fused kernel cannot run here: {cpu_write.unavailable_reason()}")
    spec, _, states, records, paths = serve(policy, mode)
    assert paths == {"fused" if mode == "on" else "torch"}
    replay = WriteReplay(policy, threads=threads)
    base = encode_reset(spec, replay.writer, 0, None, True)
    for row in range(ROWS):
        rebuilt = replay.rebuild(
            spec, bytes(base), [bytes(r) for r in records[row]], key=None, check_reply=None
        )
        assert rebuilt.next_step == 4 and rebuilt.reply == f"reply {row} 3".encode()
        for layer, (got, served) in enumerate(zip(rebuilt.states, states)):
            for name, a, b in zip(("w1", "b1", "w2", "b2"), got, served):
                assert torch.equal(a[0], b[row]), f"row {row} layers.{layer}.{name}"
        w0 = policy.init_states()[0].w1[0]
        assert torch.equal(rebuilt.states[0].w1[0], w0) == (not WRITES[row])  # a row that wrote moved


def test_the_replay_cost_is_measured_on_the_path_records_replay_by(policy):
    """The startup figure (``measure_ms``) times the fused kernel where it runs, as replays do,
    not the torch form (its check outside no_grad once said the kernel could not take them)."""
    replay = WriteReplay(policy)
    spec = Engine.state_spec(policy)
    states = replay.fresh()
    keys = [torch.randn(1, spec.heads, policy.cfg.memory.num_tokens, spec.head_dim) for _ in states]
    assert torch.is_grad_enabled()
    assert replay.path_here(states, keys) == ("fused" if cpu_write.available() else "torch")
    assert replay.measure_ms(repeats=1) > 0


def test_across_kernels_a_replay_agrees_to_rounding(policy):
    """Records of fused writes replayed by the torch form (a replica without the kernel): the
    state agrees to FP32 rounding, not necessarily bit for bit (README "Serving a fleet")."""
    if not cpu_write.available():
        pytest.skip(f"the fused kernel cannot run here: {cpu_write.unavailable_reason()}")
    spec, replay, states, records, _ = serve(policy, "on")
    replay.fused_here = False
    base = bytes(encode_reset(spec, replay.writer, 0, None, True))
    rebuilt = replay.rebuild(spec, base, [bytes(r) for r in records[0]], key=None, check_reply=None)
    assert replay.other_kernel == 4  # every write of row 0 replayed by the other path
    for got, served in zip(rebuilt.states, states):
        for a, b in zip(got, served):
            torch.testing.assert_close(a[0], b[0], rtol=1e-5, atol=1e-6)


def test_a_damaged_foreign_or_missing_record_is_refused_by_name(policy):
    spec, replay, _, records, _ = serve(policy, "auto", steps=3)
    base = bytes(encode_reset(spec, replay.writer, 0, None, True))
    log = [bytes(r) for r in records[0]]
    damaged = bytearray(log[1])
    damaged[-20] ^= 0x01
    with pytest.raises(InvalidSnapshot, match=r"log\[1\]\.integrity: expected a digest"):
        replay.rebuild(spec, base, [log[0], bytes(damaged), log[2]], key=None, check_reply=None)
    with pytest.raises(
        InvalidSnapshot, match=r"log\[1\]: expected the record of step 1, got a step record to step 3"
    ):
        replay.rebuild(spec, base, [log[0], log[2]], key=None, check_reply=None)  # one left out
    other = WriteReplay(tiny_policy(1))  # another model's writes (other W0 and rho)
    with pytest.raises(ValueError, match="threads: expected >= 1, got 0"):
        WriteReplay(policy, threads=0)
    with pytest.raises(SnapshotMismatch, match="writer"):
        other.rebuild(spec, base, log, key=None, check_reply=None)
    with pytest.raises(InvalidSnapshot, match="integrity"):
        decode_record(spec, replay.writer, log[0], key=b"a-snapshot-key-of-the-store")  # keyed store
    keyed = bytes(
        encode_step(
            spec, replay.writer, 1, b"r", True, "none", None, None, key=b"a-snapshot-key-of-the-store"
        )
    )
    assert decode_record(spec, replay.writer, keyed, key=b"a-snapshot-key-of-the-store").next_step == 1


def test_a_reset_base_keeps_the_episodes_owner(policy):
    """A replica that rebuilds an owned episode from a reset record (no snapshot stored yet) gives
    it back to its owner, not to anyone; the owner is covered by the integrity tag, and only a
    reset record may carry one."""
    spec, replay, _, records, _ = serve(policy, "auto", steps=2)
    log = [bytes(r) for r in records[0]]
    owned = bytes(encode_reset(spec, replay.writer, 0, None, True, principal="token:0a1b2c3d"))
    rebuilt = replay.rebuild(spec, owned, log, key=None, check_reply=None)
    assert rebuilt.principal == "token:0a1b2c3d" and rebuilt.next_step == 2
    anyones = bytes(encode_reset(spec, replay.writer, 0, None, True))
    assert replay.rebuild(spec, anyones, log, key=None, check_reply=None).principal is None
    retagged = owned.replace(b"token:0a1b2c3d", b"token:ffffffff")  # another owner, same length
    with pytest.raises(InvalidSnapshot, match="integrity"):
        replay.rebuild(spec, retagged, log, key=None, check_reply=None)
    with pytest.raises(InvalidArgument, match="principal"):
        encode_reset(spec, replay.writer, 0, None, True, principal="not a name!")
