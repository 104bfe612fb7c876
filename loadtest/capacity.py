"""A fleet's capacity at the reference state size: robots per replica and per store, and the bytes
per second into the store against the robot count, from measured costs.

    python -m t2mem_loadtest.capacity [--bench out/bench_fleet_reference.json] [--act-ms 80]
        [--store redis|valkey] [--json PATH]

Inputs, each measured (none assumed but the robot's loop):

* the robot's loop: ``--control-hz`` actions per second (50), ``--chunk`` actions per Act (32)
  and ``--writes-per-chunk`` memory writes per chunk (2: the Act's and one midpoint Observe), so a
  robot commits ``control_hz / chunk * writes_per_chunk`` steps per second (about 3.1);
* from ``bench_fleet --state reference --json`` (one run on the same machine): the state size, the
  store bytes per committed step (records + the periodic snapshots), the replica's Acts/s;
* the store's ingest rate, measured here on the embedded server: ``RPUSH`` of one write record's
  bytes (K and V of a step, 2.25 MiB at the reference size) and ``SET`` of one full snapshot,
  medians over ``--repeats`` (MiB/s, one client, loopback).

Outputs: steps/s one replica serves (from ``--act-ms`` when given, e.g. a GPU's Act time, else the
benchmark's Acts/s per replica), so robots per replica; robots one store takes before its ingest
rate is reached, with the write log and with a full snapshot per step; the store's bytes/s for a
list of robot counts. Beyond a store's rate the replicas' backlog grows to its bound
(``--store-backlog-mb``) and calls are refused ``overloaded`` (never a lost step): the fleet then
needs a faster store or fewer stored steps per robot (fewer writes per chunk, ``--store-every``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import redis

from t2mem_server.shared_store import SERVERS, start_embedded

MIB = 1 << 20
ROBOTS = (1, 10, 100, 1000)


@dataclass(frozen=True)
class RobotLoop:
    """What one robot asks of the fleet: committed steps per second."""

    control_hz: float = 50.0
    chunk: int = 32
    writes_per_chunk: int = 2

    def __post_init__(self) -> None:
        if not (self.control_hz > 0 and self.chunk >= 1 and self.writes_per_chunk >= 1):
            raise ValueError(
                f"robot loop: expected control_hz > 0, chunk >= 1, writes_per_chunk >= 1, got "
                f"{self.control_hz}, {self.chunk}, {self.writes_per_chunk}"
            )

    @property
    def steps_per_s(self) -> float:
        return self.control_hz / self.chunk * self.writes_per_chunk


def robots_per_replica(replica_steps_per_s: float, loop: RobotLoop) -> float:
    """Robots one replica serves: its committed steps/s over one robot's."""
    return replica_steps_per_s / loop.steps_per_s


def store_bytes_per_s(robots: int, bytes_per_step: float, loop: RobotLoop) -> float:
    """Bytes/s into the store from ``robots`` robots."""
    return robots * loop.steps_per_s * bytes_per_step


def robots_per_store(ingest_bytes_per_s: float, bytes_per_step: float, loop: RobotLoop) -> float:
    """Robots before the store's ingest rate is reached."""
    return ingest_bytes_per_s / (bytes_per_step * loop.steps_per_s)


def measure_ingest(kind: str, record_bytes: int, state_bytes: int, repeats: int) -> dict[str, float]:
    """The embedded ``kind`` store's ingest (bytes/s, medians of ``repeats``): RPUSH of a record's
    bytes (the write log), SET of a full snapshot."""
    folder = tempfile.mkdtemp(prefix="t2mem-capacity-")
    server, url = start_embedded(str(Path(folder) / "store.db"), kind)
    try:
        client = redis.Redis.from_url(url)
        record, snapshot = b"r" * record_bytes, b"s" * state_bytes
        times: dict[str, list[float]] = {"record": [], "snapshot": []}
        for i in range(repeats):
            started = time.perf_counter()
            client.rpush("capacity:log", record)
            times["record"].append(time.perf_counter() - started)
            started = time.perf_counter()
            client.set("capacity:snapshot", snapshot)
            times["snapshot"].append(time.perf_counter() - started)
            if i % 8 == 7:
                client.delete("capacity:log")
        client.close()
    finally:
        server.shutdown()
    return {
        "record_bytes_per_s": record_bytes / statistics.median(times["record"]),
        "snapshot_bytes_per_s": state_bytes / statistics.median(times["snapshot"]),
    }


def model(
    bench: dict[str, Any], ingest: dict[str, float], loop: RobotLoop, act_ms: float | None
) -> dict[str, Any]:
    """The capacity figures from the benchmark's figures, the store's ingest and the robot loop."""
    state, per_step = float(bench["state_bytes"]), float(bench["store_bytes_per_step"])
    replica_steps = 1e3 / act_ms if act_ms else bench["acts_per_s"] / bench["replicas"]
    return {
        "steps_per_s_per_robot": loop.steps_per_s,
        "replica_steps_per_s": replica_steps,
        "robots_per_replica": robots_per_replica(replica_steps, loop),
        "store_ingest_bytes_per_s": ingest["record_bytes_per_s"],
        "robots_per_store": robots_per_store(ingest["record_bytes_per_s"], per_step, loop),
        "robots_per_store_full_snapshots": robots_per_store(ingest["snapshot_bytes_per_s"], state, loop),
        "bytes_per_s": {
            str(n): {
                "write_log": store_bytes_per_s(n, per_step, loop),
                "full_snapshots": store_bytes_per_s(n, state, loop),
            }
            for n in ROBOTS
        },
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bench", type=Path, default=Path("out/bench_fleet_reference.json"))
    p.add_argument("--store", choices=SERVERS, default="redis")
    p.add_argument("--control-hz", type=float, default=50.0)
    p.add_argument("--chunk", type=int, default=32)
    p.add_argument("--writes-per-chunk", type=int, default=2)
    p.add_argument(
        "--act-ms", type=float, default=None, help="a replica's Act time (default: the benchmark's)"
    )
    p.add_argument("--repeats", type=int, default=16)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if not args.bench.is_file():
        p.error(
            f"--bench: expected the JSON of `bench_fleet --state reference --json`, got no file {args.bench}"
        )
    bench = json.loads(args.bench.read_text())
    loop = RobotLoop(args.control_hz, args.chunk, args.writes_per_chunk)
    record = int(bench["steady_store_bytes_per_step"] - bench["state_bytes"] / bench["snapshot_every"])
    ingest = measure_ingest(args.store, record, int(bench["state_bytes"]), args.repeats)
    out = model(bench, ingest, loop, args.act_ms)
    out.update(store=args.store, cpu=bench.get("cpu"), bench=str(args.bench))
    print(
        f"CPU: {bench.get('cpu')}; state {bench['state_bytes'] / MIB:.2f} MiB, "
        f"{bench['store_bytes_per_step'] / MIB:.2f} MiB to the store per step (measured)"
        f"\nrobot: {loop.control_hz:g} Hz, {loop.chunk} actions/Act, {loop.writes_per_chunk} writes/chunk "
        f"= {loop.steps_per_s:.2f} steps/s"
        f"\nreplica: {out['replica_steps_per_s']:.2f} steps/s "
        f"({'--act-ms' if args.act_ms else 'benchmark'}) -> {out['robots_per_replica']:.1f} robots"
        f"\nstore ({args.store}, embedded, loopback): ingest {ingest['record_bytes_per_s'] / MIB:.0f} MiB/s "
        f"(records), {ingest['snapshot_bytes_per_s'] / MIB:.0f} MiB/s (snapshots) -> "
        f"{out['robots_per_store']:.0f} robots with the write log, "
        f"{out['robots_per_store_full_snapshots']:.0f} with a full snapshot per step"
    )
    print(f"{'robots':>7} {'write log MB/s':>15} {'full snapshots MB/s':>20}")
    for n, row in out["bytes_per_s"].items():
        print(f"{n:>7} {row['write_log'] / 1e6:15.1f} {row['full_snapshots'] / 1e6:20.1f}")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
