"""The openpi front-end: openpi's WebSocket policy protocol on its own port, an adapter on the call
runner (``t2mem_server.calls``), so an unchanged ``openpi_client.WebsocketClientPolicy`` drives a
T2Mem episode with server-side memory.

Protocol (as openpi's ``websocket_policy_server`` and ``openpi_client`` speak it):

- on connect the server sends one binary msgpack frame: the policy metadata (t2mem's Metadata
  fields, plus ``t2mem/preset`` and ``t2mem/cameras``: checkpoint camera -> request key);
- each request is one binary frame (the observation dict of the preset, ``t2mem_server.openpi_presets``),
  each reply one binary frame ``{"actions": float32 [prediction_horizon, action_dim],
  "server_timing": {"infer_ms", "prev_total_ms" (from the second request on)}, "t2mem/step",
  "t2mem/wrote"}``; arrays in openpi's msgpack-numpy form (``t2mem_server.openpi_codec``);
- an error is a text frame ``t2mem <code>: <message>`` followed by close code 1011; the
  connection's episode is then left as on any close;
- ``GET /healthz`` on the same port answers 200 ``OK`` without a token.

Episodes. A connection is an episode: its first request starts it (a Reset), closing the
connection ends it (an End frees its state). Optional request keys:

    reset: true                  restart: a fresh episode (the same ID unless episode_id names another)
    episode_id: "..."            name the episode; a new value ends the current one and starts that
                                 one. A named episode outlives a dropped connection for ``resume_s``
                                 (60 s): a connection whose first request names it continues it
                                 (same memory, same step count); later it is ended. Only a
                                 connection of the same principal (token) or an admin continues
                                 it; another one's request is a Reset of that ID, which answers
                                 ``not_found`` (``t2mem_sessions.owners``) and changes nothing.
    t2mem/observe: true          write the observation (an Observe, read-then-write); no actions
    t2mem/write: false           this request's Act does not write (default: written after the reply)
    t2mem/disable_writes: true   with a reset (or an episode's first request): every write skipped
    t2mem/noise_seed: int        fixed initial noise of this Act's sampler

A refused request changes nothing: a frame is decoded and every key checked (control keys, the
preset's keys, the observation against the model's rules) before the connection's episode is
started, reset, switched or resumed, and a new episode is reset before the current one is ended.

The adapter keeps each episode's next step (steps are t2mem's, one per request). Every call goes
through ``CallRunner.run``: the size limit and byte budget, the one validation of the mapped
observation, batching with every other front-end's requests, sessions, metrics (front-end
``openpi``) and the audit hook.

Tokens. With ``--token`` / ``--token-file`` the WebSocket handshake needs ``Authorization:
Api-Key <token>`` (what ``WebsocketClientPolicy(api_key=...)`` sends) or ``Bearer <token>``; a
refused handshake is answered HTTP 401 after ``t2mem_server.auth``'s backoff. The token is
checked again on every request (a token removed on SIGHUP stops its open connections).

Memory. A frame is admitted to the size limit and the byte budget when it is read and holds its
bytes until its reply is sent; a connection reads at most ``MAX_QUEUED_FRAMES`` frames ahead.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import ssl
import time
import uuid
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from t2mem_protos.calls import CALLS, CallSpec, check_bool, check_episode_id, check_uint64, parse_request
from t2mem_protos.errors import ErrorCode, T2MemError, invalid
from t2mem_protos.messages import reply_to_mapping
from t2mem_server.auth import Authenticator
from t2mem_server.calls import CallContext, CallRunner, decode_body
from t2mem_server.errors import as_protocol_error
from t2mem_server.frontend import TlsFiles
from t2mem_server.metrics import ServerMetrics
from t2mem_server.openpi_codec import error_text, pack_frame, unpack_frame
from t2mem_server.openpi_presets import ObservationMap
from t2mem_sessions.owners import Principal

log = logging.getLogger("t2mem.openpi")

FRONTEND = "openpi"
RESUME_S = 60.0  # a named episode of a dropped connection waits this long for a reconnect
MAX_DETACHED = 256  # named episodes waiting for a reconnect; past it the oldest is ended
CLOSE_INTERNAL = 1011  # openpi's close code after an error frame
CLOSE_GOING_AWAY = 1001  # the server drains
MAX_QUEUED_FRAMES = 1  # frames a connection reads ahead (websockets' default, 16, held 16 x 16 MiB)
_SLACK_BYTES = 64 << 10  # frame limit above the call limit (the runner names the error below it)
# How openpi's protocol reaches each call of the protocol (``t2mem_protos.calls.CALLS``); None: no
# frame of openpi's protocol maps to it. tests/server/test_frontends.py holds this to CALLS and to
# the calls this module makes.
OPENPI_CALLS: dict[str, str | None] = {
    "Metadata": "the metadata frame sent on connect",
    "Reset": "an episode's first request, reset: true, a new episode_id",
    "Observe": "a request with t2mem/observe: true",
    "Act": "every other request",
    "End": "a closed connection (a named episode: once it is not resumed), a new episode_id",
    "Snapshot": None,  # interventions and migration: gRPC and HTTP
    "Restore": None,
    "SetWrites": None,  # an episode's writes: t2mem/disable_writes with a reset
}
CONTROL_KEYS = frozenset(
    {"reset", "episode_id", "t2mem/observe", "t2mem/write", "t2mem/disable_writes", "t2mem/noise_seed"}
)


# ---------------------------------------------------------------------------------------------
# Request keys


@dataclass(frozen=True)
class Controls:
    """A request's control keys. ``write``, ``disable_writes`` and ``noise_seed`` go to the call
    runner as they came (it validates them); ``reset`` and ``observe`` steer the adapter."""

    reset: bool = False
    episode_id: Any = None
    observe: bool = False
    write: Any = None
    disable_writes: Any = None
    noise_seed: Any = None


def _flag(frame: Mapping[str, Any], key: str) -> bool:
    value = frame.get(key, False)
    if not isinstance(value, (bool, np.bool_)):
        raise invalid(key, "a boolean", type(value).__name__)
    return bool(value)


def split_request(frame: Mapping[str, Any]) -> tuple[Controls, dict[str, Any]]:
    """(control keys, observation keys) of a request dict; ``invalid_argument`` for an unknown
    ``t2mem/`` key or a combination that does not fit an Observe."""
    unknown = sorted(k for k in frame if k.startswith("t2mem/") and k not in CONTROL_KEYS)
    if unknown:
        known = sorted(k for k in CONTROL_KEYS if k.startswith("t2mem/"))
        raise invalid(unknown[0][:60], f"one of the t2mem keys {known}", f"unknown {unknown[:5]}")
    controls = Controls(
        reset=_flag(frame, "reset"),
        episode_id=frame.get("episode_id"),
        observe=_flag(frame, "t2mem/observe"),
        write=frame.get("t2mem/write"),
        disable_writes=frame.get("t2mem/disable_writes"),
        noise_seed=frame.get("t2mem/noise_seed"),
    )
    if controls.observe:
        for key, value in (("t2mem/write", controls.write), ("t2mem/noise_seed", controls.noise_seed)):
            if value is not None:
                raise invalid(key, "nothing with t2mem/observe: true (an Observe always writes)", value)
    return controls, {k: v for k, v in frame.items() if k not in CONTROL_KEYS}


def check_controls(controls: Controls) -> None:
    """The control keys' values, as the calls they become will check them, named by their keys:
    ``invalid_argument`` before anything of the connection's episode changes."""
    if controls.episode_id is not None:
        check_episode_id(controls.episode_id)
    for key, value, check in (
        ("t2mem/write", controls.write, check_bool),
        ("t2mem/disable_writes", controls.disable_writes, check_bool),
        ("t2mem/noise_seed", controls.noise_seed, check_uint64),
    ):
        if value is not None:
            check(value, key)


def api_key_as_bearer(header: str | None) -> str | None:
    """openpi's ``Api-Key <key>`` as the ``Bearer <key>`` that ``Authenticator`` checks (scheme
    case-insensitive); any other value unchanged."""
    if header is None:
        return None
    scheme, _, value = header.strip().partition(" ")
    return f"Bearer {value.strip()}" if scheme.lower() == "api-key" else header


# ---------------------------------------------------------------------------------------------
# Episodes


@dataclass
class Episode:
    """The episode a connection drives."""

    episode_id: str
    next_step: int
    named: bool  # the client gave its ID (it may reconnect to it)
    used: bool = False  # a call of this connection took effect after the start
    left_by: Principal | None = None  # resumed: the principal of the connection that left it


@dataclass
class EpisodeBook:
    """Which episodes connections hold, and the named ones of dropped connections waiting for a
    reconnect (with their next step), oldest first. Event-loop only."""

    attached: set[str] = field(default_factory=set)
    # episode -> (next step, its timer, the principal of the connection that left it)
    detached: OrderedDict[str, tuple[int, asyncio.TimerHandle | None, Principal | None]] = field(
        default_factory=OrderedDict
    )

    def claim(self, episode_id: str, principal: Principal | None = None) -> int | None:
        """Attach ``episode_id`` to a connection of ``principal``; its next step if it was waiting
        for a reconnect of a connection that may continue it (its principal's, or an admin's)."""
        if episode_id in self.attached:
            raise invalid("episode_id", "an episode no other connection is driving", f"{episode_id!r:.80}")
        waiting = self.detached.get(episode_id)
        if waiting is not None and not _may_continue(principal, waiting[2]):
            waiting = None  # it stays waiting; the connection's Reset of the ID is refused
        self.attached.add(episode_id)
        if waiting is None:
            return None
        del self.detached[episode_id]
        if waiting[1] is not None:
            waiting[1].cancel()
        return waiting[0]

    def release(self, episode_id: str) -> None:
        self.attached.discard(episode_id)

    def detach(
        self,
        episode_id: str,
        next_step: int,
        timer: asyncio.TimerHandle | None,
        principal: Principal | None = None,
    ) -> list[str]:
        """Keep a named episode of ``principal`` for a reconnect; returns the IDs evicted past
        ``MAX_DETACHED``."""
        self.attached.discard(episode_id)
        self.detached[episode_id] = (next_step, timer, principal)
        evicted = []
        while len(self.detached) > MAX_DETACHED:
            old, (_, handle, _) = self.detached.popitem(last=False)
            if handle is not None:
                handle.cancel()
            evicted.append(old)
        return evicted

    def expire(self, episode_id: str) -> bool:
        """Drop a waiting episode; whether it was still waiting."""
        return self.detached.pop(episode_id, None) is not None


def _may_continue(principal: Principal | None, left_by: Principal | None) -> bool:
    """Whether a connection of ``principal`` continues an episode a connection of ``left_by``
    left (None: a server without tokens)."""
    return principal is None or principal.admin or left_by is None or principal.name == left_by.name


# ---------------------------------------------------------------------------------------------
# The server


async def _no_fields() -> dict[str, Any]:
    return {}


def _peer(connection: ServerConnection) -> str:
    address = connection.remote_address
    if not address:
        return "unknown"
    host, port = address[0], address[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


class OpenpiServer:
    """The connections of the openpi port and their episodes (one per process)."""

    def __init__(
        self,
        runner: CallRunner,
        metrics: ServerMetrics,
        mapping: ObservationMap,
        auth: Authenticator | None,
        resume_s: float = RESUME_S,
    ) -> None:
        self.runner = runner
        self.metrics = metrics
        self.mapping = mapping
        self.auth = auth
        self.resume_s = resume_s
        self.book = EpisodeBook()
        self.connections: set[Connection] = set()
        self.draining = False
        self.background: set[asyncio.Task] = set()

    # -- handshake --------------------------------------------------------------------------

    async def process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """``/healthz``; refusals while draining (503) and without an accepted token (401)."""
        if request.path.split("?", 1)[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.draining or not self.runner.accepting:
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE, "t2mem unavailable: shutting down\n"
            )
        if self.auth is None:
            return None
        reason = self.auth.verify(api_key_as_bearer(request.headers.get("Authorization")))
        if reason is None:
            return None
        self.metrics.count(FRONTEND, "metadata", "unauthenticated")
        await self.auth.refuse(FRONTEND, _peer(connection), reason)
        return connection.respond(
            http.HTTPStatus.UNAUTHORIZED,
            "t2mem unauthenticated: authorization: expected 'Api-Key <token>' (openpi_client's api_key) "
            f"or 'Bearer <token>' with one of the server's tokens, got a {reason.replace('_', ' ')} token\n",
        )

    async def handle(self, ws: ServerConnection) -> None:
        """One connection: metadata, then request / reply frames until it closes."""
        header = ws.request.headers.get("Authorization") if ws.request is not None else None
        conn = Connection(self, ws, CallContext(FRONTEND, _peer(ws), api_key_as_bearer(header)))
        self.connections.add(conn)
        try:
            await conn.serve()
        finally:
            self.connections.discard(conn)
            await conn.leave()

    def metadata_frame(self, reply: Any) -> dict[str, Any]:
        fields = {k: v for k, v in reply_to_mapping(reply).items() if k != "timings"}
        return {**fields, "t2mem/preset": self.mapping.name, "t2mem/cameras": self.mapping.camera_keys}

    # -- episodes of dropped connections ----------------------------------------------------

    def keep_for_reconnect(self, episode: Episode, ctx: CallContext) -> None:
        loop = asyncio.get_running_loop()
        timer = loop.call_later(self.resume_s, self._expire, episode.episode_id, ctx)
        principal = episode.left_by or self.runner.principal(ctx)  # an admin's resume keeps the owner's
        for old in self.book.detach(episode.episode_id, episode.next_step, timer, principal):
            self._end_later(old, ctx)

    def _expire(self, episode_id: str, ctx: CallContext) -> None:
        if self.book.expire(episode_id):
            self._end_later(episode_id, ctx)

    def _end_later(self, episode_id: str, ctx: CallContext) -> None:
        task = asyncio.create_task(self.end(episode_id, ctx))
        self.background.add(task)
        task.add_done_callback(self.background.discard)

    async def end(self, episode_id: str, ctx: CallContext) -> None:
        """End an episode through the runner; an episode already gone (or a draining server) is fine."""
        try:
            await self.runner.run(CALLS["End"], _fields({"episode_id": episode_id}), 0, ctx)
        except T2MemError as err:
            if err.code not in (ErrorCode.NOT_FOUND, ErrorCode.EXPIRED, ErrorCode.UNAVAILABLE):
                log.warning("openpi: End of %r failed: %s", episode_id, err.message)

    # -- drain ------------------------------------------------------------------------------

    async def close_idle(self) -> None:
        """The drain: connections waiting for a request are closed (1001); busy ones close after
        their reply."""
        self.draining = True
        for conn in list(self.connections):
            if not conn.busy:
                with contextlib.suppress(ConnectionClosed):
                    await conn.ws.close(CLOSE_GOING_AWAY, "server shutting down")


def _fields(values: dict[str, Any]):
    async def decode() -> dict[str, Any]:
        return values

    return decode


class Connection:
    """One WebSocket connection and the episode it drives (requests handled one at a time)."""

    def __init__(self, server: OpenpiServer, ws: ServerConnection, ctx: CallContext) -> None:
        self.server = server
        self.ws = ws
        self.ctx = ctx
        self.episode: Episode | None = None
        self.left_by: Principal | None = None  # of the episode this connection last claimed
        self.busy = False

    async def serve(self) -> None:
        runner = self.server.runner
        try:
            meta = await runner.run(CALLS["Metadata"], _no_fields, 0, self.ctx)
            await self.ws.send(pack_frame(self.server.metadata_frame(meta)))
            prev_total_ms: float | None = None
            while not self.server.draining:
                try:
                    message = await self.ws.recv()
                except ConnectionClosed:
                    return
                received = time.perf_counter()
                self.busy = True
                try:
                    reply = await self.request(message)
                    reply["server_timing"] = {"infer_ms": (time.perf_counter() - received) * 1e3}
                    if prev_total_ms is not None:
                        reply["server_timing"]["prev_total_ms"] = prev_total_ms
                    await self.ws.send(pack_frame(reply))
                finally:
                    self.busy = False
                prev_total_ms = (time.perf_counter() - received) * 1e3
            await self.ws.close(CLOSE_GOING_AWAY, "server shutting down")
        except ConnectionClosed:
            return
        except Exception as exc:  # a T2MemError, or a fault of the adapter (logged, reported as internal)
            err = as_protocol_error(exc)
            with contextlib.suppress(ConnectionClosed):
                await self.ws.send(self._error_text(err))
                await self.ws.close(CLOSE_INTERNAL, f"t2mem {err.code.label}")

    def refused(self, label: str, err: T2MemError) -> T2MemError:
        """``err``, counted like the runner's own refusals (for what the adapter refuses before it)."""
        self.server.metrics.count(FRONTEND, label, err.code.label)
        return err

    def _error_text(self, err: T2MemError) -> str:
        text = error_text(err)
        if err.code is ErrorCode.INVALID_ARGUMENT and (err.field or "").startswith("observation."):
            text += f" (openpi preset {self.server.mapping.describe()})"
        return text

    async def run(self, call: CallSpec, fields: Any, size: int, *, admitted: bool = False) -> Any:
        decode = fields if callable(fields) else _fields(fields)
        return await self.server.runner.run(call, decode, size, self.ctx, admitted=admitted)

    async def check_token(self) -> None:
        """Refuse the request if the connection's token is no longer accepted (a token file
        re-read on SIGHUP without it): an open connection is held to the current tokens."""
        auth = self.server.auth
        if auth is None:
            return
        reason = auth.verify(self.ctx.authorization)
        if reason is not None:
            self.server.metrics.count(FRONTEND, "act", "unauthenticated")
            raise await auth.refuse(FRONTEND, self.ctx.peer, reason)

    async def request(self, message: bytes | str) -> dict[str, Any]:
        """One request frame: its bytes admitted to the size limit and byte budget, the frame
        decoded and every key checked (``parse_frame``), then episode control and an Act (or an
        Observe); the reply's keys. A request refused before its call runs changes nothing."""
        await self.check_token()
        runner = self.server.runner
        size = len(message)
        label = "act"
        held = 0
        try:
            runner.limits.check(label, size)
            held = runner.budget.admit(size)
        except T2MemError as err:
            raise self.refused(label, err) from None
        try:
            return await self._request(message, size)
        finally:
            runner.budget.release(held)

    async def _request(self, message: bytes | str, size: int) -> dict[str, Any]:
        try:
            if isinstance(message, str):
                raise invalid("frame", "a binary msgpack frame (openpi's msgpack-numpy)", "a text frame")
            controls, mapped = await decode_body(size, self.parse_frame, message)
        except T2MemError as err:
            raise self.refused("act", err) from None
        await self.start(controls)
        episode = self.episode
        assert episode is not None
        values: dict[str, Any] = {
            "episode_id": episode.episode_id,
            "step": episode.next_step,
            "observation": mapped,
        }
        if not controls.observe:
            values["write"] = True if controls.write is None else controls.write
            values["noise_seed"] = controls.noise_seed
        call = CALLS["Observe"] if controls.observe else CALLS["Act"]
        reply = await self.run(call, values, size, admitted=True)
        episode.next_step = reply.step + 1
        episode.used = True
        out: dict[str, Any] = {}
        if not controls.observe:
            out["actions"] = self.server.mapping.actions(np.asarray(reply.actions, dtype=np.float32), mapped)
        out["t2mem/step"] = reply.step
        out["t2mem/wrote"] = reply.wrote
        return out

    def parse_frame(self, message: bytes) -> tuple[Controls, dict[str, Any]]:
        """(controls, the mapped observation) of a request frame, every key checked as the call
        will check it: the frame's bounds and msgpack, the control keys' types, the preset's keys,
        the observation against the model's rules. Pure (runs on a worker thread for a large frame)."""
        controls, keys = split_request(unpack_frame(message))
        check_controls(controls)
        mapped = self.server.mapping.observation(keys)
        call = CALLS["Observe"] if controls.observe else CALLS["Act"]
        probe: dict[str, Any] = {"episode_id": "probe", "step": 0, "observation": mapped}
        if not controls.observe:
            probe["write"] = True if controls.write is None else controls.write
            probe["noise_seed"] = controls.noise_seed
        parse_request(call, probe, self.server.runner.rules.check)
        return controls, mapped

    async def start(self, controls: Controls) -> None:
        """Start, restart, switch or resume the connection's episode as the control keys say
        (already checked). The new episode is claimed and reset before the current one is ended,
        so a refused start leaves the connection's episode as it was."""
        current, want = self.episode, controls.episode_id
        starting = current is None or controls.reset or (want is not None and want != current.episode_id)
        if not starting:
            if controls.disable_writes is not None:
                expected = "only with reset: true or on an episode's first request"
                raise self.refused("reset", invalid("t2mem/disable_writes", expected, "it later"))
            return
        if want is not None:
            new_id = want
        elif current is not None:
            new_id = current.episode_id
        else:
            new_id = f"openpi-{uuid.uuid4().hex}"
        named = want is not None or (current is not None and current.named and new_id == current.episode_id)
        switching = current is None or new_id != current.episode_id
        book = self.server.book
        resumed = None
        if switching:
            waiting = book.detached.get(new_id)
            self.left_by = waiting[2] if waiting is not None else None  # kept when it is resumed
            try:
                resumed = book.claim(new_id, self.server.runner.principal(self.ctx))
            except T2MemError as err:
                raise self.refused("reset", err) from None
        if resumed is not None and not controls.reset:
            self._resume(new_id, resumed, controls)
        else:
            await self._reset(new_id, named, controls, switching, resumed)
        if switching and current is not None:  # the connection's previous episode ends
            book.release(current.episode_id)
            await self.server.end(current.episode_id, self.ctx)

    async def _reset(
        self, new_id: str, named: bool, controls: Controls, switching: bool, resumed: int | None
    ) -> None:
        """Reset ``new_id`` as the connection's episode; on a refusal a claim made for it goes back
        (an episode that was waiting for its reconnect waits again)."""
        try:
            reply = await self.run(
                CALLS["Reset"], {"episode_id": new_id, "disable_writes": controls.disable_writes}, 0
            )
        except T2MemError:
            if switching:
                self.server.book.release(new_id)
                if resumed is not None:
                    waiting = Episode(new_id, resumed, True, True, self.left_by)
                    self.server.keep_for_reconnect(waiting, self.ctx)
            raise
        self.episode = Episode(new_id, reply.next_step, named=named)

    def _resume(self, episode_id: str, next_step: int, controls: Controls) -> None:
        """Continue an episode of a dropped connection (same memory, same step count)."""
        if controls.disable_writes is not None:
            self.server.book.release(episode_id)
            self.server.keep_for_reconnect(Episode(episode_id, next_step, True, True, self.left_by), self.ctx)
            expected = "only with reset: true or a new episode (this request resumes one)"
            raise self.refused("reset", invalid("t2mem/disable_writes", expected, controls.disable_writes))
        self.episode = Episode(episode_id, next_step, named=True, used=True, left_by=self.left_by)

    async def leave(self) -> None:
        """The connection closed: a named episode waits for a reconnect, any other is ended."""
        episode, self.episode = self.episode, None
        if episode is None:
            return
        server = self.server
        if server.draining or not server.runner.accepting:
            server.book.release(episode.episode_id)
            return
        if episode.named and episode.used:
            server.keep_for_reconnect(episode, self.ctx)
            return
        server.book.release(episode.episode_id)
        await server.end(episode.episode_id, self.ctx)


@dataclass
class OpenpiFrontend:
    server: Server
    app: OpenpiServer
    port: int

    async def stop(self, grace_s: float) -> None:
        """Stop listening, close idle connections (1001), give busy ones ``grace_s`` to send their
        reply, then close whatever is left."""
        self.server.close(close_connections=False)
        await self.app.close_idle()
        try:
            await asyncio.wait_for(self.server.wait_closed(), grace_s)
        except asyncio.TimeoutError:
            self.server.close(close_connections=True)
            await self.server.wait_closed()
        for _, timer, _ in self.app.book.detached.values():
            if timer is not None:
                timer.cancel()
        if self.app.background:
            await asyncio.gather(*self.app.background, return_exceptions=True)


def _ssl_context(tls: TlsFiles) -> ssl.SSLContext:
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.load_cert_chain(str(tls.cert), str(tls.key))
    return context


async def start_openpi(
    runner: CallRunner,
    metrics: ServerMetrics,
    mapping: ObservationMap,
    *,
    host: str,
    port: int,
    auth: Authenticator | None,
    tls: TlsFiles | None,
    resume_s: float = RESUME_S,
) -> OpenpiFrontend:
    """Bind (``port`` 0: a free port) and serve openpi's protocol; returns once it accepts."""
    app = OpenpiServer(runner, metrics, mapping, auth, resume_s)
    server = await serve(
        app.handle,
        host,
        port,
        process_request=app.process_request,
        compression=None,
        max_size=runner.limits.max_request_bytes + _SLACK_BYTES,
        max_queue=MAX_QUEUED_FRAMES,  # read at most one frame ahead of the one being answered
        ssl=_ssl_context(tls) if tls is not None else None,
    )
    bound = next(iter(server.sockets)).getsockname()[1]
    return OpenpiFrontend(server, app, bound)
