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

``--state reference`` serves ``t2mem_loadtest.scale.reference_state_checkpoint`` instead (a small
backbone with the reference memory: 18 layers x 16 heads x 64 -> 256 -> 64, 36.35 MiB of FP32
state per episode) through the fleet alone, and reports per committed step, from the replicas'
metrics over the run: the bytes sent to the store (records, snapshots and reset records, over
the steps stored), the time on the critical path before the episode's next call may run (the
store wait of each step: queued after the reply -> durable, plus the worker's share of staging
the periodic snapshots), the Act's memory write in the same run, and the time from SIGKILL of an
episode's owner to its next successful Act, taken where a restore costs most (a full snapshot
plus ``snapshot_every - 1`` records to replay): the median of ``--failovers`` kills made once
the last step is stored (a step's store takes tens of ms of a robot's cycle between calls), with
its parts (the killed process gone, the survivor's rebuild, the rest), and one kill made at once
after a reply, before its record is stored (the step is repeated). The killed replica is started
again between kills. The load's episodes are placed one per replica (a Reset again until its
lease names a replica no other episode is on), so the figures do not depend on where the ring
hash happened to put them. ``--json PATH`` writes them (keys ``state_bytes``,
``store_bytes_per_step``, ``critical_ms_per_step``, ``write_ms``, ``failover_s``, with the
targets and whether each is met, each failover run, the parts' medians and the lost-step run).

``--digests`` times, at the reference state size, the digests a snapshot's integrity tag could use
beside a plain copy of the same bytes (medians of 7, one thread): sha256 and HMAC-SHA256 (the tags
before), BLAKE3 and keyed BLAKE3 (the tags now).
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import os
import platform
import signal
import statistics
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import blake3
import numpy as np
import redis

from t2mem.config import PolicyConfig
from t2mem.memory import state_nbytes
from t2mem_client import tasks
from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_loadtest.scale import reference_state_checkpoint
from t2mem_server.fleet import Fleet
from t2mem_server.replication import SNAPSHOT_EVERY


def cpu_name() -> str:
    """The CPU's model name with its family and model (``/proc/cpuinfo``), else the platform's
    machine type."""
    fields: dict[str, str] = {}
    try:
        for line in open("/proc/cpuinfo").read().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    if "model name" not in fields:
        return platform.machine()
    return (
        f"{fields['model name']} (family {fields.get('cpu family', '?')}, model {fields.get('model', '?')})"
    )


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


def load(
    address: str, frames: list[dict[str, Any]], acts: int, spread: redis.Redis | None = None
) -> tuple[float, list[float]]:
    """Acts per second over every episode, and each Act's latency (ms), episodes concurrent.
    ``spread`` (the fleet's store): each episode is placed on a replica no other one is on, while
    there are replicas enough (a Reset again until its lease names a new owner)."""
    latencies: list[float] = []
    lock = threading.Lock()
    errors: list[BaseException] = []
    clients = [T2MemClient(address) for _ in frames]
    owners: set[str] = set()
    for client in clients:
        client.reset()
        for _ in range(32 if spread is not None else 0):
            owner = lease_owner(spread, str(client.episode_id))
            if owner not in owners:
                owners.add(owner)
                break
            client.end()
            client.reset()

    def episode(i: int, client: T2MemClient) -> None:
        try:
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

    threads = [threading.Thread(target=episode, args=(i, c)) for i, c in enumerate(clients)]
    started = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - started
    for client in clients:
        client.close()
    if errors:
        raise errors[0]
    return len(latencies) / wall, latencies


def lease_owner(store: redis.Redis, episode_id: str) -> str:
    """The replica holding the episode's lease (the fleet's store, ``t2mem_server.shared_store``)."""
    return store.hget("t2mem:lease:{" + episode_id + "}", "owner").decode()


def wait_stored(store: redis.Redis, episode_id: str, seq: int, timeout_s: float = 30.0) -> None:
    """Until the store holds the episode's record (or a base) ``seq``: the step is durable."""
    lease, log = ("t2mem:" + k + ":{" + episode_id + "}" for k in ("lease", "log"))
    deadline = time.monotonic() + timeout_s
    while int(store.hget(lease, "base_seq") or 0) + store.llen(log) < seq:
        if time.monotonic() > deadline:
            raise RuntimeError(f"episode {episode_id}: record {seq} not stored within {timeout_s:g} s")
        time.sleep(0.002)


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


def metric_series(http_ports: list[int], name: str) -> float:
    """Every series of ``name`` (any labels) summed over the replicas' /metrics."""
    total = 0.0
    for port in http_ports:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
            for line in reply.read().decode().splitlines():
                if line.startswith((name + " ", name + "{")):
                    total += float(line.rsplit(" ", 1)[1])
    return total


def failover(fleet: Fleet, frame: dict[str, Any], steps: int = 3, durable: bool = True) -> dict[str, float]:
    """One failover: an episode's owner is SIGKILLed after ``steps`` writing Acts, once the last
    one is stored (``durable``; else at once after its reply, before its record reaches the store:
    the next call finds the step lost and the SDK repeats it, the fleet's lost-step rule).
    Seconds from the kill to the episode's next successful call (``failover_s``), and of it: until
    the killed process is gone and its sockets closed (``exit_s``), the survivor's rebuild from
    the store (``restore_s``: base + replay, its metric), and the rest (``rest_s``: Envoy's retry,
    the base's read, the Act itself, and a repeated step)."""
    front = f"{fleet.host}:{fleet.grpc_port}"
    store = redis.Redis.from_url(str(fleet.store_url))
    with T2MemClient(front) as client:
        episode = client.reset()
        for k in range(steps):
            client.infer(frame, write=True, noise_seed=k)
        if durable:
            wait_stored(store, episode, steps + 1)  # the Reset's record, then one per step
        owner = lease_owner(store, episode)
        member = next(m for m in fleet.members if m.name == owner)
        process = member.process
        assert process is not None
        survivors = [m.http_port for m in fleet.members if m is not member]
        before = metric_series(survivors, "t2mem_fleet_restore_seconds_sum")
        gone: list[float] = []
        waiter = threading.Thread(target=lambda: (process.wait(), gone.append(time.perf_counter())))
        killed = time.perf_counter()
        os.kill(process.pid, signal.SIGKILL)
        waiter.start()
        client.infer(frame, write=True, noise_seed=steps)
        took = time.perf_counter() - killed
        waiter.join()
        client.end()
    restore = metric_series(survivors, "t2mem_fleet_restore_seconds_sum") - before
    exit_s = gone[0] - killed
    return {"failover_s": took, "exit_s": exit_s, "restore_s": restore, "rest_s": took - exit_s - restore}


def failovers(
    fleet: Fleet, frame: dict[str, Any], steps: int, repeats: int
) -> tuple[list[dict[str, float]], dict[str, float]]:
    """``repeats`` failovers with the last step stored, then one killed before it is (``failover``);
    the killed replica is started again (and Envoy sees it healthy) before each next one."""
    runs = []
    for durable in [True] * repeats + [False]:
        if runs:
            fleet.supervise_once()
            fleet._wait_envoy_healthy()
        runs.append(failover(fleet, frame, steps, durable))
    return runs[:-1], runs[-1]


# The fleet's targets at the reference state size (README "Serving a fleet"): checked here, printed
# beside the figures, never asserted by a timed test.
MAX_STORE_SHARE = 0.1  # store bytes per step / state bytes
MAX_CRITICAL_OVER_WRITE = 0.5  # critical-path write-through per step / the memory write
MAX_FAILOVER_S = 2.0


def reference_figures(
    config: PolicyConfig, sums: dict[str, float], failover_s: float, snapshot_every: int
) -> dict[str, Any]:
    """The per-step figures and the targets from the replicas' summed metrics (``sums``: each
    name in ``REFERENCE_METRICS``) and the measured failover."""
    mem = config.memory
    state = state_nbytes(mem.heads, mem.head_dim, mem.hidden, config.expert.depth)
    steps = max(1.0, sums["t2mem_fleet_stored_steps_total"])
    record = 2 * config.expert.depth * mem.heads * mem.num_tokens * mem.head_dim * 4  # K and V, FP32
    per_step = sums["t2mem_fleet_store_bytes_total"] / steps
    waits = max(1.0, sums["t2mem_fleet_store_wait_seconds_count"])
    critical_ms = 1e3 * (
        sums["t2mem_fleet_store_wait_seconds_sum"] / waits
        + sums["t2mem_fleet_snapshot_export_seconds_sum"] / steps
    )
    writes = max(1.0, sums['t2mem_stage_seconds_count{call="act",stage="write"}'])
    write_ms = 1e3 * sums['t2mem_stage_seconds_sum{call="act",stage="write"}'] / writes
    return {
        "state_bytes": state,
        "stored_steps": int(steps),
        "store_bytes_per_step": per_step,
        "store_share": per_step / state,
        "steady_store_bytes_per_step": record + state / snapshot_every,
        "snapshot_every": snapshot_every,
        "critical_ms_per_step": critical_ms,
        "write_ms": write_ms,
        "critical_over_write": critical_ms / write_ms,
        "failover_s": failover_s,
        "targets": {
            "store_share_max": MAX_STORE_SHARE,
            "critical_over_write_max": MAX_CRITICAL_OVER_WRITE,
            "failover_s_max": MAX_FAILOVER_S,
        },
        "met": {
            "store_share": per_step / state <= MAX_STORE_SHARE,
            "critical_over_write": critical_ms / write_ms <= MAX_CRITICAL_OVER_WRITE,
            "failover_s": failover_s <= MAX_FAILOVER_S,
        },
    }


REFERENCE_METRICS = (
    "t2mem_fleet_store_bytes_total",
    "t2mem_fleet_stored_steps_total",
    "t2mem_fleet_store_wait_seconds_sum",
    "t2mem_fleet_store_wait_seconds_count",
    "t2mem_fleet_snapshot_export_seconds_sum",
    't2mem_stage_seconds_sum{call="act",stage="write"}',
    't2mem_stage_seconds_count{call="act",stage="write"}',
)


def run_reference(args: argparse.Namespace, server_args: list[str]) -> dict[str, Any]:
    """The fleet at the reference state size (module docstring); prints and returns the figures."""
    load_before = os.getloadavg()[0]
    ckpt = reference_state_checkpoint(args.ckpt_root)
    config = PolicyConfig.from_dict(json.loads((ckpt / "config.json").read_text())["config"])
    k = args.snapshot_every
    fleet = Fleet(
        args.replicas, ckpt=ckpt, replica_args=[*server_args, "--snapshot-every", str(k)], out=sys.stderr
    )
    fleet.start()
    try:
        front = f"{fleet.host}:{fleet.grpc_port}"
        frames = frames_for(front, args.episodes)
        rate, lat = load(front, frames, args.acts, spread=redis.Redis.from_url(str(fleet.store_url)))
        ports = [m.http_port for m in fleet.members]
        sums = {name: metric_series(ports, name) for name in REFERENCE_METRICS}
        runs, lost = failovers(fleet, frames[0], 2 * k - 1, args.failovers)  # a snapshot + k - 1 records
    finally:
        fleet.stop()
    median = {name: statistics.median(r[name] for r in runs) for name in runs[0]}
    figures = reference_figures(config, sums, median["failover_s"], k)
    figures.update(failover_runs=runs, failover_median=median, failover_lost_step=lost)
    figures["load_average_before"] = load_before
    figures.update(
        replicas=args.replicas, acts_per_s=rate, act_p50_ms=_pct(lat, 50), act_p99_ms=_pct(lat, 99)
    )
    f, t = figures, figures["targets"]
    mib = 1 << 20

    def verdict(name: str) -> str:
        return "met" if f["met"][name] else "NOT met"

    print(
        f"\nreference state {f['state_bytes'] / mib:.2f} MiB per episode; {args.replicas} replicas + Envoy + "
        f"embedded Redis; {args.episodes} concurrent episodes (one per replica) x {args.acts} writing Acts "
        f"({rate:.2f} Acts/s, p50 {f['act_p50_ms']:.0f} ms, p99 {f['act_p99_ms']:.0f} ms); "
        f"a snapshot every {k} records; load average {load_before:.2f} before"
        f"\n  store bytes/step    {f['store_bytes_per_step'] / mib:6.2f} MiB = {f['store_share']:.3f} x state"
        f" (target <= {t['store_share_max']}: {verdict('store_share')}; {f['stored_steps']} stored steps; "
        f"steady state {f['steady_store_bytes_per_step'] / mib:.2f} MiB)"
        f"\n  critical path/step    {f['critical_ms_per_step']:7.2f} ms = {f['critical_over_write']:.2f} x "
        f"the memory write {f['write_ms']:.2f} ms (target <= {t['critical_over_write_max']}: "
        f"{verdict('critical_over_write')})"
        f"\n  failover              {f['failover_s']:7.2f} s  SIGKILL of the owner -> next successful Act, "
        f"restoring a snapshot + {k - 1} records, median of {len(runs)} (target <= "
        f"{t['failover_s_max']} s: {verdict('failover_s')}; each: "
        + ", ".join(f"{r['failover_s']:.2f}" for r in runs)
        + f"); of it, medians: the killed process gone {median['exit_s']:.2f} s, the rebuild "
        f"{median['restore_s']:.2f} s, the rest {median['rest_s']:.2f} s (Envoy's retry, the base's "
        f"read, the Act)"
        f"\n  killed before its last step was stored (the step repeated): {lost['failover_s']:.2f} s "
        f"(gone {lost['exit_s']:.2f} s, rebuild {lost['restore_s']:.2f} s, rest {lost['rest_s']:.2f} s)"
    )
    return figures


def digest_times(nbytes: int, repeats: int = 7) -> dict[str, float]:
    """Median ms of each pass over ``nbytes`` (a state's bytes): a copy, and each digest."""
    src = np.random.default_rng(0).integers(0, 255, nbytes, dtype=np.uint8)
    dst = np.empty_like(src)
    key = b"k" * 32
    passes = {
        "copy": lambda: np.copyto(dst, src),
        "sha256": lambda: hashlib.sha256(src).digest(),
        "hmac-sha256": lambda: hmac.new(key, src, "sha256").digest(),
        "blake3": lambda: blake3.blake3(src).digest(),
        "blake3-keyed": lambda: blake3.blake3(src, key=key).digest(),
    }
    out = {}
    for name, run in passes.items():
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            run()
            times.append((time.perf_counter() - started) * 1e3)
        out[name] = statistics.median(times)
    return out


def print_digests() -> None:
    """``--digests``: the digests at the reference state size beside a copy (module docstring)."""
    nbytes = state_nbytes(16, 64, 256, 18)
    times = digest_times(nbytes)
    print(f"\none pass over {nbytes / (1 << 20):.2f} MiB (the reference state), median of 7, ms:")
    for name, ms in times.items():
        print(f"  {name:13} {ms:7.1f}   x{ms / times['copy']:.1f} the copy")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--state", choices=("bundled", "reference"), default="bundled",
                   help="bundled: the bundled checkpoint, fleet vs direct; reference: the reference "
                   "state size through the fleet (module docstring)")  # fmt: skip
    p.add_argument("--replicas", type=int, default=2)
    p.add_argument("--episodes", type=int, default=None, help="concurrent episodes (4; reference: 2)")
    p.add_argument("--acts", type=int, default=None, help="Acts per episode per run (15; reference: 40)")
    p.add_argument("--repeats", type=int, default=3, help="alternating runs per target (median)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--snapshot-every", type=int, default=SNAPSHOT_EVERY, help="reference: records per snapshot"
    )
    p.add_argument(
        "--ckpt-root", type=Path, default=Path("out/ckpt"), help="where the reference checkpoint is kept"
    )
    p.add_argument("--json", type=Path, default=None, help="write the figures here (reference)")
    p.add_argument(
        "--failovers", type=int, default=3, help="reference: failovers after a stored step (median)"
    )
    p.add_argument("--digests", action="store_true", help="time the integrity digests at the reference size")
    args = p.parse_args(argv)
    if args.digests:
        print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; python {sys.version.split()[0]}")
        print_digests()
        return
    reference = args.state == "reference"
    args.episodes = args.episodes or (2 if reference else 4)
    args.acts = args.acts or (40 if reference else 15)
    server_args = ["--threads", str(args.threads), "--max-batch", "8"]
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; python {sys.version.split()[0]}")
    if reference:
        figures = run_reference(args, server_args)
        if args.json is not None:
            figures.update(
                cpu=cpu_name(),
                command=" ".join(["python -m t2mem_loadtest.bench_fleet", *(argv or sys.argv[1:])]),
            )
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(figures, indent=2) + "\n")
        return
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
