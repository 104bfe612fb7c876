"""``t2mem-replay`` in process (``t2mem_server.replay.main``): episodes served by an engine of the
test checkpoint and recorded by the recorder's hook as the call runner drives it, then replayed.
The same checkpoint repeats every action; an action served otherwise is named where it diverges;
episodes with calls missing or a Restore are reported, not compared; a recording of another model
is refused with exit status 2 naming the field. (The server process: ``test_recording_server.py``.)
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from prometheus_client import CollectorRegistry

from t2mem.checkpoint import save
from t2mem.testing import tiny_policy
from t2mem_protos.calls import CALLS, ActRequest, ObserveRequest, ResetRequest, SetWritesRequest
from t2mem_protos.messages import TIMING_FIELDS
from t2mem_server.calls import CallContext
from t2mem_server.recorded import RecordSpec, read_episodes
from t2mem_server.recording import RecordConfig, Recorder, checkpoint_digest
from t2mem_server.replay import Replayer, main, unreplayable

CTX = CallContext("grpc", "ipv4:127.0.0.1:5000", None)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "tiny"
    save(tiny_policy(0), out)
    return out


def _obs(rng: np.random.Generator) -> dict[str, Any]:
    images = {c: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for c in ("front", "wrist")}
    return {"images": images, "state": rng.normal(size=5).astype(np.float32), "prompt": "pick the cube"}


def serve_and_record(
    ckpt: Path, root: Path, episodes: int = 2, *, served_otherwise: tuple[int, int] | None = None
) -> None:
    """``episodes`` episodes (Reset, Observe, Act, SetWrites, Act without a seed, Observe, Act
    without a write, End) served by an engine of ``ckpt`` and recorded; ``served_otherwise``
    ((episode, act)): that Act's recorded actions are the served ones + 0.5 in one cell."""
    from t2mem.checkpoint import load

    policy = load(ckpt, device=torch.device("cpu"))
    policy.plan_writes("off", max_batch=1)
    spec = RecordSpec(tuple(policy.cfg.cameras), (), policy.cfg.proprio_dim, policy.cfg.action_dim, 64)
    serving = {"threads": torch.get_num_threads(), "write_plan": policy.write_plan.as_dict()}
    source = {
        "t2mem/checkpoint": checkpoint_digest(ckpt),
        "t2mem/model_fingerprint": "-",
        "t2mem/serving": serving,
    }
    rec = Recorder(RecordConfig(root), spec, source, registry=CollectorRegistry())
    server = Replayer(policy)  # an engine, a session store, the observation rules
    rec.start()

    async def call(name: str, request: Any, otherwise: bool = False) -> Any:
        request = rec.admit(CALLS[name], request)
        reply = await server.engine.submit(CALLS[name], request, dict.fromkeys(TIMING_FIELDS, 0.0))
        rec.finished(CALLS[name])
        recorded = reply
        if otherwise:
            actions = np.array(reply.actions, np.float32)
            actions[3, 2] += 0.5
            recorded = dataclasses.replace(reply, actions=actions)
        rec.record(CALLS[name], request, recorded, dict(reply.timings), CTX)
        return reply

    async def run() -> None:
        server.engine.start()
        rng = np.random.default_rng(0)
        for e in range(episodes):
            ep = f"ep-{e}"
            otherwise = [served_otherwise == (e, k) for k in range(3)]
            check = server.rules.check
            await call("Reset", ResetRequest(ep, e % 2 == 1, False))
            await call("Observe", ObserveRequest(ep, 0, check(_obs(rng))))
            await call("Act", ActRequest(ep, 1, check(_obs(rng)), True, 7 + e), otherwise[0])
            await call("SetWrites", SetWritesRequest(ep, True))
            await call("Act", ActRequest(ep, 2, check(_obs(rng)), True, None), otherwise[1])
            await call("Observe", ObserveRequest(ep, 3, check(_obs(rng))))
            await call("Act", ActRequest(ep, 4, check(_obs(rng)), False, 2**64 - 1), otherwise[2])
            await call("End", CALLS["End"].request(ep))
        await server.engine.drain()

    asyncio.run(run())
    server.store.close()
    rec.close()


def _replay(ckpt: Path, root: Path, out: Path, *args: str) -> tuple[int, dict[str, Any]]:
    code = main(["--ckpt", str(ckpt), "--data", str(root), "--json", str(out), *args])
    return code, json.loads(out.read_text()) if out.is_file() else {}


def test_the_same_checkpoint_repeats_every_action_bit_for_bit(ckpt, tmp_path):
    serve_and_record(ckpt, tmp_path / "rec")
    code, report = _replay(ckpt, tmp_path / "rec", tmp_path / "r.json")
    assert code == 0
    assert [
        (e["acts"], e["identical"], e["max_abs_diff"], e["wrote_differs"]) for e in report["episodes"]
    ] == [(3, 3, 0.0, [])] * 2
    assert report["checkpoint"] == checkpoint_digest(ckpt)


def test_an_action_served_otherwise_is_named_where_it_diverges(ckpt, tmp_path, capsys):
    serve_and_record(ckpt, tmp_path / "rec", served_otherwise=(1, 1))
    code, report = _replay(ckpt, tmp_path / "rec", tmp_path / "r.json")
    assert code == 1
    same, other = report["episodes"]
    assert (same["identical"], same["first_divergence"]) == (3, None)
    assert other["identical"] == 2 and other["first_divergence"]["step"] == 2
    assert other["first_divergence"]["frame"] == 2  # Observe 0, Act 1, Act 2
    assert other["max_abs_diff"] == pytest.approx(0.5, abs=1e-6)
    assert "from frame 2 (step 2)" in capsys.readouterr().out
    code, report = _replay(ckpt, tmp_path / "rec", tmp_path / "t.json", "--tolerance", "0.6")
    assert code == 0 and report["episodes"][1]["first_divergence"] is None


def test_missing_calls_and_a_restore_are_reported_not_compared(ckpt, tmp_path):
    serve_and_record(ckpt, tmp_path / "rec", episodes=1)
    [ep] = list(read_episodes(tmp_path / "rec"))
    assert unreplayable(ep) is None
    assert "2 of its calls were not recorded" in unreplayable(dataclasses.replace(ep, dropped_calls=2))
    no_reset = dataclasses.replace(ep, interventions=ep.interventions[1:])
    assert "does not start with a Reset" in unreplayable(no_reset)
    restore = {"call": "restore", "at_frame": 2, "snapshot_sha256": "00", "snapshot_bytes": 1}
    restored = dataclasses.replace(ep, interventions=[*ep.interventions, restore])
    from t2mem.checkpoint import load

    report = asyncio.run(_one(Replayer(load(ckpt, device=torch.device("cpu"))), restored))
    assert report.acts == 1 and report.identical == 1  # the Act before the Restore, compared
    assert "a Restore before frame 2 (step 2)" in report.not_replayed


async def _one(replayer: Replayer, ep: Any) -> Any:
    replayer.engine.start()
    try:
        return await replayer.episode(ep)
    finally:
        await replayer.engine.drain()
        replayer.store.close()


def test_a_recording_of_another_model_is_refused_naming_the_field(ckpt, tmp_path, capsys):
    root = tmp_path / "rec"
    serve_and_record(ckpt, root, episodes=1)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = [7]
    (root / "meta/info.json").write_text(json.dumps(info))
    code, report = _replay(ckpt, root, tmp_path / "r.json")
    assert (code, report) == (2, {})
    assert "action_dim 7; the checkpoint's is 5" in capsys.readouterr().err
