"""Serving benchmark: ``make bench-server`` (``python -m t2mem_loadtest.bench_server``).

Two ``t2mem-serve`` processes of the same checkpoint on loopback: batching on
(``--max-batch 16``) and off (``--max-batch 1``). Every request is an Act with its scheduled
write and a two-camera 224x224 uint8 observation (resized by the model to its input size).

* Server overhead, gRPC and HTTP (batching-on server, one episode, sequential requests spaced
  like a robot executing its chunk so each write lands before the next call): the client's
  round-trip time minus the model compute the reply reports (prepare + prefix + interface +
  denoise). p50 and p99, with the median of each part. The round trip is the encoded request's,
  bytes in and bytes out, as the echoes' are: the client encodes the request before it and
  decodes the reply after it.
  Beside it, floors: the round trip of a Metadata call (no payload, no model), and that of the
  same Act request through a bare ``grpc.aio`` echo server with no t2mem code
  (``t2mem_loadtest.bench_floor``): what any Python gRPC server pays for it on the machine. And
  the same floors for HTTP: a bare uvicorn echo app receiving the same msgpack body. A third
  floor of each front-end is an echo that first computes as long as the Act's median compute on
  a worker thread, with the servers' torch threads (``--compute-ms``, ``--threads``): what
  waking from a compute costs any server, t2mem code or not.
  The echoes' requests alternate with the front-end's in blocks (``alternating_blocks``: the same spacing
  within a block, its first calls left out as warm-up), so a ratio compares round trips taken
  under the same load.
* Memory under a flood: 32 concurrent Acts of ~14 MiB each (two 1920x1216 images) against a
  fresh server with a 64 MiB in-flight byte budget and one with an unbounded budget: the servers'
  peak RSS (VmHWM) and how many requests were refused as overloaded.
* Throughput at 1, 4 and 16 concurrent episodes (each sends its next Act as soon as the previous
  reply arrives), batching off and on, alternating between the two servers run by run (medians),
  and their ratio; the mean batch size from /metrics.

* ``--versus PYTHON``: instead of the above, the server overhead of this checkout's server against
  the server of the checkout whose environment PYTHON is (e.g. ``/path/to/other/.venv/bin/python``;
  same checkpoint, flags and machine), gRPC then HTTP, their Acts in alternating blocks: a change's
  before and after measured side by side, with their p50 and p99 ratios.
* ``--versus-record``: the same, this checkout's server recording every episode
  (``--record`` into a temporary directory) against one not recording; each episode is restarted
  every ``--record-every`` Acts (between timed calls, on both servers), so the recorder commits
  episodes while the Acts are timed. Printed beside: what the recorder wrote and dropped.

Targets: the server's time outside compute (its ``total_ms`` less the model's stages: queue,
decode, in server) <= 5% of the Act's round trip at p50, printed beside the echo floors; batching
at 16 episodes >= 1.5x batching off. (The earlier target, gRPC overhead <= 1.5x the bare echo,
is left: an echo that only computes on a worker thread already costs about that much; t2mem
against the servers robots would use instead is ``make bench-peers``.)
Figures depend on the machine's load: the script prints the load average beside them.
``--device auto|cpu|cuda`` goes to every server (``cuda`` without a CUDA device fails first);
``--scale reference`` serves a random checkpoint of that config (``t2mem_loadtest.scale``).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import statistics
import time
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np

from t2mem.config import names
from t2mem.runtime import require_device, resolve_device
from t2mem_client.local_server import LocalServer
from t2mem_client.transports import GRPC_OPTIONS
from t2mem_loadtest.bench_floor import grpc_echo, http_echo, percentiles, round_trip
from t2mem_loadtest.bench_train import cpu_name
from t2mem_loadtest.scale import scale_checkpoint
from t2mem_protos import t2mem_pb2 as pb
from t2mem_protos import t2mem_pb2_grpc as pb_grpc
from t2mem_protos import wire
from t2mem_server.cli import default_threads

IMAGE_SIZE = 224
MODEL_STAGES = ("prepare_ms", "prefix_ms", "interface_ms", "denoise_ms", "write_ms")
CONCURRENCY = (1, 4, 16)
ACT_METHOD = f"/{pb.DESCRIPTOR.services_by_name['PolicyService'].full_name}/Act"
BLOCKS = 5  # the overhead's requests and its floors' alternate in this many blocks each (--blocks)


# Flags every server of the run gets (``--device``), set by ``main`` from its options.
SERVER_FLAGS: list[str] = []


def serving(ckpt: Path | None, threads: int, *extra: str, python: str | None = None) -> LocalServer:
    """A local ``t2mem-serve`` on free ports (``t2mem_client.local_server``), stopped on exit;
    ``python``: another checkout's environment (default: this one)."""
    flags = [*SERVER_FLAGS, *extra, *(["--threads", str(threads)] if threads else [])]
    return LocalServer.start(ckpt, flags, timeout_s=600.0, python=python)


def observation(meta: pb.MetadataResponse, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "images": {
            c.name: rng.integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8) for c in meta.cameras
        },
        "state": rng.normal(size=meta.proprio_dim).astype(np.float32),
        "prompt": "pick up the red cube",
    }


class SyncGrpcEpisode:
    """A robot-style client: blocking calls from one thread. ``encode`` / ``send`` / ``decode``
    split an Act so that only ``send``, encoded bytes in and bytes out, is timed, as the echoes'."""

    def __init__(self, channel: grpc.Channel, episode_id: str, obs: dict) -> None:
        self.stub, self.episode_id, self.step = pb_grpc.PolicyServiceStub(channel), episode_id, 0
        self._act = channel.unary_unary(ACT_METHOD)  # bytes in, bytes out
        self.request = pb.ActRequest(episode_id=episode_id, write=True)
        wire.observation_to_proto(obs, self.request.observation)

    def reset(self) -> None:
        self.stub.Reset(pb.ResetRequest(episode_id=self.episode_id))
        self.step = 0

    def encode(self) -> bytes:
        self.request.step = self.step
        return self.request.SerializeToString()

    def send(self, request: bytes) -> bytes:
        return self._act(request)

    def decode(self, reply: bytes) -> dict[str, float]:
        """The reply's timings (ms); the episode moves to its next step."""
        self.step += 1
        self.reply_bytes = len(reply)
        timings = pb.ActResponse.FromString(reply).timings
        return {f.name: getattr(timings, f.name) for f in pb.Timings.DESCRIPTOR.fields}


class SyncHttpEpisode:
    """The HTTP client's Act in the same three parts: msgpack body, POST, reply's timings."""

    def __init__(self, http: httpx.Client, episode_id: str, obs: dict) -> None:
        self.http, self.episode_id, self.step, self.obs = http, episode_id, 0, obs

    def reset(self) -> None:
        self.http.post("/v1/reset", json={"episode_id": self.episode_id}).raise_for_status()
        self.step = 0

    def encode(self) -> bytes:
        return wire.packb(
            {"episode_id": self.episode_id, "step": self.step, "observation": self.obs, "write": True}
        )

    def send(self, request: bytes) -> bytes:
        r = self.http.post("/v1/act", content=request, headers={"content-type": "application/msgpack"})
        r.raise_for_status()
        return r.content

    def decode(self, reply: bytes) -> dict[str, float]:
        self.step += 1
        self.reply_bytes = len(reply)
        return wire.unpackb(reply)["timings"]


class GrpcEpisode:
    def __init__(self, stub: pb_grpc.PolicyServiceStub, episode_id: str, obs: dict) -> None:
        self.stub, self.episode_id, self.step = stub, episode_id, 0
        self.request = pb.ActRequest(episode_id=episode_id, write=True)
        wire.observation_to_proto(obs, self.request.observation)

    async def reset(self) -> None:
        await self.stub.Reset(pb.ResetRequest(episode_id=self.episode_id))
        self.step = 0

    async def act(self) -> dict[str, float]:
        self.request.step = self.step
        reply = await self.stub.Act(self.request)
        self.step += 1
        return {f.name: getattr(reply.timings, f.name) for f in pb.Timings.DESCRIPTOR.fields}


def act_row(episode: SyncGrpcEpisode | SyncHttpEpisode) -> dict[str, float]:
    """One Act's round trip, less the model compute its reply reports, and the reply's parts (ms).

    The round trip is the encoded request's, bytes in and bytes out, as the echoes' is: encoding the
    request and decoding the reply are the client's, outside it."""
    request = episode.encode()
    started = time.perf_counter()
    reply = episode.send(request)
    rtt = (time.perf_counter() - started) * 1e3
    t = episode.decode(reply)
    compute = sum(t[k] for k in MODEL_STAGES)
    return {
        "overhead": rtt - compute,
        "compute": compute,
        "prepare": t["prepare_ms"],
        "queue": t["queue_ms"],
        "decode": t["decode_ms"],
        "in_server": t["total_ms"] - compute - t["queue_ms"] - t["decode_ms"],
        "server_outside": t["total_ms"] - compute,  # the server's own time: queue, decode, in server
        "outside": rtt - t["total_ms"],
        "rtt": rtt,
    }


def _spaced_compute(episode: SyncGrpcEpisode, acts: int, gap_s: float) -> list[float]:
    """The model compute (ms) of ``acts`` Acts, ``gap_s`` after each."""
    out = []
    for _ in range(acts):
        out.append(act_row(episode)["compute"])
        time.sleep(gap_s)
    return out


def overhead_figures(rows: list[dict[str, float]]) -> dict[str, float]:
    """Medians of every part, and the overhead's p50 / p99."""
    out = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {**out, **percentiles([r["overhead"] for r in rows])}


def outside_compute_share(figures: Mapping[str, float]) -> dict[str, float]:
    """The server's time outside compute (``total_ms`` - model compute, median) and the whole
    overhead (round trip - compute, p50), each as a share of the Act's median round trip."""
    rtt = figures["rtt"]
    return {"server": figures["server_outside"] / rtt, "overhead": figures["p50"] / rtt}


def alternating_blocks(
    samplers: Mapping[str, Callable[[], Any]], requests: int, warmup: int, gap_s: float, blocks: int = BLOCKS
) -> dict[str, list[Any]]:
    """``requests`` results of each sampler, taken in ``blocks`` alternating blocks: each block calls
    one sampler ``warmup`` times (left out: the first calls after the others' block) and then its
    share of ``requests``, ``gap_s`` after each call. A server keeps its spacing, and every figure
    comes from the same minutes of the machine's load."""
    out: dict[str, list[Any]] = {name: [] for name in samplers}
    for block in range(blocks):
        share = requests // blocks + (1 if block < requests % blocks else 0)
        for name, sample in samplers.items():
            for i in range(warmup + share):
                value = sample()
                if i >= warmup:
                    out[name].append(value)
                time.sleep(gap_s)
    return out


async def throughput(
    server: LocalServer, meta: pb.MetadataResponse, episodes: int, acts_each: int
) -> tuple[float, float]:
    """Acts per second with ``episodes`` concurrent episodes, and the mean batch size the server ran."""
    async with grpc.aio.insecure_channel(server.grpc_address) as channel:
        stub = pb_grpc.PolicyServiceStub(channel)
        eps = [GrpcEpisode(stub, f"tp-{episodes}-{i}", observation(meta, i)) for i in range(episodes)]
        for e in eps:
            await e.reset()
        await asyncio.gather(*(e.act() for e in eps))  # warm-up round
        batches0, rows0 = _batch_counters(server)

        async def loop(e: GrpcEpisode) -> None:
            for _ in range(acts_each):
                await e.act()

        started = time.perf_counter()
        await asyncio.gather(*(loop(e) for e in eps))
        elapsed = time.perf_counter() - started
        batches, rows = _batch_counters(server)
        for e in eps:
            await stub.End(pb.EndRequest(episode_id=e.episode_id))
    return episodes * acts_each / elapsed, (rows - rows0) / max(1.0, batches - batches0)


def _batch_counters(server: LocalServer) -> tuple[float, float]:
    text = httpx.get(f"{server.http_address}/metrics").text
    values = {}
    for name in ("t2mem_batch_size_count", "t2mem_batch_size_sum"):
        m = re.search(rf"^{name} (\S+)$", text, re.MULTILINE)
        values[name] = float(m.group(1)) if m else 0.0
    return values["t2mem_batch_size_count"], values["t2mem_batch_size_sum"]


async def _metadata(server: LocalServer) -> pb.MetadataResponse:
    async with grpc.aio.insecure_channel(server.grpc_address) as channel:
        return await pb_grpc.PolicyServiceStub(channel).Metadata(pb.MetadataRequest())


def _overheads(
    server: LocalServer, meta: pb.MetadataResponse, args: argparse.Namespace
) -> tuple[dict[str, dict], dict[str, dict[str, float]]]:
    """Overhead figures per front-end, and the bare echo floors (gRPC, HTTP) for the same request,
    each front-end's requests in blocks alternating with its floors' (``alternating_blocks``)."""
    obs = observation(meta, 0)
    threads = args.threads or default_threads()  # the server's torch threads, for the compute echo
    gap_s = args.gap_ms / 1e3
    block_warmup = max(1, args.warmup // args.blocks)  # the warm-up calls of each block
    with grpc.insecure_channel(server.grpc_address, options=list(GRPC_OPTIONS)) as channel:
        episode = SyncGrpcEpisode(channel, "overhead-grpc", obs)
        episode.reset()
        # the compute echoes' compute: the median of warm-up Acts spaced as the timed ones are (sent
        # back to back, warm-up Acts computed far longer than the timed ones: 140 against 94 ms)
        compute_ms = statistics.median(_spaced_compute(episode, max(args.warmup, 3), gap_s))
        episode.reset()
        request = episode.encode()
        reply_bytes = episode.reply_bytes
        with (
            grpc_echo(request, reply_bytes) as bare_echo,
            grpc_echo(request, reply_bytes, compute_ms=compute_ms, threads=threads) as compute_echo,
        ):
            got = alternating_blocks(
                {
                    "grpc": lambda: act_row(episode),
                    "bare": lambda: round_trip(bare_echo),
                    "compute": lambda: round_trip(compute_echo),
                },
                args.requests,
                block_warmup,
                gap_s,
                args.blocks,
            )
    over = {"grpc": overhead_figures(got["grpc"])}
    # each compute echo's figures with the compute it ran (the gRPC warm-up's median, for both)
    bare = {
        "grpc": percentiles(got["bare"]),
        "grpc-compute": {**percentiles(got["compute"]), "compute_ms": compute_ms},
    }
    with httpx.Client(base_url=server.http_address) as http:
        episode = SyncHttpEpisode(http, "overhead-http", obs)
        episode.reset()
        act_row(episode)  # the reply's size, for the echo's
        episode.reset()
        body = wire.packb({"episode_id": "floor", "step": 0, "observation": obs, "write": True})
        with (
            http_echo(body, episode.reply_bytes) as echo,
            http_echo(body, episode.reply_bytes, compute_ms=compute_ms, threads=threads) as compute_echo,
        ):
            got = alternating_blocks(
                {
                    "http": lambda: act_row(episode),
                    "bare": lambda: round_trip(echo),
                    "compute": lambda: round_trip(compute_echo),
                },
                args.requests,
                block_warmup,
                gap_s,
                args.blocks,
            )
    over["http"] = overhead_figures(got["http"])
    bare["http"] = percentiles(got["bare"])
    bare["http-compute"] = {**percentiles(got["compute"]), "compute_ms": compute_ms}
    return over, bare


def restarting(
    episode: SyncGrpcEpisode | SyncHttpEpisode, every: int | None
) -> Callable[[], dict[str, float]]:
    """A sampler of ``act_row(episode)`` that resets the episode (untimed) every ``every`` Acts."""
    count = [0]

    def sample() -> dict[str, float]:
        if every and count[0] and count[0] % every == 0:
            episode.reset()
        count[0] += 1
        return act_row(episode)

    return sample


def versus_overheads(
    servers: Mapping[str, LocalServer],
    meta: pb.MetadataResponse,
    args: argparse.Namespace,
    restart_every: int | None = None,
) -> dict[str, dict[str, dict[str, float]]]:
    """Overhead figures per front-end and server: each server's Acts in blocks alternating with
    the others' (``alternating_blocks``), one episode per server, the same request and spacing
    (restarted every ``restart_every`` Acts, if given)."""
    obs = observation(meta, 0)
    gap_s, block_warmup = args.gap_ms / 1e3, max(1, args.warmup // args.blocks)
    out = {}
    with ExitStack() as stack:
        episodes: dict[str, dict[str, SyncGrpcEpisode | SyncHttpEpisode]] = {"grpc": {}, "http": {}}
        for name, server in servers.items():
            channel = stack.enter_context(
                grpc.insecure_channel(server.grpc_address, options=list(GRPC_OPTIONS))
            )
            http = stack.enter_context(httpx.Client(base_url=server.http_address))
            episodes["grpc"][name] = SyncGrpcEpisode(channel, f"versus-grpc-{name}", obs)
            episodes["http"][name] = SyncHttpEpisode(http, f"versus-http-{name}", obs)
        for frontend, eps in episodes.items():
            for episode in eps.values():
                episode.reset()
            samplers = {name: restarting(e, restart_every) for name, e in eps.items()}
            got = alternating_blocks(samplers, args.requests, block_warmup, gap_s, args.blocks)
            out[frontend] = {name: overhead_figures(rows) for name, rows in got.items()}
    return out


def versus(args: argparse.Namespace) -> None:
    """``--versus PYTHON``: this checkout's server overhead beside the other checkout's."""
    print(f"CPU: {cpu_name()}; load average at start: {os.getloadavg()[0]:.2f}")
    with (
        serving(args.ckpt, args.threads, "--max-batch", "16") as this,
        serving(args.ckpt, args.threads, "--max-batch", "16", python=args.versus) as other,
    ):
        meta = asyncio.run(_metadata(this))
        figures = versus_overheads({"this": this, "versus": other}, meta, args)
    print(
        f"Server overhead per Act (round trip - model compute), this checkout ({Path(__file__).parents[1]}) "
        f"vs the server of {args.versus}; {args.requests} requests each, {args.gap_ms:g} ms apart, in "
        f"{args.blocks} alternating blocks; medians of the parts:"
    )
    print_versus(figures, "this", "versus")
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


def versus_record(args: argparse.Namespace) -> None:
    """``--versus-record``: a recording server's overhead beside a server that does not record."""
    import tempfile

    print(f"CPU: {cpu_name()}; load average at start: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="t2mem-bench-record-") as tmp:
        record = ["--record", str(Path(tmp) / "recorded")]
        with (
            serving(args.ckpt, args.threads, "--max-batch", "16", *record) as recording,
            serving(args.ckpt, args.threads, "--max-batch", "16") as plain,
        ):
            meta = asyncio.run(_metadata(recording))
            figures = versus_overheads({"record": recording, "off": plain}, meta, args, args.record_every)
            metrics = httpx.get(f"{recording.http_address}/metrics").text
        print(
            f"Server overhead per Act (round trip - model compute), recording on (--record) vs off; "
            f"{args.requests} requests each, {args.gap_ms:g} ms apart, in {args.blocks} alternating blocks, "
            f"episodes restarted every {args.record_every} Acts; medians of the parts:"
        )
        print_versus(figures, "record", "off")
        print("recorder: " + ", ".join(f"{k} {v:g}" for k, v in _record_counts(metrics).items()))
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


def _record_counts(metrics: str) -> dict[str, float]:
    """The recorder's counters in a /metrics text (episodes by outcome, dropped calls, bytes)."""
    out = {}
    for line in metrics.splitlines():
        if line.startswith(
            ("t2mem_record_episodes_total", "t2mem_record_dropped_calls_total", "t2mem_record_bytes")
        ):
            name, value = line.rsplit(" ", 1)
            out[name.removeprefix("t2mem_record_")] = float(value)
    return out


def print_versus(figures: Mapping[str, Mapping[str, Mapping[str, float]]], a: str, b: str) -> None:
    """The versus table: per front-end and server the overhead's p50 / p99 and the parts, then a / b."""
    header = (
        f"{'front-end':<10}{'server':<8}{'p50 ms':>8}{'p99 ms':>8} | {'round trip':>10}{'compute':>9}"
        f"{'queue':>7}{'decode':>8}{'in server':>10}{'wire+client':>12}"
    )
    print(header)
    print("-" * len(header))
    for frontend, by_server in figures.items():
        for name, o in by_server.items():
            print(
                f"{frontend:<10}{name:<8}{o['p50']:>8.2f}{o['p99']:>8.2f} | "
                f"{o['rtt']:>10.2f}{o['compute']:>9.2f}{o['queue']:>7.2f}{o['decode']:>8.2f}{o['in_server']:>10.2f}{o['outside']:>12.2f}"
            )
    for frontend, by_server in figures.items():
        x, y = by_server[a], by_server[b]
        p50, p99 = x["p50"] / y["p50"], x["p99"] / y["p99"]
        rtt = x["rtt"] / y["rtt"]
        print(
            f"{frontend}: {a} / {b} overhead p50 {p50:.2f}x, p99 {p99:.2f}x; round trip (median) {rtt:.2f}x"
        )


FLOOD_REQUESTS = 32
FLOOD_IMAGE = (1216, 1920)  # two cameras of this size: ~14 MiB of request


def _peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def flood(args: argparse.Namespace, budget_mb: float) -> dict[str, float]:
    """Peak RSS of a fresh server under ``FLOOD_REQUESTS`` concurrent ~14 MiB Acts, and the outcomes."""
    with serving(args.ckpt, args.threads, "--max-inflight-mb", f"{budget_mb:g}") as server:
        meta = asyncio.run(_metadata(server))
        rng = np.random.default_rng(0)
        big = {
            "images": {c.name: rng.integers(0, 256, (*FLOOD_IMAGE, 3), dtype=np.uint8) for c in meta.cameras},
            "state": np.zeros(meta.proprio_dim, np.float32),
            "prompt": "pick",
        }
        before = _peak_rss_mib(server.process.pid)

        async def one(i: int, stub: pb_grpc.PolicyServiceStub) -> str:
            await stub.Reset(pb.ResetRequest(episode_id=f"flood-{i}"))
            req = pb.ActRequest(episode_id=f"flood-{i}", step=0)
            wire.observation_to_proto(big, req.observation)
            try:
                await stub.Act(req, timeout=300)
                return "ok"
            except grpc.aio.AioRpcError as err:
                return dict(err.trailing_metadata() or ()).get("t2mem-error-code", err.code().name)

        async def run() -> list[str]:
            options = [("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)]
            async with grpc.aio.insecure_channel(server.grpc_address, options=options) as channel:
                stub = pb_grpc.PolicyServiceStub(channel)
                return await asyncio.gather(*(one(i, stub) for i in range(FLOOD_REQUESTS)))

        outcomes = asyncio.run(run())
        return {
            "request_mib": sum(a.nbytes for a in big["images"].values()) / 2**20,
            "before": before,
            "peak": _peak_rss_mib(server.process.pid),
            "ok": outcomes.count("ok"),
            "overloaded": outcomes.count("overloaded"),
            "other": len(outcomes) - outcomes.count("ok") - outcomes.count("overloaded"),
        }


def floor(server: LocalServer, requests: int, gap_s: float) -> dict[str, float]:
    """p50 round trip of Metadata (no model, no payload) with the same spacing: the loopback and
    wake-up cost every call pays on this machine, whatever the server does."""
    out = {}
    with grpc.insecure_channel(server.grpc_address) as channel:
        stub = pb_grpc.PolicyServiceStub(channel)
        out["grpc"] = _timed(lambda: stub.Metadata(pb.MetadataRequest()), requests, gap_s)
    with httpx.Client(base_url=server.http_address) as http:
        out["http"] = _timed(lambda: http.get("/v1/metadata").raise_for_status(), requests, gap_s)
    return out


def _timed(fn, requests: int, gap_s: float) -> float:
    times = []
    for _ in range(requests):
        started = time.perf_counter()
        fn()
        times.append((time.perf_counter() - started) * 1e3)
        time.sleep(gap_s)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.bench_server", description=__doc__.splitlines()[0]
    )
    p.add_argument("--ckpt", type=Path, help="checkpoint directory (default: the bundled one)")
    p.add_argument(
        "--threads", type=int, default=1, help="torch threads of the servers (0: the server's default)"
    )
    p.add_argument(
        "--requests",
        type=int,
        default=500,
        help="timed sequential requests per front-end (p99: the 6th-slowest of 500; of 150, the 2nd)",
    )
    p.add_argument("--warmup", type=int, default=10, help="warm-up requests, spread over the blocks")
    p.add_argument(
        "--blocks",
        type=int,
        default=BLOCKS,
        help="alternating blocks of the overhead's requests",
    )
    p.add_argument("--gap-ms", type=float, default=20.0, help="pause between sequential requests")
    p.add_argument(
        "--acts-each", type=int, default=6, help="Acts per episode in a throughput run (>= 24 in all)"
    )
    p.add_argument("--repeats", type=int, default=3, help="throughput runs per setting, alternating (median)")
    p.add_argument("--flood-budget-mb", type=float, default=64.0, help="in-flight budget of the flood run")
    p.add_argument("--no-flood", action="store_true", help="skip the memory-under-flood runs")
    p.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), help="the servers' --device (default: theirs)"
    )
    p.add_argument(
        "--scale", choices=names(), help="serve a random checkpoint of this config (t2mem_loadtest.scale)"
    )
    p.add_argument(
        "--dtype", choices=("bfloat16", "float32"), default="bfloat16", help="weights of --scale's"
    )
    p.add_argument(
        "--ckpt-root", type=Path, default=Path("out/ckpt"), help="where --scale's checkpoint is kept"
    )
    p.add_argument(
        "--versus",
        metavar="PYTHON",
        help="only the server overhead, against the server of the checkout whose environment this "
        "interpreter is (a before/after in alternating blocks)",
    )
    p.add_argument(
        "--versus-record",
        action="store_true",
        help="only the server overhead, recording on (--record) vs off, in alternating blocks",
    )
    p.add_argument("--record-every", type=int, default=32, help="--versus-record: Acts per recorded episode")
    args = p.parse_args(argv)
    if args.blocks < 1:
        p.error(f"--blocks: expected an integer >= 1, got {args.blocks}")
    if args.scale is not None and args.ckpt is not None:
        p.error("--scale and --ckpt: expected one of them, got both")
    if (why := require_device(args.device)) is not None:
        p.error(why)
    SERVER_FLAGS[:] = ["--device", args.device] if args.device else []
    if args.scale is not None:
        device = resolve_device(args.device)
        args.ckpt = scale_checkpoint(args.scale, args.ckpt_root, device=device, dtype=args.dtype)

    if args.versus is not None:
        versus(args)
        return
    if args.versus_record:
        versus_record(args)
        return
    print(f"load average at start: {os.getloadavg()[0]:.2f} (machine: {os.cpu_count()} CPUs)")
    runs: dict[tuple[int, str], list[tuple[float, float]]] = {}
    with (
        serving(args.ckpt, args.threads, "--max-batch", "16") as on,
        serving(args.ckpt, args.threads, "--max-batch", "1") as off,
    ):
        meta = asyncio.run(_metadata(on))
        cams = ", ".join(c.name for c in meta.cameras)
        print(
            f"model {meta.model_name!r}; {len(meta.cameras)} cameras ({cams}) "
            f"{IMAGE_SIZE}x{IMAGE_SIZE} uint8 "
            f"(model input {meta.cameras[0].height}^2); server torch threads {args.threads}"
        )
        print()
        over, bare = _overheads(on, meta, args)
        base = floor(on, args.requests // 2, args.gap_ms / 1e3)
        for _ in range(args.repeats):
            for n in CONCURRENCY:
                for name, server in (("off", off), ("on", on)):
                    result = asyncio.run(throughput(server, meta, n, max(args.acts_each, 24 // n)))
                    runs.setdefault((n, name), []).append(result)
    tp = {
        key: (statistics.median(r[0] for r in v), statistics.median(r[1] for r in v))
        for key, v in runs.items()
    }

    print(
        f"Server overhead per Act = round trip (encoded request to reply bytes) - model compute "
        f"(prepare+prefix+interface+denoise); "
        f"{args.requests} sequential requests, {args.gap_ms:g} ms apart; medians of the parts:"
    )
    header = (
        f"{'front-end':<10}{'p50 ms':>8}{'p99 ms':>8} | {'round trip':>10}{'compute':>9}{'(prepare)':>10}"
        f"{'queue':>7}{'decode':>8}{'in server':>10}{'wire+client':>12}{'floor':>7}"
    )
    print(header)
    print("-" * len(header))
    for name, o in over.items():
        print(
            f"{name:<10}{o['p50']:>8.2f}{o['p99']:>8.2f} | {o['rtt']:>10.2f}{o['compute']:>9.2f}"
            f"{o['prepare']:>10.2f}{o['queue']:>7.2f}{o['decode']:>8.2f}{o['in_server']:>10.2f}"
            f"{o['outside']:>12.2f}{base[name]:>7.2f}"
        )
    print("(floor: p50 round trip of Metadata with the same spacing - no payload, no model)")
    for name, what in (("grpc", "grpc.aio"), ("http", "uvicorn")):
        b, o = bare[name], over[name]
        print(
            f"bare {what} echo of the same Act request "
            "(t2mem_loadtest.bench_floor: no t2mem code, blocks alternating with the Acts'): "
            f"p50 {b['p50']:.2f} ms, p99 {b['p99']:.2f} ms; overhead / echo: "
            f"p50 {o['p50'] / b['p50']:.2f}x, p99 {o['p99'] / b['p99']:.2f}x"
        )
    for name, o in over.items():
        share = outside_compute_share(o)
        print(
            f"{name}: the server's time outside compute (queue + decode + in server) p50 "
            f"{o['server_outside']:.2f} ms = {100 * share['server']:.1f}% of the Act's p50 round trip "
            f"{o['rtt']:.2f} ms (target <= 5%); the whole overhead (round trip - compute) "
            f"{100 * share['overhead']:.1f}%"
        )
    for name, what in (("grpc", "grpc.aio"), ("http", "uvicorn")):
        b, o, e = bare[f"{name}-compute"], over[name], bare[name]
        print(
            f"{what} echo that first computes {b['compute_ms']:.0f} ms on a worker thread (the Act's median "
            f"compute; no t2mem code): p50 {b['p50']:.2f} ms, p99 {b['p99']:.2f} ms beyond the compute "
            f"({b['p50'] / e['p50']:.2f}x / {b['p99'] / e['p99']:.2f}x the bare echo); "
            f"overhead / it: p50 {o['p50'] / b['p50']:.2f}x, p99 {o['p99'] / b['p99']:.2f}x"
        )
    print()
    print(
        f"Throughput (Acts with their writes per second, gRPC; each episode sends back to back; "
        f"median of {args.repeats} alternating runs):"
    )
    header = f"{'episodes':>8}{'batching off':>14}{'batching on':>13}{'ratio':>8}{'mean batch (on)':>17}"
    print(header)
    print("-" * len(header))
    for n in CONCURRENCY:
        (off_rate, _), (on_rate, batch) = tp[(n, "off")], tp[(n, "on")]
        print(f"{n:>8}{off_rate:>14.1f}{on_rate:>13.1f}{on_rate / off_rate:>7.2f}x{batch:>17.1f}")
    print()
    if not args.no_flood:
        print(
            f"Memory under a flood of {FLOOD_REQUESTS} concurrent Acts of two "
            f"{FLOOD_IMAGE[0]}x{FLOOD_IMAGE[1]} images (fresh servers, gRPC):"
        )
        header = (
            f"{'in-flight budget':>18}{'request MiB':>13}{'RSS before':>12}{'peak RSS':>10}{'ok':>5}"
            f"{'overloaded':>12}{'other':>7}"
        )
        print(header)
        print("-" * len(header))
        for budget in (args.flood_budget_mb, 1e6):
            f = flood(args, budget)
            label = f"{budget:g} MiB" if budget < 1e6 else "unbounded"
            print(
                f"{label:>18}{f['request_mib']:>13.1f}{f['before']:>12.0f}{f['peak']:>10.0f}{f['ok']:>5}"
                f"{f['overloaded']:>12}{f['other']:>7}"
            )
        print()
    g, h = over["grpc"], over["http"]
    ratio = tp[(16, "on")][0] / tp[(16, "off")][0]
    bg, bh = bare["grpc"], bare["http"]
    gs, hs = outside_compute_share(g), outside_compute_share(h)
    print(
        f"targets: the server's time outside compute <= 5% of the Act at p50 (grpc "
        f"{100 * gs['server']:.1f}%, http {100 * hs['server']:.1f}%); batching at 16 episodes >= 1.5x "
        f"({ratio:.2f}x). Beside them, the echo floors: grpc overhead {g['p50'] / bg['p50']:.2f}x its "
        f"echo at p50, {g['p99'] / bg['p99']:.2f}x at p99; http {h['p50'] / bh['p50']:.2f}x / "
        f"{h['p99'] / bh['p99']:.2f}x (t2mem vs the servers robots use instead: make bench-peers)"
    )
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
