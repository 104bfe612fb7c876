"""A 3-replica fleet (``t2mem-fleet``: embedded Redis, Envoy) against one plain ``t2mem-serve``.

Concurrent VideoUnmask episodes run through Envoy's front (gRPC and HTTP) with fixed noise seeds. One test
SIGKILLs the replica that owns the most of them mid-episode, after making one of its episodes'
last answered step look unstored (its last write record taken off the stored log: the window
where the replica died between the reply and the write); the other restarts every replica in turn
under load. Either way no episode errors, and every action and the final snapshot (state, step,
cached reply: deterministic bytes) are bit-identical to the same episodes on the single server;
the new owners rebuilt each episode from its stored base by replaying its write log, so this is
also the replay's comparison, bit for bit. A third test takes Envoy down through its admin port
(loopback only) and the launcher starts it again.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import redis

from t2mem_client import tasks
from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient

REPLICA_ARGS = ["--threads", "1", "--max-batch", "1"]  # batches of one: bit-identical to one server
EPISODES = 4
SEED = 100000
CALL_GAP_S = 0.1  # the rolling restart's episodes pause this long between calls, as a robot's loop
# does: calls stay in flight through every drain, and the steps the reference replays stay few


class FleetProcess:
    """``t2mem-fleet`` as a process, read through its ``--ready-file``."""

    def __init__(self, workdir: Path) -> None:
        self.ready = workdir / "fleet.json"
        command = [sys.executable, "-m", "t2mem_server.fleet", "--replicas", "3", "--grpc-port", "0"]
        command += ["--http-port", "0", "--admin-port", "0", "--ready-file", str(self.ready), "--"]
        self.log = workdir / "fleet.log"
        with open(self.log, "wb") as out:
            self.process = subprocess.Popen(command + REPLICA_ARGS, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 240
        while not self.ready.exists():
            assert self.process.poll() is None, self.log.read_text()
            assert time.monotonic() < deadline, self.log.read_text()
            time.sleep(0.2)

    def info(self) -> dict[str, Any]:
        return json.loads(self.ready.read_text())

    def client(self, episode: int) -> T2MemClient:
        """A client of Envoy's front: gRPC for even episodes, HTTP for odd ones (both listeners)."""
        info = self.info()
        if episode % 2 == 0:
            return T2MemClient(f"{info['grpc']['host']}:{info['grpc']['port']}")
        return T2MemClient(f"http://{info['http']['host']}:{info['http']['port']}", transport="http")

    def envoy_admin(self, path: str) -> str:
        """The text of Envoy's admin ``path`` (``/stats``, ``/clusters``)."""
        admin = self.info()["admin"]
        with urllib.request.urlopen(f"http://{admin['host']}:{admin['port']}{path}", timeout=5) as r:
            return r.read().decode()

    def replica_metric(self, name: str) -> float:
        """``name`` summed over the replicas answering now (their own /metrics; one being
        started again is left out)."""
        total = 0.0
        for member in self.info()["replicas"]:
            try:
                with urllib.request.urlopen(
                    f"http://127.0.0.1:{member['http_port']}/metrics", timeout=5
                ) as r:
                    text = r.read().decode()
            except OSError:
                continue
            total += sum(float(line.split()[1]) for line in text.splitlines() if line.startswith(name + " "))
        return total

    def wait_replaced(self, name: str, old_pid: int, timeout_s: float = 240) -> None:
        """Until the launcher has started ``name`` again and Envoy routes to it: its health checks
        passed on both clusters (what a rolling restart waits for before the next replica)."""
        deadline = time.monotonic() + timeout_s
        while True:
            member = next(m for m in self.info()["replicas"] if m["name"] == name)
            if member["pid"] != old_pid and self._routed(member):
                return
            assert self.process.poll() is None, self.log.read_text()
            assert time.monotonic() < deadline, self.log.read_text()
            time.sleep(0.2)

    def _routed(self, member: dict[str, Any]) -> bool:
        lines = self.envoy_admin("/clusters").splitlines()
        wanted = {
            f"replicas_grpc::127.0.0.1:{member['grpc_port']}::health_flags::healthy",
            f"replicas_http::127.0.0.1:{member['http_port']}::health_flags::healthy",
        }
        return wanted <= set(lines)


@pytest.fixture(scope="module")
def fleet() -> Iterator[FleetProcess]:
    with tempfile.TemporaryDirectory(prefix="t2mem-fleet-test-") as tmp:
        process = FleetProcess(Path(tmp))
        try:
            yield process
        finally:
            process.process.send_signal(signal.SIGTERM)
            code = process.process.wait(120)
            assert code == 0, process.log.read_text()[-3000:]
            assert "fleet: stopped" in process.log.read_text()


@pytest.fixture(scope="module")
def single() -> Iterator[LocalServer]:
    with LocalServer.start(args=REPLICA_ARGS) as server:
        yield server


@pytest.fixture(scope="module")
def frames(single: LocalServer) -> list[list[dict[str, Any]]]:
    """Per episode, its VideoUnmask frames (demonstration prefix, then the first observation)."""
    with T2MemClient(single.grpc_address) as client:
        size = client.metadata.cameras[0].height
    env = tasks.make("VideoUnmask", image_size=size)
    out = []
    for i in range(EPISODES):
        obs, info = env.reset(seed=SEED + i, difficulty="easy")
        out.append([*info["demo"], obs])
    return out


def step(client: T2MemClient, frames: list[dict[str, Any]], episode: int, k: int) -> np.ndarray | None:
    """Call ``k`` of an episode: Observe on even ``k``, Act (writing, fixed noise) on odd."""
    frame = frames[k % len(frames)]
    if k % 2 == 0:
        client.observe(frame)
        return None
    return client.infer(frame, write=True, noise_seed=1000 * episode + k)


def run_reference(
    address: str, frames: list[list[dict[str, Any]]], counts: list[int]
) -> list[dict[str, Any]]:
    """The same episodes, one after another, on one server: actions and final snapshot each."""
    out = []
    for i, n in enumerate(counts):
        with T2MemClient(address) as client:
            client.reset(f"fleet-{i}-{n}")
            actions = [a for k in range(n) if (a := step(client, frames[i], i, k)) is not None]
            out.append({"actions": actions, "snapshot": client.snapshot().data})
            client.end()
    return out


def owners(fleet: FleetProcess, episode_ids: list[str]) -> dict[str, str]:
    store = redis.Redis.from_url(fleet.info()["store"])
    return {ep: store.hget("t2mem:lease:{" + ep + "}", "owner").decode() for ep in episode_ids}


def assert_identical(results: list[dict[str, Any]], reference: list[dict[str, Any]]) -> None:
    for i, (got, want) in enumerate(zip(results, reference, strict=True)):
        assert len(got["actions"]) == len(want["actions"]), f"episode {i}"
        for k, (a, b) in enumerate(zip(got["actions"], want["actions"])):
            assert a.tobytes() == b.tobytes(), f"episode {i}: action chunk {k} differs"
        assert got["snapshot"] == want["snapshot"], f"episode {i}: final state differs"


def test_replica_killed_mid_episode_loses_nothing(fleet: FleetProcess, single: LocalServer, frames) -> None:
    before, after = 4, 8  # calls before the kill (the last one's write made to look unstored), total
    ids = [f"fleet-{i}-{after}" for i in range(EPISODES)]
    results: list[dict[str, Any]] = [{} for _ in range(EPISODES)]
    errors: list[BaseException] = []
    paused, resume = threading.Barrier(EPISODES + 1), threading.Event()

    def episode(i: int) -> None:
        try:
            with fleet.client(i) as client:
                client.reset(ids[i])
                actions = []
                for k in range(after):
                    if k == before:
                        paused.wait(60)
                        resume.wait(60)
                    if (a := step(client, frames[i], i, k)) is not None:
                        actions.append(a)
                results[i] = {"actions": actions, "snapshot": client.snapshot().data}
                client.end()
        except BaseException as exc:  # surfaced below
            errors.append(exc)
            if not paused.broken:
                paused.abort()

    threads = [threading.Thread(target=episode, args=(i,)) for i in range(EPISODES)]
    for t in threads:
        t.start()
    paused.wait(120)
    owned = owners(fleet, ids)
    victim = max(sorted(set(owned.values())), key=lambda name: list(owned.values()).count(name))
    lost = next(ep for ep in ids if owned[ep] == victim)
    member = next(m for m in fleet.info()["replicas"] if m["name"] == victim)
    store = redis.Redis.from_url(fleet.info()["store"])
    log = "t2mem:log:{" + lost + "}"
    deadline = time.monotonic() + 30  # a step's record is committed after its reply, by the record job
    while store.llen(log) < before:
        assert time.monotonic() < deadline, f"{store.llen(log)} of {before} records stored"
        time.sleep(0.01)
    os.kill(member["pid"], signal.SIGKILL)
    assert store.llen(log) == before  # one record per step since the Reset
    assert store.rpop(log)  # call before-1 answered, its record not stored
    resume.set()
    for t in threads:
        t.join(180)
    assert not errors, errors
    assert fleet.replica_metric("t2mem_fleet_restores_total") >= 1
    stats = fleet.envoy_admin("/stats")  # Envoy's own stats stay reachable; both clusters carried calls
    for cluster in ("replicas_grpc", "replicas_http"):
        (line,) = [x for x in stats.splitlines() if x.startswith(f"cluster.{cluster}.upstream_rq_total:")]
        assert int(line.split(":")[1]) > 0
    assert_identical(results, run_reference(single.grpc_address, frames, [after] * EPISODES))
    fleet.wait_replaced(victim, member["pid"])  # the launcher started it again on its ports


def test_rolling_restart_under_load_loses_nothing(fleet: FleetProcess, single: LocalServer, frames) -> None:
    done = threading.Event()
    counts, results = [0] * EPISODES, [{} for _ in range(EPISODES)]
    errors: list[BaseException] = []

    def episode(i: int) -> None:
        try:
            with fleet.client(i) as client:
                n = 0
                client.reset(f"roll-{i}")
                actions = []
                while not done.is_set() or n < 4:
                    if (a := step(client, frames[i], i, n)) is not None:
                        actions.append(a)
                    n += 1
                    time.sleep(CALL_GAP_S)
                counts[i] = n
                results[i] = {"actions": actions, "snapshot": client.snapshot().data}
                client.end()
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=episode, args=(i,)) for i in range(EPISODES)]
    for t in threads:
        t.start()
    for member in fleet.info()["replicas"]:
        os.kill(member["pid"], signal.SIGTERM)  # drain: stores every episode, exits
        fleet.wait_replaced(member["name"], member["pid"])
        assert not errors, errors
    done.set()
    for t in threads:
        t.join(180)
    assert not errors, errors
    assert min(counts) > 4
    assert_identical(results, run_reference(single.grpc_address, frames, counts))


def test_envoy_stopped_through_its_admin_is_started_again(fleet: FleetProcess, frames) -> None:
    """``POST /quitquitquit`` (the admin port, on loopback) stops Envoy; the launcher starts it again
    on the same front ports, and an episode goes on through it."""
    info = fleet.info()
    assert info["admin"]["host"] == "127.0.0.1"
    with fleet.client(0) as client:
        client.reset("envoy-restart")
        step(client, frames[0], 0, 0)
        request = urllib.request.Request(
            f"http://127.0.0.1:{info['admin']['port']}/quitquitquit", method="POST"
        )
        with urllib.request.urlopen(request, timeout=5) as reply:
            assert reply.status == 200
        deadline = time.monotonic() + 120
        while fleet.info()["envoy_pid"] == info["envoy_pid"]:
            assert fleet.process.poll() is None, fleet.log.read_text()
            assert time.monotonic() < deadline, fleet.log.read_text()
            time.sleep(0.2)
        assert fleet.info()["envoy_restarts"] == info["envoy_restarts"] + 1
        assert step(client, frames[0], 0, 1) is not None  # the same client, through the new Envoy
        client.end()
    assert "exited 0; starting again" in fleet.log.read_text()
