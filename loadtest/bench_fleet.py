"""``make bench-fleet``: a fleet (``t2mem-fleet``'s processes: Redis, N replicas, Envoy) against one
server reached directly, side by side on this machine.

1. Act throughput and client-side p50/p99 latency: ``--episodes`` concurrent episodes, each
   ``--acts`` writing Acts with fixed noise, through Envoy's gRPC front and straight to a plain
   ``t2mem-serve``; alternating runs, medians (the balancer's and the write-through's added cost).
2. The write-through cost per write beside the write: from the replicas' metrics, the mean time
   to export a snapshot and to store it (fenced Redis write), and the mean Act memory write.
3. Failover: an episode's owner is SIGKILLed between two calls; the time from the kill to the
   episode's next successful call (Envoy's retry to another replica plus the restore).

Every replica and the direct server run with the same options (``--threads 1`` by default).
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import statistics
import sys
import threading
import time
import urllib.request
from typing import Any

import numpy as np
import redis

from t2mem_client import tasks
from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_server.fleet import Fleet


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's machine type."""
    try:
        for line in open("/proc/cpuinfo").read().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def frames_for(address: str, episodes: int) -> list[dict[str, Any]]:
    with T2MemClient(address) as client:
        size = client.metadata.cameras[0].height
    env = tasks.make("VideoUnmask", image_size=size)
    out = []
    for i in range(episodes):
        obs, _ = env.reset(seed=100000 + i, difficulty="easy")
        out.append(obs)
    return out


def load(address: str, frames: list[dict[str, Any]], acts: int) -> tuple[float, list[float]]:
    """Acts per second over every episode, and each Act's latency (ms), episodes concurrent."""
    latencies: list[float] = []
    lock = threading.Lock()
    errors: list[BaseException] = []

    def episode(i: int) -> None:
        try:
            with T2MemClient(address) as client:
                client.reset()
                client.infer(frames[i], write=True, noise_seed=i)  # warm-up (the episode's restore, if any)
                mine = []
                for k in range(acts):
                    started = time.perf_counter()
                    client.infer(frames[i], write=True, noise_seed=k)
                    mine.append((time.perf_counter() - started) * 1e3)
                client.end()
            with lock:
                latencies.extend(mine)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=episode, args=(i,)) for i in range(len(frames))]
    started = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - started
    if errors:
        raise errors[0]
    return len(latencies) / wall, latencies


def metric_sums(http_ports: list[int], names: list[str]) -> dict[str, float]:
    """Each ``names`` series summed over the replicas' /metrics (lines that start with it)."""
    out = dict.fromkeys(names, 0.0)
    for port in http_ports:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
            for line in reply.read().decode().splitlines():
                for name in names:
                    if line.startswith(name + " "):
                        out[name] += float(line.rsplit(" ", 1)[1])
    return out


def failover(fleet: Fleet, frame: dict[str, Any]) -> float:
    """Seconds from SIGKILL of an episode's owner to that episode's next successful call."""
    front = f"{fleet.host}:{fleet.grpc_port}"
    store = redis.Redis.from_url(str(fleet.store_url))
    with T2MemClient(front) as client:
        episode = client.reset()
        for k in range(3):
            client.infer(frame, write=True, noise_seed=k)
        owner = store.hget("t2mem:lease:{" + episode + "}", "owner").decode()
        member = next(m for m in fleet.members if m.name == owner)
        assert member.process is not None
        killed = time.perf_counter()
        os.kill(member.process.pid, signal.SIGKILL)
        client.infer(frame, write=True, noise_seed=3)
        took = time.perf_counter() - killed
        client.end()
    return took


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--replicas", type=int, default=2)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--acts", type=int, default=15, help="Acts per episode per run")
    p.add_argument("--repeats", type=int, default=3, help="alternating runs per target (median)")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    server_args = ["--threads", str(args.threads), "--max-batch", "8"]
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; python {sys.version.split()[0]}")
    fleet = Fleet(args.replicas, replica_args=server_args, out=sys.stderr)
    fleet.start()
    try:
        with LocalServer.start(args=server_args) as single:
            frames = frames_for(single.grpc_address, args.episodes)
            targets = {"direct": single.grpc_address, "fleet": f"{fleet.host}:{fleet.grpc_port}"}
            runs: dict[str, list[tuple[float, float, float]]] = {k: [] for k in targets}
            for _ in range(args.repeats):
                for name, address in targets.items():
                    rate, lat = load(address, frames, args.acts)
                    runs[name].append((rate, _pct(lat, 50), _pct(lat, 99)))
        print(
            f"\nAct through {args.replicas} replicas + Envoy vs one server direct: "
            f"{args.episodes} concurrent episodes x {args.acts} writing Acts, "
            f"median of {args.repeats} alternating runs"
        )
        med = {k: [statistics.median(r[i] for r in v) for i in range(3)] for k, v in runs.items()}
        print(f"{'':8} {'Acts/s':>8} {'p50 ms':>8} {'p99 ms':>8}")
        for name, (rate, p50, p99) in med.items():
            print(f"{name:8} {rate:8.1f} {p50:8.1f} {p99:8.1f}")
        d, f = med["direct"], med["fleet"]
        print(f"fleet/direct: throughput x{f[0] / d[0]:.2f}, p50 x{f[1] / d[1]:.2f}, p99 x{f[2] / d[2]:.2f}")

        names = [
            "t2mem_fleet_snapshot_export_seconds_sum",
            "t2mem_fleet_snapshot_export_seconds_count",
            "t2mem_fleet_store_write_seconds_sum",
            "t2mem_fleet_store_write_seconds_count",
            't2mem_stage_seconds_sum{call="act",stage="write"}',
            't2mem_stage_seconds_count{call="act",stage="write"}',
        ]
        sums = metric_sums([m.http_port for m in fleet.members], names)

        def mean_ms(stem: str) -> float:
            return 1e3 * sums[stem.replace("@", "sum")] / max(1.0, sums[stem.replace("@", "count")])

        export = mean_ms("t2mem_fleet_snapshot_export_seconds_@")
        write = mean_ms("t2mem_fleet_store_write_seconds_@")
        memory = mean_ms('t2mem_stage_seconds_@{call="act",stage="write"}')
        count = int(sums["t2mem_fleet_store_write_seconds_count"])
        print(
            f"\nwrite-through per committed step (means over {count} stores; worker + writer thread, "
            "off the reply):"
            f"\n  snapshot export {export:.2f} ms + fenced Redis write {write:.2f} ms"
            f" beside the Act's memory write {memory:.2f} ms (x{(export + write) / max(memory, 1e-9):.2f})"
        )
        took = failover(fleet, frames[0])
        print(f"\nfailover: SIGKILL of the episode's owner -> its next successful Act: {took * 1e3:.0f} ms")
    finally:
        fleet.stop()


if __name__ == "__main__":
    main()
