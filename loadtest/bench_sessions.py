"""Benchmark of the session store's tier moves at reference size, against plain copies of the same bytes.

    python -m t2mem_loadtest.bench_sessions [--spill-dir DIR] [--repeats N] [--host-budget-gib G]

For one reference state (L=18, H=16, d=64, h=256, FP32 = 36.35 MiB) it prints the median latency
of each move the store makes (device->host, host->device, host->disk, disk->host) beside a plain
copy of the same bytes (``copy_`` between two preallocated flat tensors; a plain write of a new
file / read into a preallocated buffer in the same directory) and their ratio; the end-to-end
restore through ``store.use()`` beside the plain copies of the moves it implies; the cost of
``use()`` itself; snapshot export and import (validated: structure, integrity tag, finiteness)
beside a plain copy plus a sha256 pass over the same bytes; and how many episodes a host budget plus
the spill directory's free space hold.

Each store figure and its plain counterpart are timed alternately in the same loop, so load
from other processes affects both alike. Disk figures include the page cache (no fsync, no cache
drop) for the store and the plain file alike.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from t2mem.memory import init_state
from t2mem_sessions.budget import StoreConfig
from t2mem_sessions.host import HostPool, plan_chunks
from t2mem_sessions.pool import SlotPool
from t2mem_sessions.spec import StateSpec
from t2mem_sessions.spill import SpillDir
from t2mem_sessions.store import SessionStore

REFERENCE = {"layers": 18, "heads": 16, "head_dim": 64, "hidden": 256}
GIB = 1 << 30
MIB = 1 << 20
D2H, H2D, H2F, F2H = "device -> host", "host -> device", "host -> disk", "disk -> host"

MOVE_TARGET = 2.0  # moves and restores within this factor of a plain copy of the same bytes


def main(argv: list[str] | None = None) -> None:
    args = _parse(argv)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    spec = StateSpec(**REFERENCE, device=device, fingerprint="bench")
    spill_root = Path(args.spill_dir)
    spill_root.mkdir(parents=True, exist_ok=True)
    print(
        f"state: L={spec.layers} H={spec.heads} d={spec.head_dim} h={spec.hidden} float32 = "
        f"{spec.nbytes:,} B ({spec.nbytes / MIB:.2f} MiB) per episode"
    )
    print(f"device: {device}{' (the device tier is host memory here)' if device.type == 'cpu' else ''}")
    print(f"spill dir: {spill_root}   repeats: {args.repeats} (medians)   threads: {torch.get_num_threads()}")
    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    print()
    with tempfile.TemporaryDirectory(prefix="t2mem-bench-", dir=spill_root) as scratch:
        plain = PlainCopies(spec, Path(scratch))
        _bench_moves(spec, spill_root, args.repeats, plain)
        print()
        _bench_store(spec, spill_root, args.repeats, plain)
    print()
    _bench_snapshots(spec, args.repeats)
    print()
    _capacity(spec, spill_root, args.host_budget_gib)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.bench_sessions", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--spill-dir", default=tempfile.gettempdir(), help="where spill files go")
    parser.add_argument("--repeats", type=int, default=21, help="timed repetitions per figure")
    parser.add_argument(
        "--host-budget-gib", type=float, default=16.0, help="host budget for the capacity figure"
    )
    return parser.parse_args(argv)


class PlainCopies:
    """The baseline: the same bytes as one flat tensor / one file, copied without the store."""

    def __init__(self, spec: StateSpec, directory: Path) -> None:
        pinned = spec.device.type == "cuda"
        self.device_flat = torch.randn(spec.numel, device=spec.device)  # [numel]
        self.host_flat = torch.empty(spec.numel, pin_memory=pinned)  # [numel]
        self.host_flat.copy_(self.device_flat)
        self._bytes = memoryview(self.host_flat.view(torch.uint8).numpy())
        self._device = spec.device
        self._directory = directory
        self._names = itertools.count()
        self._written: list[Path] = []
        self._read_file = self._write_new()

    def device_to_host(self) -> None:
        self.host_flat.copy_(self.device_flat)
        _sync(self._device)

    def memcpy(self) -> None:
        """The same bytes host to host with one thread (NumPy), as the store copies on a CPU."""
        np.copyto(self.host_flat.numpy(), self.device_flat.numpy())

    def host_to_device(self) -> None:
        self.device_flat.copy_(self.host_flat)
        _sync(self._device)

    def write(self) -> None:
        """Write the bytes to a new file (``cleanup`` deletes it, untimed)."""
        self._written.append(self._write_new())

    def read(self) -> None:
        with open(self._read_file, "rb", buffering=0) as f:
            f.readinto(self._bytes)

    def cleanup(self) -> None:
        while self._written:
            os.unlink(self._written.pop())

    def _write_new(self) -> Path:
        path = self._directory / f"plain-{next(self._names)}"
        with open(path, "wb", buffering=0) as f:
            f.write(self._bytes)
        return path


# ---------------------------------------------------------------------------------------------
# Moves: the store's primitives vs plain copies of the same bytes


def _bench_moves(spec: StateSpec, spill_root: Path, repeats: int, plain: PlainCopies) -> None:
    """Median ms of each move primitive the store uses, beside the plain copy of the same bytes."""
    pool = SlotPool(spec, slots=1)
    pool.slot_blocks(0).w1.normal_()
    buffer = HostPool(spec, [1], pinned=spec.device.type == "cuda").acquire()
    spill = SpillDir(spill_root, capacity=1, episode_bytes=spec.nbytes)
    try:
        cold_ms = _time_ms(lambda: pool.copy_to_host(0, buffer.blocks))
        spilled: list[Path] = []

        def spill_write() -> None:
            spilled.append(spill.write(buffer))

        def spill_release() -> None:  # the store releases a file when its episode comes back
            spill.release(spilled.pop())

        spill_write()
        rows = [
            (D2H, *_paired_ms(lambda: pool.copy_to_host(0, buffer.blocks), plain.device_to_host, repeats)),
            (H2D, *_paired_ms(lambda: pool.copy_from_host(0, buffer.blocks), plain.host_to_device, repeats)),
            (F2H, *_paired_ms(lambda: spill.read_into(spilled[0], buffer), plain.read, repeats)),
        ]
        spill_release()
        rows.insert(2, (H2F, *_paired_ms(spill_write, plain.write, repeats, spill_release, plain.cleanup)))
    finally:
        spill.close()
    print("move of one state     store (ms)   plain copy (ms)   ratio")
    for name, ours, base in rows:
        print(f"{name:<20} {ours:>10.2f}   {base:>15.2f}   {ours / base:>5.2f}x")
    if spec.device.type == "cpu":
        one, torch_copy = _paired_ms(plain.memcpy, plain.device_to_host, repeats)
        print(
            f"  (the store's CPU copies use one thread, a NumPy memcpy per block, so as not to disturb "
            f"inference;\n   the same bytes as one flat memcpy with one thread: {one:.2f} ms, "
            f"with torch's {torch.get_num_threads()} threads: {torch_copy:.2f} ms)"
        )
    worst = max(ours / base for _, ours, base in rows)
    verdict = "met" if worst <= MOVE_TARGET else "not met"
    print(f"target: every move within {MOVE_TARGET:g}x of its plain copy: worst {worst:.2f}x ({verdict})")
    print("  (host -> disk: the store overwrites a spare spill file; the plain write creates a new file)")
    print(f"first device -> host into a never-used host buffer: {cold_ms:.2f} ms (page faults;")
    print("  StoreConfig(preallocate_host=True) pays them at startup; buffers are reused afterwards)")


# ---------------------------------------------------------------------------------------------
# End to end: store.use() of an evicted episode


def _bench_store(spec: StateSpec, spill_root: Path, repeats: int, plain: PlainCopies) -> None:
    """Restore latency through ``store.use()`` (moving the device LRU down included) and use() overhead."""
    init = [
        init_state(spec.heads, spec.head_dim, spec.hidden, device=spec.device) for _ in range(spec.layers)
    ]
    print("store.use() of an evicted episode (median ms) vs the plain copies of the moves it makes:")
    host_moves = {D2H: plain.device_to_host, H2D: plain.host_to_device}
    disk_moves = {F2H: plain.read, H2F: plain.write, **host_moves}
    for source, sizes, moves in (
        ("host", {"host": 2, "disk": 0, "episodes": 2}, host_moves),
        ("disk", {"host": 1, "disk": 2, "episodes": 3}, disk_moves),
    ):
        ours, base = _restore_vs_plain(spec, init, spill_root, repeats, moves, plain, **sizes)
        ratio = ours / base
        verdict = "within" if ratio <= MOVE_TARGET else "over"
        print(
            f"  from {source}: {ours:6.2f} ms   plain {base:6.2f} ms   {ratio:4.2f}x   ({', '.join(moves)}; "
            f"{verdict} the {MOVE_TARGET:g}x target)"
        )
    with SessionStore(spec, init, StoreConfig(max_sessions=1)) as store:
        store.reset("resident")

        def enter_exit() -> None:
            with store.use("resident"):
                pass

        overhead_us = 1000 * statistics.median(_time_ms(enter_exit) for _ in range(max(repeats, 2001)))
    print(f"store.use() enter + exit, device-resident episode: {overhead_us:.1f} us")


def _restore_vs_plain(
    spec: StateSpec,
    init,
    spill_root: Path,
    repeats: int,
    moves: dict[str, Callable[[], None]],
    plain: PlainCopies,
    *,
    host: int,
    disk: int,
    episodes: int,
) -> tuple[float, float]:
    """Cycle ``episodes`` episodes through one device slot: each use() restores the least recent one."""
    config = StoreConfig(
        max_sessions=1,
        host_bytes=(host + 1) * spec.nbytes,
        disk_bytes=disk * spec.nbytes,
        spill_dir=spill_root if disk else None,
        preallocate_host=True,
    )
    with SessionStore(spec, init, config) as store:
        ids = [f"e{i}" for i in range(episodes)]
        for episode in ids:
            store.reset(episode)
        turn = itertools.count()

        def use_next() -> None:
            with store.use(ids[next(turn) % episodes]):
                pass

        def plain_moves() -> None:
            for move in moves.values():
                move()

        for _ in range(episodes):  # warm-up: every buffer and spill file used once
            use_next()
        return _paired_ms(use_next, plain_moves, repeats, after_plain=plain.cleanup)


# ---------------------------------------------------------------------------------------------
# Capacity within a host budget plus disk


def _bench_snapshots(spec: StateSpec, repeats: int) -> None:
    """Export / import of one reference episode (digest and HMAC) beside copy + sha256 of its bytes."""
    import hashlib

    src = torch.randn(spec.numel)  # [numel] float32 on the CPU
    dst = torch.empty_like(src)

    def copy_and_hash() -> None:
        dst.copy_(src)
        hashlib.sha256(src.numpy()).digest()

    print("snapshot of one state       store (ms)   copy + sha256 (ms)   ratio")
    for label, key in (("digest", None), ("HMAC", b"bench-key-of-16-bytes")):
        init = [
            init_state(spec.heads, spec.head_dim, spec.hidden, device=spec.device) for _ in range(spec.layers)
        ]
        store = SessionStore(spec, init, StoreConfig(max_sessions=2, snapshot_key=key))
        store.reset("a")
        data = store.export_snapshot("a")
        for name, fn in (
            (f"export ({label})", lambda store=store: store.export_snapshot("a")),
            (f"import ({label})", lambda store=store, data=data: store.import_snapshot("b", data)),
        ):
            ours, base = _paired_ms(lambda fn=fn: (fn(), _sync(spec.device)), copy_and_hash, repeats)
            print(f"{name:<24} {ours:>12.2f}   {base:>18.2f}   {ours / base:>5.2f}x")
        store.close()
    print("  (import: parse and check the header, the integrity pass, one copy into CPU tensors with a")
    print("   finiteness check, one copy into the slot; export: one copy out and the integrity pass)")


def _capacity(spec: StateSpec, spill_root: Path, host_budget_gib: float) -> None:
    budget = int(host_budget_gib * GIB)
    unpinned = sum(plan_chunks(spec.nbytes, budget, pinned=False)) - 1
    pinned = sum(plan_chunks(spec.nbytes, budget, pinned=True)) - 1
    free = shutil.disk_usage(spill_root).free
    disk = free // spec.nbytes
    here = pinned if spec.device.type == "cuda" else unpinned
    disk_meta, host_meta = _metadata_bytes()
    print(f"capacity within a {host_budget_gib:g} GiB host budget plus disk:")
    print(
        f"  host tier: {unpinned} episodes unpinned (CPU device), {pinned} pinned (CUDA, 1 GiB 2^k chunks);"
    )
    print("             one further buffer inside the budget is the transfer reserve")
    print(
        f"  disk tier: {disk} episodes = all free space of {spill_root} ({free / GIB:.1f} GiB, measured now),"
    )
    print(f"             spill files of exactly {spec.nbytes:,} B (no header; a multiple of 4 KiB blocks)")
    print(
        f"  bookkeeping per episode beyond its state (measured RSS growth): ~{disk_meta / 1024:.1f} KiB "
        f"on disk, ~{host_meta / 1024:.1f} KiB on host (host memory, outside the budget)"
    )
    print(
        f"  largest number held (this device, {spec.device.type}): {here} + {disk} = {here + disk} episodes"
    )
    print("  (plus the device slots: max_sessions / device_bytes)")


def _metadata_bytes(count: int = 4000) -> tuple[float, float]:
    """Resident bytes per disk-resident and per host-resident episode beyond the state itself.

    Uses a state with the reference layer count and one scalar per field, so the state bytes are
    negligible next to the bookkeeping.
    """
    spec = StateSpec(layers=REFERENCE["layers"], heads=1, head_dim=1, hidden=1)
    init = [init_state(1, 1, 1) for _ in range(spec.layers)]
    with tempfile.TemporaryDirectory() as spill:
        disk_config = StoreConfig(
            max_sessions=1, host_bytes=2 * spec.nbytes, disk_bytes=(count + 2) * spec.nbytes, spill_dir=spill
        )
        disk = _rss_per_episode(spec, init, disk_config, count)
    host = _rss_per_episode(
        spec, init, StoreConfig(max_sessions=1, host_bytes=(count + 2) * spec.nbytes), count
    )
    return disk - spec.nbytes, host - spec.nbytes


def _rss_per_episode(spec: StateSpec, init, config: StoreConfig, count: int) -> float:
    with SessionStore(spec, init, config) as store:
        store.reset("warm-up")
        gc.collect()
        before = _rss_bytes()
        for i in range(count):
            store.reset(f"e{i}")
        gc.collect()
        return (_rss_bytes() - before) / count


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


# ---------------------------------------------------------------------------------------------
# Timing


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time_ms(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return 1000 * (time.perf_counter() - start)


def _paired_ms(
    ours: Callable[[], object],
    plain: Callable[[], object],
    repeats: int,
    after_ours: Callable[[], object] | None = None,
    after_plain: Callable[[], object] | None = None,
) -> tuple[float, float]:
    """Medians (ms) of ``ours`` and ``plain`` timed alternately after one untimed warm-up each.

    ``after_*`` run untimed after each call (cleanup). Both callables return when their copy is done.
    """
    samples: tuple[list[float], list[float]] = ([], [])
    for i in range(repeats + 1):
        for fn, after, out in ((ours, after_ours, samples[0]), (plain, after_plain, samples[1])):
            ms = _time_ms(fn)
            if after is not None:
                after()
            if i:
                out.append(ms)
    return statistics.median(samples[0]), statistics.median(samples[1])


if __name__ == "__main__":
    main()
