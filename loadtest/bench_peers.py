"""t2mem beside the servers robot teams run today: ``make bench-peers`` (``t2mem_loadtest.bench_peers``).

Servers, all of the same checkpoint (default: the bundled one) with the same torch threads
(``--threads`` 1; Act batches of 3 rows or more may run on every usable core where the server
measures that faster: ``t2mem_server.act_threads``; openpi's server runs one request at a
time, so its Acts, batches of one row, stay on ``--threads``):

* ``openpi``: openpi's own ``WebsocketPolicyServer`` (PyPI ``openpi-server`` 0.1.0) serving it
  through ``t2mem_loadtest.openpi_peer.T2MemBasePolicy`` (an openpi ``BasePolicy``: the same
  preset mapping, validation, resize and Act as t2mem's, W0 as the memory, nothing written, and
  the denoise loop ``t2mem-serve`` installs by default: the report names both servers' loops);
* ``t2mem-openpi``: ``t2mem-serve --openpi-port`` (the same preset), batching on (``--max-batch 16``);
* ``t2mem-grpc``: the same ``t2mem-serve`` process, its gRPC front-end, the same pixels and state.

The load: N robots (1, 4, 8, 16), each a thread of this process with its own connection, sending
its next request as soon as its reply arrives (a robot that executes nothing between chunks: the
most a robot can ask). Robots of the openpi port are the real ``openpi_client`` 0.1.2
``WebsocketClientPolicy`` sending LIBERO frames (two ``--image`` uint8 cameras, a float64 state, a
prompt); gRPC robots send the same observation as ``ActRequest``s (a sync stub per robot). A
block is one server and one N: every robot connects (a new episode), makes one warm-up call, then
all start together, make one untimed call (the herd of the start, ``run_block``) and their share
of ``--calls`` timed calls. Rounds alternate the servers
block by block (their order rotated each round), so every ratio compares round trips taken under
the same minutes of the machine's load. Before the rounds every server runs one untimed block at
every robot count (``warm_up_blocks``), so that the rounds time servers past their start-up.

Twice for t2mem: writes off (``t2mem/write: false`` in every frame, ``write=False`` on gRPC: the
same compute as openpi's server) and memory on (every Act's write lands after its reply, before
the episode's next request: what the memory costs). openpi's server has no memory; its figures
are the baseline of both.

DROID-sized requests (``--droid``): two cameras at 320x180 and at 1280x720 (DROID's preset keys,
resized by the server to the model's input), 1 and 4 robots, writes off; beside them a probe
thread's ``GET /healthz`` on each server every 20 ms (is the event loop free while frames decode
and the model runs?), and the per-stage cost of one request measured in this process (client
pack, frame decode, preset mapping, validation, resize, model) with where t2mem runs it.

Targets (printed as medians and ratios, never asserted): at 1 robot t2mem's p50 <= openpi's; at 8
robots throughput >= 2x and p99 <= 0.5x openpi's. Both openpi servers say in each reply how long
they held the request (``server_timing.infer_ms``): the 1-robot line splits the p50 into the time
inside the server and the rest of the round trip (transport, both sides' codec), for both.
Tables (markdown and JSON) and a plot go under ``--out`` (default ``out/peers/``). Figures depend
on the machine's load: it is printed beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import grpc
import httpx
import numpy as np

from t2mem_client.local_server import LocalServer
from t2mem_client.transports import GRPC_OPTIONS
from t2mem_loadtest.bench_train import cpu_name
from t2mem_loadtest.openpi_peer import DEFAULT_CKPT, free_port
from t2mem_loadtest.stats import format_load, load_average, median_ms
from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_protos import wire
from t2mem_server.calls import DECODE_OFF_LOOP_BYTES, OFF_LOOP_BYTES

ROBOTS = (1, 4, 8, 16)
PROMPT = "pick up the red cube"
PEER, T2MEM_WS, T2MEM_GRPC = "openpi", "t2mem-openpi", "t2mem-grpc"
HEALTH_EVERY_S = 0.02


@dataclass(frozen=True)
class PeersConfig:
    """One run's sizes. ``calls`` timed calls per block, shared by its robots (each makes at least
    ``min_calls``: at 8 robots the robots of one batch share one time, so a p99 over
    8 x 4 x 3 = 96 calls is the run's slowest batch; 12 each make it the third of 288);
    ``rounds`` alternating rounds; ``lone_slices``: at 1 robot each server's block of a round is
    cut into this many blocks, alternated in turn (one robot's round trips need no ramp, and the
    speed of a shared machine drifts within the seconds a 64-call block takes); images
    ``(width, height)``; ``warmup_calls``: per robot in the untimed block of every server and
    robot count that comes before the rounds (``warm_up_blocks``)."""

    robots: tuple[int, ...] = ROBOTS
    calls: int = 64
    min_calls: int = 12
    rounds: int = 3
    lone_slices: int = 8
    image: tuple[int, int] = (64, 64)
    threads: int = 1
    droid_sizes: tuple[tuple[int, int], ...] = ((320, 180), (1280, 720))
    droid_robots: tuple[int, ...] = (1, 4)
    droid_calls: int = 12
    stage_repeats: int = 7
    warmup_calls: int = 8


VARIANTS = {
    "default": PeersConfig(),
    # a check that every part runs (seconds): not figures to report
    "quick": PeersConfig(
        robots=(1, 2),
        calls=4,
        min_calls=2,
        rounds=1,
        lone_slices=2,
        droid_sizes=((96, 54),),
        droid_robots=(1,),
        droid_calls=2,
        stage_repeats=1,
        warmup_calls=1,
    ),
}


# ---------------------------------------------------------------------------------------------
# Requests (pure)


def calls_each(robots: int, calls: int, min_calls: int) -> int:
    """Timed calls per robot in a block: ``calls`` shared by ``robots``, at least ``min_calls``."""
    return max(min_calls, -(-calls // robots))


def block_sequence(
    names: Sequence[str], robots: Sequence[int], cfg: PeersConfig, calls: int
) -> Iterator[tuple[int, int, int, str, int]]:
    """The run's blocks in order, as (round, robots, slice, server name, timed calls per robot):
    each round every robot count, each server once per slice, rotated by one each slice and round."""
    for r in range(cfg.rounds):
        for n in robots:
            slices, each = block_plan(n, calls_each(n, calls, cfg.min_calls), cfg.lone_slices)
            for s in range(slices):
                for name in block_order(names, r + s):
                    yield r, n, s, name, each


def block_plan(robots: int, calls_per_robot: int, lone_slices: int) -> tuple[int, int]:
    """(blocks per server in a round, timed calls per robot in each): at 1 robot the round's calls
    in ``lone_slices`` blocks (as many calls in all, rounded up), else one block."""
    if robots != 1 or lone_slices <= 1:
        return 1, calls_per_robot
    slices = min(lone_slices, calls_per_robot)
    return slices, -(-calls_per_robot // slices)


def _pixels(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def libero_frame(seed: int, width: int, height: int, state_dim: int, write: bool) -> dict[str, Any]:
    """A LIBERO robot's request (openpi's keys): two uint8 [height, width, 3] cameras, a float64
    state (as openpi clients send it), the prompt; ``t2mem/write: false`` when ``write`` is off."""
    rng = np.random.default_rng(seed)
    frame: dict[str, Any] = {
        "observation/image": _pixels(rng, width, height),
        "observation/wrist_image": _pixels(rng, width, height),
        "observation/state": rng.normal(size=state_dim),
        "prompt": PROMPT,
    }
    if not write:
        frame["t2mem/write"] = False
    return frame


def droid_frame(seed: int, width: int, height: int, state_dim: int, write: bool) -> dict[str, Any]:
    """A DROID robot's request: exterior and wrist cameras uint8 [height, width, 3], joint positions
    (``state_dim - 1`` values) and the gripper's, float64."""
    rng = np.random.default_rng(seed)
    frame: dict[str, Any] = {
        "observation/exterior_image_1_left": _pixels(rng, width, height),
        "observation/wrist_image_left": _pixels(rng, width, height),
        "observation/joint_position": rng.normal(size=state_dim - 1),
        "observation/gripper_position": rng.normal(size=1),
        "prompt": PROMPT,
    }
    if not write:
        frame["t2mem/write"] = False
    return frame


PRESET_FRAMES: dict[str, Callable[..., dict[str, Any]]] = {"libero": libero_frame, "droid": droid_frame}


def native_observation(frame: Mapping[str, Any], cameras: Sequence[str]) -> dict[str, Any]:
    """The t2mem observation of a LIBERO or DROID frame of a checkpoint with ``cameras`` (two): the
    same pixels in the preset's camera order, the state as float32 (what the openpi port maps it to)."""
    images = [v for k, v in frame.items() if isinstance(v, np.ndarray) and v.ndim == 3]
    if len(images) < len(cameras):
        raise ValueError(f"frame: expected {len(cameras)} cameras, got {len(images)}")
    state = [
        np.asarray(v, np.float64).reshape(-1) for k, v in frame.items() if "state" in k or "position" in k
    ]
    return {
        "images": dict(zip(cameras, images)),
        "state": np.concatenate(state).astype(np.float32),
        "prompt": str(frame.get("prompt", "")),
    }


def block_order(targets: Sequence[str], round_index: int) -> list[str]:
    """The servers' order in round ``round_index``: rotated by one each round."""
    k = round_index % len(targets) if targets else 0
    return [*targets[k:], *targets[:k]]


# ---------------------------------------------------------------------------------------------
# Figures (pure)


@dataclass
class Block:
    """One block's timed calls: each call's round trip (ms) and the block's wall time (s); and,
    for the calls whose reply said it, (round trip, the server's own time) in ms: openpi's
    ``server_timing.infer_ms``, from receiving the request to the reply ready, on both openpi
    servers."""

    latencies_ms: list[float]
    elapsed_s: float
    served_ms: list[tuple[float, float]] = field(default_factory=list)

    @property
    def rate(self) -> float:
        """Calls per second (every robot's timed calls over the block's wall time)."""
        return len(self.latencies_ms) / self.elapsed_s if self.elapsed_s > 0 else float("nan")


def nearest_rank(values: Sequence[float], q: float) -> float:
    """The nearest-rank ``q`` quantile (0..1) of ``values``; NaN when empty."""
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def summarize(blocks: Sequence[Block]) -> dict[str, float]:
    """p50 / p99 over every block's calls; calls/s: the median block's, with the min and max."""
    calls = [x for b in blocks for x in b.latencies_ms]
    rates = [b.rate for b in blocks]
    served = [pair for b in blocks for pair in b.served_ms]
    return {
        "calls": len(calls),
        "p50_ms": statistics.median(calls) if calls else float("nan"),
        "p99_ms": nearest_rank(calls, 0.99),
        "calls_per_s": statistics.median(rates) if rates else float("nan"),
        "calls_per_s_min": min(rates, default=float("nan")),
        "calls_per_s_max": max(rates, default=float("nan")),
        # the server's own time and the rest of the round trip (transport, client codec), p50
        "inside_p50_ms": statistics.median(x for _, x in served) if served else float("nan"),
        "outside_p50_ms": statistics.median(rtt - x for rtt, x in served) if served else float("nan"),
    }


def compare(ours: Mapping[str, float], base: Mapping[str, float]) -> dict[str, float]:
    """Ratios of two summaries: p50 and p99 (ours / base: below 1 is faster) and throughput
    (ours / base: above 1 serves more)."""
    return {
        "p50": ours["p50_ms"] / base["p50_ms"],
        "p99": ours["p99_ms"] / base["p99_ms"],
        "throughput": ours["calls_per_s"] / base["calls_per_s"],
    }


def table_rows(results: Mapping[str, Mapping[int, Mapping[str, float]]], base: str) -> list[dict[str, Any]]:
    """One row per (server, robots): its summary and its ratios to ``base`` at the same robots."""
    rows = []
    for name, by_n in results.items():
        for n, s in sorted(by_n.items()):
            row: dict[str, Any] = {"server": name, "robots": n, **s}
            if name != base and n in results.get(base, {}):
                row.update({f"vs_{base}_{k}": v for k, v in compare(s, results[base][n]).items()})
            rows.append(row)
    return rows


def markdown_table(rows: Sequence[Mapping[str, Any]], base: str) -> str:
    """The rows as a markdown table (ms, calls/s, and the ratios to ``base``)."""
    head = (
        f"| server | robots | p50 ms | p99 ms | calls/s (min–max) | p50 / {base} | p99 / {base} "
        f"| calls/s / {base} |\n|---|---:|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for r in rows:
        ratio = [
            f"{r[f'vs_{base}_{k}']:.2f}x" if f"vs_{base}_{k}" in r else ""
            for k in ("p50", "p99", "throughput")
        ]
        lines.append(
            f"| {r['server']} | {r['robots']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} "
            f"| {r['calls_per_s']:.2f} ({r['calls_per_s_min']:.2f}–{r['calls_per_s_max']:.2f}) "
            f"| {' | '.join(ratio)} |"
        )
    return "\n".join(lines)


def targets(results: Mapping[str, Mapping[int, Mapping[str, float]]], ours: str, base: str) -> list[str]:
    """The targets' lines: at 1 robot p50 <= the base's, at 8 robots throughput >= 2x and p99 <= 0.5x."""
    out = []
    mine, theirs = results.get(ours, {}), results.get(base, {})
    if 1 in mine and 1 in theirs:
        r = compare(mine[1], theirs[1])
        line = f"{ours} at 1 robot: p50 {r['p50']:.2f}x {base}'s (target <= 1)"
        a, b = mine[1], theirs[1]
        inside = [x.get("inside_p50_ms", float("nan")) for x in (a, b)]
        if not any(math.isnan(x) for x in inside):
            line += (
                f"; inside the server p50 {a['inside_p50_ms']:.2f} vs {b['inside_p50_ms']:.2f} ms, "
                f"the rest of the round trip {a['outside_p50_ms']:.2f} vs {b['outside_p50_ms']:.2f} ms"
            )
        out.append(line)
    if 8 in mine and 8 in theirs:
        r = compare(mine[8], theirs[8])
        out.append(
            f"{ours} at 8 robots: throughput {r['throughput']:.2f}x {base}'s (target >= 2), "
            f"p99 {r['p99']:.2f}x (target <= 0.5)"
        )
    return out


# ---------------------------------------------------------------------------------------------
# Robots and blocks


class Robot(Protocol):
    def act(self) -> float | None: ...  # the server's own ms, if its reply says it

    def close(self) -> None: ...


class WsRobot:
    """openpi's ``WebsocketClientPolicy`` sending one frame again and again (a new connection: a
    new episode on t2mem's port)."""

    def __init__(self, port: int, frame: Mapping[str, Any]) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        self.frame = dict(frame)

    def act(self) -> float | None:
        reply = self.client.infer(self.frame)
        if "actions" not in reply:
            raise RuntimeError(f"reply without actions: {sorted(reply)}")
        timing = reply.get("server_timing")
        return float(timing["infer_ms"]) if isinstance(timing, dict) and "infer_ms" in timing else None

    def close(self) -> None:
        self.client._ws.close()  # openpi_client 0.1.2 has no close(); its connection is _ws


class GrpcRobot:
    """A sync gRPC stub on its own channel: Reset, then Acts of one observation, step by step."""

    def __init__(self, target: str, observation: Mapping[str, Any], episode_id: str, write: bool) -> None:
        self.channel = grpc.insecure_channel(target, options=list(GRPC_OPTIONS))
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self.episode_id = episode_id
        self.stub.Reset(pb.ResetRequest(episode_id=episode_id))
        self.request = pb.ActRequest(episode_id=episode_id, write=write)
        wire.observation_to_proto(observation, self.request.observation)
        self.step = 0

    def act(self) -> None:
        self.act_reply()
        return None

    def act_reply(self) -> pb.ActReply:
        """The next step's Act, its reply (``timings``: the server's own split of the call)."""
        self.request.step = self.step
        reply = self.stub.Act(self.request)
        self.step += 1
        return reply

    def close(self) -> None:
        self.stub.End(pb.EndRequest(episode_id=self.episode_id))
        self.channel.close()


def run_block(
    make_robot: Callable[[int], Robot], robots: int, calls: int, warmup: int = 1, settle: int = 1
) -> Block:
    """``robots`` threads, each ``make_robot(i)``: ``warmup`` calls, then, all released together,
    ``settle`` untimed calls and ``calls`` timed calls back to back. The settle calls take the
    herd of the release: robots that start at the same instant reach a batching server one by
    one, its first batch goes with whoever is there and the rest wait for it (4 blocks of 8 gRPC
    robots x 36 calls on t2mem-serve, bundled checkpoint, 2-core AMD EPYC Zen 4, the load of
    ``t2mem_loadtest.call_tail``: 22 and, on a later version, 15 of the 23 slowest round trips,
    the slowest 2%, were a robot's first after the release); that is a
    start-up, not the steady load a block times. The block's wall time is the robots' mean span
    of timed calls. A robot's failure is raised here after every thread has stopped."""
    ready = threading.Barrier(robots + 1)
    go = threading.Barrier(robots + 1)
    times: list[list[float]] = [[] for _ in range(robots)]
    served: list[list[tuple[float, float]]] = [[] for _ in range(robots)]
    spans = [0.0] * robots
    errors: list[BaseException] = []

    def robot(i: int) -> None:
        bot = None
        try:
            bot = make_robot(i)
            for _ in range(warmup):
                bot.act()
        except BaseException as exc:
            errors.append(exc)
        ready.wait()
        go.wait()
        try:
            if bot is not None and not errors:
                for _ in range(settle):
                    bot.act()
                start = time.perf_counter()
                for _ in range(calls):
                    t = time.perf_counter()
                    inside = bot.act()
                    rtt = (time.perf_counter() - t) * 1e3
                    times[i].append(rtt)
                    if inside is not None:
                        served[i].append((rtt, inside))
                spans[i] = time.perf_counter() - start
            if bot is not None:
                bot.close()
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=robot, args=(i,), daemon=True) for i in range(robots)]
    for t in threads:
        t.start()
    ready.wait()
    go.wait()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return Block([x for ts in times for x in ts], statistics.fmean(spans), [p for ps in served for p in ps])


@dataclass
class HealthProbe:
    """``GET /healthz`` every ``HEALTH_EVERY_S`` from a thread while a block runs: each answer's ms."""

    url: str
    samples_ms: list[float] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    def _run(self) -> None:
        with httpx.Client(timeout=60.0) as http:
            while not self._stop.is_set():
                t = time.perf_counter()
                http.get(self.url).raise_for_status()
                self.samples_ms.append((time.perf_counter() - t) * 1e3)
                self._stop.wait(HEALTH_EVERY_S)

    @contextmanager
    def running(self) -> Iterator[HealthProbe]:
        thread = threading.Thread(target=self._run, daemon=True)
        thread.start()
        try:
            yield self
        finally:
            self._stop.set()
            thread.join()


# ---------------------------------------------------------------------------------------------
# Servers


@dataclass
class Peer:
    """``python -m t2mem_loadtest.openpi_peer`` on a free port, stopped on exit."""

    process: subprocess.Popen
    port: int
    output: list[str]  # its stdout lines (the Act threads it chose)

    @classmethod
    @contextmanager
    def start(cls, ckpt: Path, preset: str, threads: int, timeout_s: float = 300.0) -> Iterator[Peer]:
        port = free_port()
        command = [sys.executable, "-m", "t2mem_loadtest.openpi_peer", "--ckpt", str(ckpt)]
        command += ["--port", str(port), "--preset", preset, "--threads", str(threads)]
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        output: list[str] = []
        threading.Thread(target=output.extend, args=(process.stdout,), daemon=True).start()
        try:
            deadline = time.monotonic() + timeout_s
            while not _healthy(f"http://127.0.0.1:{port}/healthz"):
                if process.poll() is not None:
                    raise RuntimeError(
                        f"openpi peer exited {process.returncode}: {process.stderr.read()[-2000:]}"
                    )
                if time.monotonic() > deadline:
                    raise RuntimeError(f"openpi peer not listening on {port} within {timeout_s:g} s")
                time.sleep(0.1)
            yield cls(process, port, output)
        finally:
            process.terminate()
            try:
                process.wait(30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def warm_up_blocks(
    names: Sequence[str], robots: Sequence[int], cfg: PeersConfig
) -> list[tuple[int, str, int]]:
    """The untimed blocks before the rounds, as (robots, server name, calls per robot): every server
    at every robot count once. A server's first batches of each size are not its steady state:
    t2mem's Act-threads chooser runs a size class's first batches on both thread counts
    (``t2mem_server.act_threads``), and at 8 robots one batch is 8 round trips, so a few of them
    on the slower count would set a p99 over a few hundred calls."""
    if cfg.warmup_calls < 1:
        return []
    return [(n, name, cfg.warmup_calls) for n in robots for name in names]


def _healthy(url: str) -> bool:
    try:
        return httpx.get(url, timeout=1.0).status_code == 200
    except httpx.HTTPError:
        return False


def t2mem_flags(preset: str, threads: int) -> list[str]:
    """``t2mem-serve``'s flags in this benchmark: the openpi port on, batching up to 16."""
    return ["--openpi-port", "0", "--openpi-preset", preset, "--threads", str(threads), "--max-batch", "16"]


@contextmanager
def t2mem_server(ckpt: Path, preset: str, threads: int) -> Iterator[LocalServer]:
    with LocalServer.start(ckpt, t2mem_flags(preset, threads), timeout_s=300.0) as server:
        yield server


@dataclass(frozen=True)
class Served:
    """Where the benchmark's servers listen, and the checkpoint's shapes."""

    peer_port: int
    ws_port: int
    grpc_target: str
    cameras: tuple[str, ...]
    state_dim: int
    logs: Mapping[str, Sequence[str]]  # server name -> its output lines so far

    def act_threads(self) -> dict[str, dict[str, list[int]]]:
        """Per server, the torch threads its Act batches of each size class were chosen to run on,
        in the order chosen (rows -> threads, first to last)."""
        return {name: chosen_act_threads(lines) for name, lines in self.logs.items()}


CHOICE = re.compile(r"Act batches of (\S+) rows: (\d+) torch threads")
DENOISE_LOOP = re.compile(r"denoise loop: (.*)$")


def denoise_loops(logs: Mapping[str, Iterable[str]]) -> dict[str, str]:
    """Per server, the denoise loop its start-up line names (both load the same loop: auto)."""
    out = {}
    for name, lines in logs.items():
        for line in list(lines):
            if match := DENOISE_LOOP.search(line):
                out[name] = match[1].split("; warm-up")[0]
    return out


def act_threads_line(chosen: Mapping[str, Mapping[str, Sequence[int]]]) -> str:
    """``{server: {rows: [threads, ...]}}`` as one line of the report: "5-8: 1 then 2"."""
    return "; ".join(
        f"{name} "
        + (
            ", ".join(f"{rows}: " + " then ".join(map(str, n)) for rows, n in by_rows.items())
            or "none chosen"
        )
        for name, by_rows in chosen.items()
    )


def chosen_act_threads(lines: Iterable[str]) -> dict[str, list[int]]:
    """Each size class's choices in a server's output, in order (``t2mem_server.act_threads.Choice``)."""
    chosen: dict[str, list[int]] = {}
    for line in list(lines):
        if match := CHOICE.search(line):
            chosen.setdefault(match[1], []).append(int(match[2]))
    return chosen


def _shapes(ckpt: Path) -> tuple[tuple[str, ...], int]:
    cfg = json.loads((ckpt / "config.json").read_text())["config"]
    return tuple(cfg["cameras"]), int(cfg["proprio_dim"])


@contextmanager
def serving(ckpt: Path, preset: str, threads: int) -> Iterator[Served]:
    """openpi's server and one ``t2mem-serve`` (openpi port and gRPC) of ``ckpt`` with ``preset``."""
    cameras, state_dim = _shapes(ckpt)
    with Peer.start(ckpt, preset, threads) as peer, t2mem_server(ckpt, preset, threads) as ours:
        assert ours.openpi_port is not None
        logs = {PEER: peer.output, "t2mem": ours.output}
        yield Served(peer.port, ours.openpi_port, ours.grpc_address, cameras, state_dim, logs)


def robot_maker(
    served: Served, target: str, frame_of: Callable[[int], dict[str, Any]], write: bool, tag: str
):
    """``make_robot(i)`` of ``target`` (a server name): robot i's frame is ``frame_of(i)``."""
    if target == PEER:
        return lambda i: WsRobot(served.peer_port, frame_of(i))
    if target == T2MEM_WS:
        return lambda i: WsRobot(served.ws_port, frame_of(i))
    if target == T2MEM_GRPC:
        return lambda i: GrpcRobot(
            served.grpc_target, native_observation(frame_of(i), served.cameras), f"{tag}-{i}", write
        )
    raise ValueError(f"target: expected one of {[PEER, T2MEM_WS, T2MEM_GRPC]}, got {target!r}")


# ---------------------------------------------------------------------------------------------
# The runs


MODES = {  # (name in the tables, server, writes)
    "writes off": ((PEER, PEER, False), (T2MEM_WS, T2MEM_WS, False), (T2MEM_GRPC, T2MEM_GRPC, False)),
    "memory on": ((f"{T2MEM_WS} +mem", T2MEM_WS, True), (f"{T2MEM_GRPC} +mem", T2MEM_GRPC, True)),
}


def sweep(
    served: Served, cfg: PeersConfig, preset: str, size: tuple[int, int], robots: Sequence[int], calls: int,
    lines: Sequence[tuple[str, str, bool]], health: bool = False,
) -> tuple[dict[str, dict[int, dict[str, float]]], dict[str, dict[int, dict[str, float]]]]:  # fmt: skip
    """Every line (table name, server, writes) at every robot count, ``cfg.rounds`` rounds of
    alternating blocks; the summaries, and (``health``) each server's /healthz figures."""
    frame = PRESET_FRAMES[preset]
    blocks: dict[tuple[str, int], list[Block]] = {}
    probes: dict[tuple[str, int], list[float]] = {}
    by_name = {name: (server, write) for name, server, write in lines}

    def maker(name: str, n: int, tag: str) -> Callable[[int], Robot]:
        server, write = by_name[name]

        def frame_of(i: int) -> dict[str, Any]:
            return frame(i, size[0], size[1], served.state_dim, write)

        return robot_maker(served, server, frame_of, write, tag.replace(" ", ""))

    for n, name, each in warm_up_blocks(list(by_name), robots, cfg):
        run_block(maker(name, n, f"{name}-{n}-warm"), n, each)  # untimed
    for r, n, s, name, each in block_sequence(list(by_name), robots, cfg, calls):
        server = by_name[name][0]
        make = maker(name, n, f"{name}-{n}-{r}-{s}")
        if health:
            port = served.peer_port if server == PEER else served.ws_port
            with HealthProbe(f"http://127.0.0.1:{port}/healthz").running() as probe:
                block = run_block(make, n, each)
            probes.setdefault((name, n), []).extend(probe.samples_ms)
        else:
            block = run_block(make, n, each)
        blocks.setdefault((name, n), []).append(block)
    out: dict[str, dict[int, dict[str, float]]] = {}
    for (name, n), bs in blocks.items():
        out.setdefault(name, {})[n] = summarize(bs)
    hz: dict[str, dict[int, dict[str, float]]] = {}
    for (name, n), samples in probes.items():
        hz.setdefault(name, {})[n] = {
            "probes": len(samples),
            "p50_ms": statistics.median(samples) if samples else float("nan"),
            "p99_ms": nearest_rank(samples, 0.99),
            "max_ms": max(samples, default=float("nan")),
        }
    return out, hz


def stage_costs(
    ckpt: Path, sizes: Sequence[tuple[int, int]], threads: int, repeats: int
) -> list[dict[str, Any]]:
    """Median ms of each stage of one DROID request per size, in this process (one torch thread per
    ``threads``): what the client packs, what t2mem's event loop decodes and checks, what its
    decode thread resizes, what the model computes."""
    import torch
    from openpi_client import msgpack_numpy

    from t2mem.checkpoint import load
    from t2mem_loadtest.openpi_peer import T2MemBasePolicy
    from t2mem_server.openpi_codec import unpack_frame
    from t2mem_server.openpi_ws import split_request

    torch.set_num_threads(threads)
    adapter = T2MemBasePolicy(load(ckpt), "droid")
    policy, rules, mapping = adapter.policy, adapter.rules, adapter.mapping
    rows = []
    for width, height in sizes:
        frame = droid_frame(0, width, height, policy.cfg.proprio_dim, write=False)
        raw = msgpack_numpy.packb(frame)
        keys = split_request(unpack_frame(raw))[1]
        mapped = mapping.observation(keys)
        checked = rules.check(mapped)
        stages = _stages(frame, raw, keys, mapped, checked, adapter)
        row: dict[str, Any] = {
            "size": f"{width}x{height}",
            "frame_bytes": len(raw),
            "frame_mib": len(raw) / 2**20,
        }
        for name, fn in stages.items():
            row[name] = median_ms(fn, repeats)
        rows.append(row)
    return rows


def _stages(
    frame: dict, raw: bytes, keys: dict, mapped: dict, checked: Any, adapter: Any
) -> dict[str, Callable]:
    """Each stage of one request as a call, on the inputs the stage before made."""
    from openpi_client import msgpack_numpy

    from t2mem_server.openpi_codec import unpack_frame
    from t2mem_server.openpi_ws import split_request

    policy, rules, mapping = adapter.policy, adapter.rules, adapter.mapping
    resized = rules.resize(checked)
    inputs = policy.prepare_checked([resized], [resized.token_ids])
    return {
        "client pack": lambda: msgpack_numpy.packb(frame),
        "frame decode": lambda: split_request(unpack_frame(raw)),
        "preset mapping": lambda: mapping.observation(keys),
        "validation": lambda: rules.check(mapped),
        "resize": lambda: rules.resize(checked),
        "model inputs": lambda: policy.prepare_checked([resized], [resized.token_ids]),
        "model": lambda: policy.act(inputs, adapter.states),
    }


STAGES = ("client pack", "frame decode", "preset mapping", "validation", "resize", "model inputs", "model")


def stage_where(frame_bytes: int) -> dict[str, str]:
    """Where ``t2mem-serve`` runs each stage of an openpi request of ``frame_bytes``: from
    ``DECODE_OFF_LOOP_BYTES`` on, the frame's decode, mapping and validation on a decode thread
    (below it on the event loop); from ``OFF_LOOP_BYTES`` on, the resize there too (below it with
    the model's inputs, on the engine's thread)."""
    decoded_off = frame_bytes >= DECODE_OFF_LOOP_BYTES
    resized_off = frame_bytes >= OFF_LOOP_BYTES
    return {
        "client pack": "the robot",
        "frame decode": "decode thread" if decoded_off else "event loop",
        "preset mapping": "decode thread" if decoded_off else "event loop",
        "validation": "decode thread" if decoded_off else "event loop",
        "resize": "decode thread" if resized_off else "engine thread",
        "model inputs": "engine thread",
        "model": "engine thread",
    }


# ---------------------------------------------------------------------------------------------
# Output


def plot(results: Mapping[str, Mapping[int, Mapping[str, float]]], path: Path, title: str) -> None:
    """Throughput and p50 / p99 against robots, one line per server."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rate, ax_lat) = plt.subplots(1, 2, figsize=(11, 4))
    for name, by_n in results.items():
        ns = sorted(by_n)
        ax_rate.plot(ns, [by_n[n]["calls_per_s"] for n in ns], marker="o", label=name)
        line = ax_lat.plot(ns, [by_n[n]["p50_ms"] for n in ns], marker="o", label=f"{name} p50")[0]
        ax_lat.plot(
            ns,
            [by_n[n]["p99_ms"] for n in ns],
            marker="x",
            ls="--",
            color=line.get_color(),
            label=f"{name} p99",
        )
    ax_rate.set(xlabel="concurrent robots", ylabel="calls / s", title="throughput")
    ax_lat.set(xlabel="concurrent robots", ylabel="round trip ms", title="latency", yscale="log")
    for ax in (ax_rate, ax_lat):
        ax.set_xticks(sorted({n for by_n in results.values() for n in by_n}))
        ax.grid(alpha=0.3)
    ax_rate.legend(fontsize=8)
    ax_lat.legend(fontsize=7, ncol=2)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _stage_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Stages down, sizes across: each cell the stage's median ms and where t2mem runs it."""
    sizes = " | ".join(f"{r['size']}: ms (where t2mem runs it)" for r in rows)
    mib = " | ".join(f"{r['frame_mib']:.2f} MiB" for r in rows)
    lines = [f"| stage | {sizes} |", "|---|" + "---:|" * len(rows), f"| frame | {mib} |"]
    for stage in STAGES:
        cells = [f"{r[stage]:.2f} ({stage_where(r['frame_bytes'])[stage]})" for r in rows]
        lines.append(f"| {stage} | {' | '.join(cells)} |")
    return "\n".join(lines)


def _health_table(hz: Mapping[str, Mapping[int, Mapping[str, float]]]) -> str:
    lines = [
        "| server | robots | /healthz answers | p50 ms | p99 ms | max ms |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, by_n in hz.items():
        for n, h in sorted(by_n.items()):
            lines.append(
                f"| {name} | {n} | {h['probes']} | {h['p50_ms']:.1f} | {h['p99_ms']:.1f} "
                f"| {h['max_ms']:.1f} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.bench_peers", description=__doc__.splitlines()[0]
    )
    p.add_argument("--ckpt", type=Path, default=DEFAULT_CKPT, help="checkpoint (default: the bundled one)")
    p.add_argument("--variant", choices=sorted(VARIANTS), default="default", help="sizes of the run")
    p.add_argument("--robots", type=int, nargs="+", help="robot counts (default: the variant's)")
    p.add_argument("--rounds", type=int, help="alternating rounds (default: the variant's)")
    p.add_argument("--calls", type=int, help="timed calls per block, shared by its robots")
    p.add_argument("--lone-slices", type=int, help="blocks a 1-robot block is cut into (1: none)")
    p.add_argument("--no-droid", action="store_true", help="skip the DROID-sized requests")
    p.add_argument("--out", type=Path, default=Path("out/peers"), help="where tables and the plot go")
    args = p.parse_args(argv)
    cfg = VARIANTS[args.variant]
    overrides = {
        "robots": tuple(args.robots) if args.robots else None,
        "rounds": args.rounds,
        "calls": args.calls,
        "lone_slices": args.lone_slices,
    }
    cfg = dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    args.out.mkdir(parents=True, exist_ok=True)
    machine = {"cpu": cpu_name(), "load_at_start": format_load(load_average())}
    print(f"CPU: {machine['cpu']}\nload average at start: {machine['load_at_start']}", flush=True)
    width, height = cfg.image
    lines = [*MODES["writes off"], *MODES["memory on"]]
    with serving(args.ckpt, "libero", cfg.threads) as served:
        results, _ = sweep(served, cfg, "libero", cfg.image, cfg.robots, cfg.calls, lines)
        act_threads = served.act_threads()
        loops = denoise_loops(served.logs)
    report: dict[str, Any] = {
        "machine": machine,
        "config": dataclasses.asdict(cfg),
        "checkpoint": str(args.ckpt),
        "act_threads": act_threads,
        "denoise_loops": loops,
    }
    rows = table_rows(results, PEER)
    report["load"] = {
        "rows": rows,
        "targets": targets(results, T2MEM_WS, PEER) + targets(results, T2MEM_GRPC, PEER),
    }
    memory_cost = {
        f"{server} {n} robots": compare(results[f"{server} +mem"][n], results[server][n])
        for server in (T2MEM_WS, T2MEM_GRPC)
        for n in cfg.robots
    }
    report["load"]["memory_cost"] = memory_cost
    text = [
        f"# make bench-peers\n\nCPU: {machine['cpu']}; load average at start {machine['load_at_start']}.\n",
        f"LIBERO frames, two {width}x{height} uint8 cameras; {cfg.rounds} alternating rounds; torch threads "
        f"{cfg.threads}; robots send back to back.\n",
        markdown_table(rows, PEER),
        "",
        *[f"- {line}" for line in report["load"]["targets"]],
        "- memory on / writes off (t2mem's own, same rounds): "
        + "; ".join(
            f"{k}: p50 {v['p50']:.2f}x, calls/s {v['throughput']:.2f}x" for k, v in memory_cost.items()
        ),
        "- torch threads of the Act batches, each size class's choices in order (rows: threads): "
        + act_threads_line(act_threads),
        "- denoise loops: " + "; ".join(f"{name} {loop}" for name, loop in loops.items()),
    ]
    plot(
        results, args.out / "peers.png", f"{machine['cpu']}; load average at start {machine['load_at_start']}"
    )
    print("\n".join(text[1:]), flush=True)
    if not args.no_droid:
        droid_text = droid(args.ckpt, cfg, report)
        text += ["", *droid_text]
        print("\n".join(droid_text), flush=True)
    report["machine"]["load_at_end"] = format_load(load_average())
    text.append(f"\nload average at end: {report['machine']['load_at_end']}")
    (args.out / "peers.md").write_text("\n".join(text) + "\n")
    (args.out / "peers.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    print(
        f"load average at end: {report['machine']['load_at_end']}\n"
        f"wrote {args.out}/peers.md, peers.json, peers.png"
    )


def droid(ckpt: Path, cfg: PeersConfig, report: dict[str, Any]) -> list[str]:
    """The DROID-sized section: round trips and /healthz per size, and the stage costs."""
    lines = [(PEER, PEER, False), (T2MEM_WS, T2MEM_WS, False)]
    text = ["## DROID-sized requests (writes off)", ""]
    report["droid"] = {}
    with serving(ckpt, "droid", cfg.threads) as served:
        for size in cfg.droid_sizes:
            results, hz = sweep(
                served, cfg, "droid", size, cfg.droid_robots, cfg.droid_calls, lines, health=True
            )
            key = f"{size[0]}x{size[1]}"
            rows = table_rows(results, PEER)
            report["droid"][key] = {"rows": rows, "healthz": hz}
            text += [f"### two cameras {key}", "", markdown_table(rows, PEER), "", _health_table(hz), ""]
    stages = stage_costs(ckpt, cfg.droid_sizes, cfg.threads, cfg.stage_repeats)
    report["droid"]["stages"] = stages
    text += ["### where one request's time goes (medians in one process)", "", _stage_table(stages)]
    return text


if __name__ == "__main__":
    main()
