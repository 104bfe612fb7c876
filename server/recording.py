"""``t2mem-serve --record DIR``: every served episode written as a LeRobotDataset v3.0
(``t2mem_server.recorded``), off the replies' path and within a disk bound.

The hook (``Recorder``, given to the call runner at construction: ``t2mem_server.hooks``) meets
each call on the event loop:

* ``admit``, after the request is parsed: an Act without ``noise_seed`` gets one (64 random bits,
  one per Act), so the noise the engine draws is the seeded noise of a recorded seed and a replay
  repeats it (``t2mem_server.replay``);
* ``record``, on the loop's turn after a successful call's reply was handed to its transport:
  the call (its typed request, reply, timings, context) is put on a queue bounded in bytes (its
  images' and snapshot's sizes) and nothing else is done. A full queue never blocks: the call is
  dropped from the recording (``t2mem_record_dropped_calls_total``, a log line at most every
  ``LOG_EVERY_S``), and the episode it belongs to is written marked incomplete
  (``t2mem/dropped_calls``, ``t2mem/complete`` false) — replay refuses it.

One writer thread (at a lower CPU priority where the OS allows it) takes the calls in order and
keeps each open episode: Reset starts one (a Reset with ``keep_step``, SetWrites and Restore are
interventions within it), Observe and Act add frames (encoded as PNG and appended to the episode's
file under ``.t2mem-partial/`` as they come: memory holds one frame, not an episode), and End
finishes it: it is committed to the dataset. An episode is also finished by a new Reset of its
ID, by ``idle_s`` without a call (``finish`` "idle") and by the drain ("drain"). Episodes with no
Act are not written (nothing was served to act on; counted as ``no_act``), nor are those whose
images differ in size from the recording's (``image_shape``).

The writer takes its next call once no call is in the engine (the hook's third entry,
``finished``, counts them out), or after ``defer_s`` (0.25 s) of a busy engine, or at once while
the queue is more than half full: its work (PNG encoding, a few ms of CPU per 224x224 camera;
a commit) falls between calls, where a robot executing its chunk leaves time, rather than
beside a batch's compute on a machine with no core to spare.

The disk bound (``max_bytes``, ``--record-max-gb``): the recording's files, open episodes
included, never pass it. When a frame or a commit would, recording pauses: the episodes open then
are dropped (their partial files removed), later ones are not recorded (all counted as
``disk_full``), ``t2mem_record_paused`` is 1 and one log line says so; what is on disk stays a
readable dataset. Recording resumes with the next process, given room.

Who: a recorded episode carries its principal's name as ``principal_name`` gives it (today the
fingerprint of the token of the call that started it, as audit lines name it; never a token).

Metrics (the server's registry): ``t2mem_record_episodes_total{outcome}`` (written, disk_full,
no_act, image_shape, error), ``t2mem_record_dropped_calls_total``, ``t2mem_record_queue_bytes``,
``t2mem_record_bytes`` (on disk), ``t2mem_record_open_episodes``, ``t2mem_record_paused``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge

from t2mem_protos.calls import ActRequest, CallSpec, Request
from t2mem_protos.messages import Reply
from t2mem_server.auth import ANONYMOUS, Authenticator
from t2mem_server.recorded import Frame, RecordedDataset, RecordingError, RecordSpec, StagedEpisode

log = logging.getLogger("t2mem.record")

_GIB = 1 << 30
_MIB = 1 << 20
LOG_EVERY_S = 10.0  # a full queue's log line, at most this often
SWEEP_S = 1.0  # how often the writer looks for idle episodes
OUTCOMES = ("written", "disk_full", "no_act", "image_shape", "error")
CHECKPOINT_FILES = ("config.json", "model.safetensors", "norm_stats.json", "tokenizer.model")


@dataclass(frozen=True)
class RecordConfig:
    directory: Path
    max_bytes: int | None = 10 * _GIB  # None: no bound
    queue_bytes: int = 256 * _MIB  # calls waiting for the writer, by their images' bytes
    idle_s: float = 600.0  # an episode without a call this long is finished ("idle")
    defer_s: float = 0.25  # the writer waits at most this long for the engine to be idle

    def __post_init__(self) -> None:
        if self.max_bytes is not None and self.max_bytes < 1:
            raise ValueError(f"--record-max-gb: expected a size > 0, got {self.max_bytes} bytes")
        if self.queue_bytes < 1:
            raise ValueError(f"--record-queue-mb: expected a size > 0, got {self.queue_bytes} bytes")
        if not self.idle_s > 0:
            raise ValueError(f"--record-idle-s: expected a number > 0, got {self.idle_s:g}")
        if not self.defer_s >= 0:
            raise ValueError(f"defer_s: expected a number >= 0, got {self.defer_s:g}")


def principal_name(auth: Authenticator | None) -> Callable[[Any], str]:
    """What a recording calls whoever made a call (``ctx``: its ``CallContext``): the fingerprint
    of the call's token (``token:1a2b3c4d``, as ``t2mem_server.audit`` names it; ``none`` on a
    server without tokens). The one place that names a recorded episode's principal."""

    def name(ctx: Any) -> str:
        return ANONYMOUS if auth is None else auth.identity(ctx.authorization)

    return name


def checkpoint_digest(directory: Path) -> str:
    """``sha256:<hex>`` of a checkpoint's files (each file's name, size and bytes, in
    ``CHECKPOINT_FILES`` order, those present). Cost: one read of the weights (~1 GB/s)."""
    h = hashlib.sha256()
    for name in CHECKPOINT_FILES:
        path = Path(directory) / name
        if not path.is_file():
            continue
        h.update(f"{name}\0{path.stat().st_size}\0".encode())
        with path.open("rb") as f:
            while block := f.read(8 * _MIB):
                h.update(block)
    return f"sha256:{h.hexdigest()}"


# ---------------------------------------------------------------------------------------------
# The queue between the event loop and the writer


class ByteQueue:
    """A FIFO bounded by the bytes of its items. ``put`` never blocks: it refuses an item that
    would pass the bound (an item alone is always taken)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.bytes = 0
        self._items: deque[tuple[Any, int]] = deque()
        self._ready = threading.Condition()

    def put(self, item: Any, nbytes: int) -> bool:
        with self._ready:
            if self._items and self.bytes + nbytes > self.max_bytes:
                return False
            self._items.append((item, nbytes))
            self.bytes += nbytes
            self._ready.notify()
            return True

    def get(self, timeout_s: float) -> Any | None:
        """The oldest item, or None after ``timeout_s`` without one."""
        with self._ready:
            if not self._items and not self._ready.wait(timeout_s):
                return None
            if not self._items:
                return None
            item, nbytes = self._items.popleft()
            self.bytes -= nbytes
            return item


@dataclass(frozen=True)
class Recorded:
    """One call on its way to the writer."""

    label: str
    request: Request
    reply: Reply
    timings: dict[str, float]
    ctx: Any
    time_s: float
    gaps: int = 0  # calls of this episode dropped (queue full) since its last queued one


_STOP = object()


def call_bytes(request: Request) -> int:
    """What a queued call holds: its images' and snapshot's bytes, plus 1 KiB."""
    obs = getattr(request, "observation", None)
    images = sum(np.asarray(i).nbytes for i in obs.images.values()) if obs is not None else 0
    return images + len(getattr(request, "data", b"")) + 1024


# ---------------------------------------------------------------------------------------------
# The writer's view of an episode


@dataclass
class OpenEpisode:
    episode_id: str
    principal: str
    started_s: float
    writes_enabled: bool = True
    principals: list[str] = field(default_factory=list)
    interventions: list[dict[str, Any]] = field(default_factory=list)
    staged: StagedEpisode | None = None
    frames: int = 0
    acts: int = 0
    retries: int = 0
    dropped_calls: int = 0
    refused: str | None = None  # an outcome: the episode is not recorded
    last_s: float = 0.0
    bytes: int = 0  # its partial file's

    def seen(self, principal: str, now: float) -> None:
        if principal not in self.principals:
            self.principals.append(principal)
        self.last_s = now


def intervention(item: Recorded, at_frame: int, principal: str) -> dict[str, Any]:
    """A control call's entry in ``t2mem/interventions``."""
    req, reply = item.request, item.reply
    entry: dict[str, Any] = {"call": item.label, "at_frame": at_frame}
    for name in ("disable_writes", "keep_step", "enabled"):
        if hasattr(req, name):
            entry[name] = getattr(req, name)
    for name in ("next_step", "writes_enabled"):
        if hasattr(reply, name):
            entry[name] = getattr(reply, name)
    if item.label == "restore":
        entry["snapshot_sha256"] = hashlib.sha256(req.data).hexdigest()
        entry["snapshot_bytes"] = len(req.data)
    entry.update(principal=principal, time_s=item.time_s, timings_ms=dict(item.timings))
    return entry


def frame_of(item: Recorded, writes_enabled: bool) -> Frame:
    """An Observe's or Act's frame (``writes_enabled``: the episode's flag before it)."""
    req, reply, obs = item.request, item.reply, item.request.observation
    act = isinstance(req, ActRequest)
    if act and req.write:
        writes_enabled = bool(reply.wrote)
    elif not act:
        writes_enabled = bool(reply.wrote)
    return Frame(
        step=req.step, act=act, images=obs.images, image_mask=obs.image_mask, state=obs.state,
        prompt=obs.prompt, write=bool(req.write) if act else True, wrote=bool(reply.wrote),
        writes_enabled=writes_enabled, noise_seed=int(req.noise_seed or 0) if act else 0,
        actions=np.asarray(reply.actions, np.float32) if act else None,
        timings=dict(item.timings), time_s=item.time_s,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The hook


class RecordMetrics:
    def __init__(self, registry: CollectorRegistry | None) -> None:
        kw = {"registry": registry}
        self.episodes = Counter("t2mem_record_episodes", "Finished episodes by outcome", ["outcome"], **kw)
        for outcome in OUTCOMES:
            self.episodes.labels(outcome)
        self.dropped_calls = Counter(
            "t2mem_record_dropped_calls", "Calls not recorded: the recording queue was full", **kw
        )
        self.queue_bytes = Gauge("t2mem_record_queue_bytes", "Bytes of calls waiting for the writer", **kw)
        self.bytes = Gauge("t2mem_record_bytes", "Bytes of the recording on disk", **kw)
        self.open = Gauge("t2mem_record_open_episodes", "Episodes being recorded", **kw)
        self.paused = Gauge("t2mem_record_paused", "1: recording paused at its disk bound", **kw)


class Recorder:
    """The recording hook of one server (module docstring). ``source``: what every episode row
    says of the server (``t2mem/checkpoint``, ``t2mem/model_fingerprint``, ``t2mem/serving``)."""

    def __init__(
        self,
        config: RecordConfig,
        spec: RecordSpec,
        source: Mapping[str, Any],
        *,
        principal: Callable[[Any], str] | None = None,
        registry: CollectorRegistry | None = None,
        logger: logging.Logger = log,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.config, self.spec, self.source = config, spec, dict(source)
        self.principal = principal or principal_name(None)
        self.logger, self.clock = logger, clock
        self.metrics = RecordMetrics(registry)
        self.dataset = RecordedDataset(config.directory, {"checkpoint": source["t2mem/checkpoint"]})
        self.dataset.check_model(spec)
        self._queue = ByteQueue(config.queue_bytes)
        self._open: dict[str, OpenEpisode] = {}
        self._gaps: dict[str, int] = {}  # loop side: dropped calls per episode, not yet reported
        self._dropped_since_log, self._last_log = 0, 0.0
        self._open_bytes = 0  # the open episodes' partial files
        self._in_engine = 0  # calls admitted and not finished (the loop's count)
        self._engine_idle = threading.Event()  # set while _in_engine is 0
        self._engine_idle.set()
        self.paused = False
        self.written = 0
        self._thread = threading.Thread(target=self._run, name="t2mem-record", daemon=True)
        self._closed = False

    # -- the event loop's side ------------------------------------------------------------------

    def admit(self, call: CallSpec, request: Request) -> Request:
        """An Act without a noise seed gets one (64 random bits). The call is in the engine
        until ``finished``."""
        self._in_engine += 1
        self._engine_idle.clear()
        if isinstance(request, ActRequest) and request.noise_seed is None:
            return dataclasses.replace(request, noise_seed=secrets.randbits(64))
        return request

    def finished(self, call: CallSpec) -> None:
        """An admitted call is done in the engine (replied or failed)."""
        self._in_engine -= 1
        if self._in_engine <= 0:
            self._in_engine = 0
            self._engine_idle.set()

    def record(
        self, call: CallSpec, request: Request, reply: Reply, timings: dict[str, float], ctx: Any
    ) -> None:
        """Queue a successful call for the writer (never blocks; a full queue drops it)."""
        if not call.episode_call or call.label == "snapshot":
            return
        ep = request.episode_id
        item = Recorded(call.label, request, reply, timings, ctx, self.clock(), self._gaps.pop(ep, 0))
        if not self._queue.put(item, call_bytes(request)):
            self._gaps[ep] = self._gaps.get(ep, 0) + 1 + item.gaps
            self._dropped_call()
        self.metrics.queue_bytes.set(self._queue.bytes)

    def _dropped_call(self) -> None:
        self.metrics.dropped_calls.inc()
        self._dropped_since_log += 1
        now = time.monotonic()
        if now - self._last_log >= LOG_EVERY_S:
            self.logger.warning(
                "recording queue full (%d MiB): %d call(s) not recorded; their episodes are written "
                "marked incomplete",
                self.config.queue_bytes // _MIB,
                self._dropped_since_log,
            )
            self._dropped_since_log, self._last_log = 0, now

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def close(self) -> int:
        """Finish every open episode ("drain") once the queued calls are written; stop the writer.
        Returns how many episodes this process wrote. Idempotent."""
        if not self._closed:
            self._closed = True
            if self._thread.is_alive():
                while not self._queue.put(_STOP, 0):
                    time.sleep(0.01)
                self._thread.join()
        return self.written

    # -- the writer thread ----------------------------------------------------------------------

    def _run(self) -> None:
        _lower_priority()
        last_sweep = time.monotonic()
        while True:
            item = self._queue.get(SWEEP_S)
            self.metrics.queue_bytes.set(self._queue.bytes)
            if item is _STOP:
                for ep in list(self._open):
                    self._safely(self._finish, ep, "drain")
                return
            if item is not None:
                self._defer()
                self._safely(self._handle, item.request.episode_id, item)
            if time.monotonic() - last_sweep >= SWEEP_S:
                last_sweep = time.monotonic()
                self._sweep_idle()

    def _defer(self) -> None:
        """Wait, at most ``defer_s``, until no call is in the engine, so that the images are
        encoded and the files written between calls rather than beside a batch's compute; not
        while the queue is more than half full (a busy server's calls are written anyway)."""
        if self._queue.bytes <= self.config.queue_bytes // 2:
            self._engine_idle.wait(self.config.defer_s)

    def _safely(self, fn: Callable[..., None], ep: str, *args: Any) -> None:
        """``fn(ep, *args)``; a failure is logged and that episode is not recorded (its later
        calls are ignored until it is finished, then counted as ``error``); the writer goes on."""
        try:
            fn(ep, *args)
        except Exception:
            self.logger.exception("recording failed (episode %r); that episode is not recorded", ep)
            episode = self._open.get(ep)
            if episode is not None:
                episode.refused = "error"
                self._discard(episode)

    def _handle(self, ep: str, item: Recorded) -> None:
        label = item.label
        principal = self.principal(item.ctx)
        if label == "reset" and not item.request.keep_step and ep in self._open:
            self._open[ep].dropped_calls += item.gaps
            self._finish(ep, "reset")
            item = dataclasses.replace(item, gaps=0)
        episode = self._open.get(ep) or self._begin(ep, principal, item.time_s)
        episode.dropped_calls += item.gaps
        episode.seen(principal, item.time_s)
        if label in ("observe", "act"):
            self._step(episode, item)
            return
        episode.interventions.append(intervention(item, episode.frames, principal))
        if hasattr(item.reply, "writes_enabled"):
            episode.writes_enabled = bool(item.reply.writes_enabled)
        elif label == "set_writes":
            episode.writes_enabled = bool(item.reply.enabled)
        if label == "end":
            self._finish(ep, "end")

    def _begin(self, ep: str, principal: str, now: float) -> OpenEpisode:
        episode = OpenEpisode(ep, principal, now, last_s=now)
        if self.paused:
            episode.refused = "disk_full"
        self._open[ep] = episode
        self.metrics.open.set(len(self._open))
        return episode

    def _step(self, episode: OpenEpisode, item: Recorded) -> None:
        if item.reply.replayed:  # a retry answered from the reply cache: nothing new was served
            episode.retries += 1
            return
        if episode.refused is not None:
            return
        frame = frame_of(item, episode.writes_enabled)
        if (why := self.spec_for(frame)) is not None:
            self._refuse(episode, "image_shape", why)
            return
        if episode.staged is None:
            episode.staged = self.dataset.stage(self._frame_spec(frame))
        size = episode.staged.add(frame)
        self._open_bytes += size - episode.bytes
        episode.bytes = size
        episode.frames += 1
        episode.acts += int(frame.act)
        episode.writes_enabled = frame.writes_enabled
        self._check_bound()

    def spec_for(self, frame: Frame) -> str | None:
        """None, or why ``frame``'s images cannot go into this recording."""
        spec = self.dataset.spec
        return None if spec is None else spec.fits(frame)

    def _frame_spec(self, frame: Frame) -> RecordSpec:
        shapes = tuple(tuple(frame.images[c].shape[:2]) for c in self.spec.cameras)
        return dataclasses.replace(self.spec, image_shapes=shapes)

    def _refuse(self, episode: OpenEpisode, outcome: str, why: str) -> None:
        self.logger.warning("episode %r is not recorded: %s", episode.episode_id, why)
        episode.refused = outcome
        self._discard(episode)

    def _discard(self, episode: OpenEpisode) -> None:
        if episode.staged is not None:
            episode.staged.discard()
            episode.staged = None
            self._open_bytes -= episode.bytes
            episode.bytes = 0

    @property
    def on_disk(self) -> int:
        """Bytes of the recording's files: its episodes and the open ones' partial files."""
        return self.dataset.committed_bytes + self._open_bytes

    def _check_bound(self, extra: int = 0) -> bool:
        """Whether the recording fits its bound with ``extra`` more bytes; past it, pause."""
        bound = self.config.max_bytes
        if bound is None or self.on_disk + extra <= bound:
            self.metrics.bytes.set(self.on_disk)
            return True
        self._pause(bound)
        return False

    def _pause(self, bound: int) -> None:
        if not self.paused:
            self.paused = True
            self.metrics.paused.set(1)
            self.logger.warning(
                "recording paused: %s holds %d bytes, at its bound of %d (--record-max-gb); the episodes "
                "open now and every later one are not recorded; what is there stays readable",
                self.config.directory,
                self.on_disk,
                bound,
            )
        for episode in self._open.values():
            if episode.refused is None:
                episode.refused = "disk_full"
                self._discard(episode)
        self.metrics.bytes.set(self.on_disk)

    def _sweep_idle(self) -> None:
        now = self.clock()
        for ep in [e for e, o in self._open.items() if now - o.last_s >= self.config.idle_s]:
            self._safely(self._finish, ep, "idle")

    def _finish(self, ep: str, finish: str) -> None:
        episode = self._open[ep]
        if episode.refused is not None:
            self._drop(episode, episode.refused)
        elif episode.acts == 0:
            self._drop(episode, "no_act")
        elif self._check_bound(self.dataset.commit_bytes(episode.bytes)):
            self._commit(episode, finish)
        else:
            self._drop(episode, "disk_full")
        del self._open[ep]
        self.metrics.open.set(len(self._open))

    def _drop(self, episode: OpenEpisode, outcome: str) -> None:
        self._discard(episode)
        if outcome != "no_act" or episode.frames or episode.interventions:
            self.metrics.episodes.labels(outcome).inc()

    def _commit(self, episode: OpenEpisode, finish: str) -> None:
        row = {
            **self.source,
            "t2mem/episode_id": episode.episode_id,
            "t2mem/principal": episode.principal,
            "t2mem/principals": episode.principals,
            "t2mem/interventions": episode.interventions,
            "t2mem/finish": finish,
            "t2mem/complete": finish == "end" and episode.dropped_calls == 0,
            "t2mem/dropped_calls": episode.dropped_calls,
            "t2mem/retries": episode.retries,
        }
        self.dataset.commit(episode.staged, row)
        self._open_bytes -= episode.bytes
        episode.staged, episode.bytes = None, 0
        self.written += 1
        self.metrics.episodes.labels("written").inc()
        self.metrics.bytes.set(self.on_disk)


def _lower_priority() -> None:
    """The writer thread at nice 10 (Linux: per thread), so the engine's threads come first."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):
        pass


__all__ = [
    "ByteQueue",
    "RecordConfig",
    "Recorder",
    "RecordingError",
    "checkpoint_digest",
    "principal_name",
]
