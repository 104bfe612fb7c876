"""Where the slow round trips of a batching server go: ``python -m t2mem_loadtest.call_tail``.

    python -m t2mem_loadtest.call_tail [--ckpt DIR] [--robots 8] [--calls 36] [--blocks 4] [-- FLAGS]

``t2mem-serve`` as ``make bench-peers`` starts it (``--threads 1 --max-batch 16``, its openpi port
on; more server flags after ``--``), and ``--robots`` gRPC robots sending one LIBERO-shaped frame
back to back (writes off): an untimed warm-up block, then ``--blocks`` blocks, each with new
episodes, the robots released together from a barrier and every call timed, the first after
the release included (``make bench-peers`` leaves that one untimed). Each Act reply carries the
server's own timings (``ActReply.timings``: queue, decode, prepare, the model's stages), so each
round trip splits into the wait for a batch, the batch's compute and the rest.

It prints the round trips' p50 and p99 and the medians of each part; the slowest calls, with
their index in the block (0: the first after the release), queue and compute; which call
indices the slowest 2% were; the per-batch compute (calls of one block with the same compute
are one batch: its rows and ms); and the server's Act-threads choices
(``t2mem_server.act_threads``). The slowest calls' index shows the herd of the release; a batch
whose compute stands out from its neighbours is one on the other thread count (a re-probe).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from t2mem_client.local_server import LocalServer
from t2mem_loadtest.bench_peers import (
    GrpcRobot,
    _shapes,
    libero_frame,
    native_observation,
    nearest_rank,
    t2mem_flags,
)
from t2mem_loadtest.bench_train import cpu_name
from t2mem_loadtest.openpi_peer import DEFAULT_CKPT

SERVER_FLAGS = tuple(t2mem_flags("libero", 1))  # as make bench-peers starts t2mem-serve
SLOWEST = 0.02  # the share of calls whose indices are listed


@dataclass(frozen=True)
class Call:
    """One timed Act: its block, robot, index in the block, and ms (round trip; the server's parts)."""

    block: int
    robot: int
    index: int
    rtt_ms: float
    queue_ms: float
    compute_ms: float  # prefix + interface + denoise: the batch's, shared by its rows
    total_ms: float  # the server's, from the request's arrival to its reply


def run_blocks(target: str, robots: int, calls: int, blocks: int, ckpt: Path) -> list[Call]:
    """The warm-up block (not returned) and ``blocks`` timed blocks against ``target``."""
    cameras, state_dim = _shapes(ckpt)
    out: list[Call] = []
    for block in range(blocks + 1):
        bots = [
            GrpcRobot(
                target,
                native_observation(libero_frame(i, 64, 64, state_dim, False), cameras),
                f"tail-{block}-{i}",
                write=False,
            )
            for i in range(robots)
        ]
        release, lock = threading.Barrier(robots), threading.Lock()
        with ThreadPoolExecutor(robots) as pool:
            done = [
                pool.submit(_guarded, bot, block, i, calls, release, lock, out) for i, bot in enumerate(bots)
            ]
        for future in done:
            future.result()  # a robot's failure, once every robot has stopped
        for bot in bots:
            bot.close()
    return out


def _robot(
    bot: GrpcRobot,
    block: int,
    robot: int,
    calls: int,
    release: threading.Barrier,
    lock: threading.Lock,
    out: list[Call],
) -> None:
    """One robot's block: its episode's first Act, the release, then ``calls`` timed Acts (kept
    in ``out`` unless this is the warm-up block 0)."""
    bot.act()
    release.wait()
    for c in range(calls):
        t = time.perf_counter()
        reply = bot.act_reply()
        rtt = (time.perf_counter() - t) * 1e3
        tm = reply.timings
        compute = tm.prefix_ms + tm.interface_ms + tm.denoise_ms
        if block:
            with lock:
                out.append(Call(block, robot, c, rtt, tm.queue_ms, compute, tm.total_ms))


def _guarded(bot: GrpcRobot, block: int, robot: int, calls: int, release: threading.Barrier, *rest) -> None:
    """``_robot``; where it fails, the release is broken so that no other robot waits for it."""
    try:
        _robot(bot, block, robot, calls, release, *rest)
    except BaseException:
        release.abort()
        raise


def batches(calls: Sequence[Call]) -> list[tuple[int, float]]:
    """Per batch, (rows, compute ms), in order of the block and compute: the calls of one block
    with the same compute figure (to 1 us) shared one batch."""
    groups: dict[tuple[int, float], int] = defaultdict(int)
    for c in calls:
        groups[c.block, round(c.compute_ms, 3)] += 1
    return [(rows, compute) for (_, compute), rows in groups.items()]


def report(calls: Sequence[Call], log: Sequence[str]) -> list[str]:
    """The lines ``main`` prints (see the module docstring)."""
    if not calls:
        return ["no timed calls"]
    rtt = [c.rtt_ms for c in calls]
    p50, p99 = statistics.median(rtt), nearest_rank(rtt, 0.99)
    lines = [
        f"{len(calls)} timed calls: round trip p50 {p50:.1f} ms, p99 {p99:.1f} ms "
        f"({p99 / p50:.2f}x the p50); "
        f"medians: queue {statistics.median(c.queue_ms for c in calls):.1f}, compute "
        f"{statistics.median(c.compute_ms for c in calls):.1f}, server total "
        f"{statistics.median(c.total_ms for c in calls):.1f} ms"
    ]
    ranked = sorted(calls, key=lambda c: -c.rtt_ms)
    lines.append("slowest calls (block, robot, index in block: round trip / queue / compute ms):")
    for c in ranked[:12]:
        lines.append(
            f"  {c.block}, {c.robot}, {c.index}: {c.rtt_ms:.1f} / {c.queue_ms:.1f} / {c.compute_ms:.1f}"
        )
    slowest = ranked[: max(1, round(SLOWEST * len(calls)))]
    first = sum(c.index == 0 for c in slowest)
    lines.append(
        f"the slowest {len(slowest)} ({SLOWEST:.0%}): {first} were a robot's first call after the release; "
        f"indices {sorted(c.index for c in slowest)}"
    )
    per_batch = batches(calls)
    by_rows: dict[int, list[float]] = defaultdict(list)
    for rows, compute in per_batch:
        by_rows[rows].append(compute)
    for rows in sorted(by_rows):
        cs = by_rows[rows]
        lines.append(
            f"batches of {rows} rows: {len(cs)}, compute median {statistics.median(cs):.1f} ms "
            f"(min {min(cs):.1f}, max {max(cs):.1f})"
        )
    sizes = Counter(rows for rows, _ in per_batch)
    lines.append(f"batch sizes (rows: batches): {dict(sorted(sizes.items()))}")
    lines += [line for line in log if "torch threads" in line]
    return lines


def parse_args(argv: Sequence[str] | None = None) -> tuple[argparse.Namespace, list[str]]:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        at = argv.index("--")
        argv, extra = argv[:at], argv[at + 1 :]
    p = argparse.ArgumentParser(prog="python -m t2mem_loadtest.call_tail", description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", type=Path, default=DEFAULT_CKPT)
    p.add_argument("--robots", type=int, default=8)
    p.add_argument("--calls", type=int, default=36, help="timed calls per robot per block")
    p.add_argument("--blocks", type=int, default=4, help="timed blocks (after one untimed)")
    args = p.parse_args(argv)
    for name in ("robots", "calls", "blocks"):
        if getattr(args, name) < 1:
            p.error(f"--{name}: expected >= 1, got {getattr(args, name)}")
    return args, extra


def main(argv: Sequence[str] | None = None) -> int:
    args, extra = parse_args(argv)
    flags = [*SERVER_FLAGS, *extra]
    print(
        f"CPU: {cpu_name()}; t2mem-serve {' '.join(flags)}; {args.robots} gRPC robots x "
        f"{args.calls} calls x {args.blocks} blocks"
    )
    with LocalServer.start(args.ckpt, flags, timeout_s=300.0) as server:
        calls = run_blocks(server.grpc_address, args.robots, args.calls, args.blocks, args.ckpt)
        log = list(server.output)
    print("\n".join(report(calls, log)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
