"""``t2mem-serve --record`` as a process: episodes over gRPC and HTTP recorded as served, a SIGKILL
that leaves every finished episode readable and drops the open one, ``t2mem-replay`` repeating
every action bit for bit with the same checkpoint and naming where another diverges, a restart
appending to the recording, and the disk bound as the server reports it."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from t2mem.train import lerobot
from t2mem_server.recorded import PARTIAL_DIR, read_episodes

TOKEN = "recording-test-token-0123456789abcdef"
REPLAY = Path(sys.executable).with_name("t2mem-replay")


def _wait_for_episodes(root: Path, n: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        info = root / "meta" / "info.json"
        if info.is_file() and json.loads(info.read_text())["total_episodes"] >= n:
            return
        time.sleep(0.1)
    raise AssertionError(f"{root}: {n} episodes not recorded within {timeout_s} s")


def _play(client, ep: str, make_obs, seed: int) -> dict[int, np.ndarray]:
    """One episode with every kind of call; the actions the client got, by step."""
    got = {}
    client.reset(ep, disable_writes=seed % 2 == 1)
    client.observe(ep, 0, make_obs(seed))  # the demonstration prefix
    got[1] = client.act(ep, 1, make_obs(seed + 1), write=True)["actions"]  # the server draws the seed
    client.set_writes(ep, True)
    client.observe(ep, 2, make_obs(seed + 2))
    got[3] = client.act(ep, 3, make_obs(seed + 3), write=True, noise_seed=2**64 - 1 - seed)["actions"]
    client.reset(ep, keep_step=True)  # the state back to W0, the steps go on
    got[4] = client.act(ep, 4, make_obs(seed + 4), write=False)["actions"]
    client.end(ep)
    return got


def _replay(*args: str) -> subprocess.CompletedProcess:
    assert REPLAY.exists(), f"{REPLAY} missing: install the project (make setup)"
    return subprocess.run([str(REPLAY), *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def other_checkpoint(tmp_path_factory) -> Path:
    from t2mem.checkpoint import save
    from t2mem.testing import tiny_policy

    out = tmp_path_factory.mktemp("other") / "tiny-1"
    save(tiny_policy(1), out)
    return out


def test_served_episodes_survive_a_sigkill_and_replay_bit_for_bit(
    serve, connect, make_obs, checkpoint, other_checkpoint, tmp_path
):
    root = tmp_path / "recorded"
    server = serve("--record", str(root), "--token", TOKEN)
    grpc_client, http_client = connect(server, "grpc", token=TOKEN), connect(server, "http", token=TOKEN)
    sent = {"over-grpc": _play(grpc_client, "over-grpc", make_obs, 10)}
    sent["over-http"] = _play(http_client, "over-http", make_obs, 21)
    _wait_for_episodes(root, 2)
    grpc_client.reset("open")  # begun, never ended: the kill drops it
    grpc_client.act("open", 0, make_obs(99), write=True)
    deadline = time.monotonic() + 30
    while not list((root / PARTIAL_DIR).glob("*.parquet")) and time.monotonic() < deadline:
        time.sleep(0.05)  # its frame on disk, in the open episode's file
    server.proc.kill()
    server.proc.wait(30)

    episodes = list(read_episodes(root))
    assert [e.episode_id for e in episodes] == ["over-grpc", "over-http"]
    for ep in episodes:
        acts = {f.step: f.actions for f in ep.frames if f.act}
        assert acts.keys() == sent[ep.episode_id].keys()
        assert all(acts[s].tobytes() == sent[ep.episode_id][s].tobytes() for s in acts)  # as served
        assert ep.principal == "token:" + hashlib.sha256(TOKEN.encode()).hexdigest()[:8]
        assert [iv["call"] for iv in ep.interventions] == ["reset", "set_writes", "reset", "end"]
    assert [f.writes_enabled for f in episodes[1].frames][:2] == [False, False]  # Reset(disable_writes)
    assert all(TOKEN.encode() not in p.read_bytes() for p in root.rglob("*") if p.is_file())
    lerobot.load(root)  # t2mem-train's reader

    same = _replay("--ckpt", str(checkpoint), "--data", str(root), "--json", str(tmp_path / "same.json"))
    assert same.returncode == 0, same.stdout + same.stderr
    report = json.loads((tmp_path / "same.json").read_text())
    assert [(e["acts"], e["identical"], e["max_abs_diff"]) for e in report["episodes"]] == [(3, 3, 0.0)] * 2
    other = _replay(
        "--ckpt", str(other_checkpoint), "--data", str(root), "--json", str(tmp_path / "other.json")
    )
    assert other.returncode == 1, other.stdout + other.stderr
    diverged = json.loads((tmp_path / "other.json").read_text())["episodes"]
    assert all(e["first_divergence"]["step"] == 1 and e["identical"] == 0 for e in diverged)
    assert "diverge" in other.stdout

    again = serve("--record", str(root))
    assert "1 partial episode(s) of an earlier process dropped" in again.output
    client = connect(again, "grpc")
    client.reset("after-restart")
    client.act("after-restart", 0, make_obs(5))
    client.end("after-restart")
    assert again.terminate() == 0
    assert [(e.index, e.episode_id) for e in read_episodes(root)] == [
        (0, "over-grpc"), (1, "over-http"), (2, "after-restart"),
    ]  # fmt: skip


def test_the_disk_bound_pauses_recording_with_a_metric_and_a_log_line(
    serve, connect, make_obs, metric_value, tmp_path
):
    import httpx

    root = tmp_path / "small"
    server = serve("--record", str(root), "--record-max-gb", f"{250_000 / 2**30:.12f}")
    client = connect(server, "grpc")
    for i in range(8):
        client.reset(f"ep-{i}")
        client.act(f"ep-{i}", 0, make_obs(i))
        client.act(f"ep-{i}", 1, make_obs(i + 1))
        client.end(f"ep-{i}")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        text = httpx.get(f"{server.http_url}/metrics").text
        if metric_value(text, "t2mem_record_paused") == 1:
            break
        time.sleep(0.1)
    assert metric_value(text, "t2mem_record_paused") == 1, text
    assert server.terminate() == 0
    assert "recording paused" in server.output
    written = len(list(read_episodes(root)))
    assert 1 <= written < 8
    assert sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) <= 250_000
