"""Bearer-token authentication shared by every front-end: the accepted tokens (several at once, so
they rotate without a restart), the token file, token identities, and what happens to a refused
call (a bounded failure counter, rate-limited log lines, a per-address backoff).

    auth = Authenticator(TokenSource.from_file(path), counter=metrics)
    reason = auth.verify(header)               # None: accepted; else a FAILURE_REASONS value
    err = await auth.refuse("grpc", peer, reason)   # counts, logs, backs off; then raise/send err
    auth.reload()                              # SIGHUP: re-read the file, keep the old set on error

A token is never logged, printed or put in a metric: it is named by its fingerprint, the first 8
hex digits of its SHA-256 (``printf %s "$TOKEN" | sha256sum | cut -c1-8``). Fingerprints of
long random tokens (``openssl rand -hex 32``) reveal nothing useful about them.

A call is authenticated once, when it starts: replacing the token set (``reload``) affects calls
that start afterwards, never one in flight. An openpi connection is checked at its handshake and
again on every request, so a reload reaches connections already open.

Tokens are principals (``t2mem_sessions.owners``): a call's principal is ``token:<fingerprint>``
of its token (``none`` on a server without tokens), or the name the token file gives it
(``<token> principal=NAME``: tokens of one name are one principal, so a token rotates without
losing its episodes), the owner of the episodes it creates. A token marked ``admin`` in the token
file (``<token> admin``) is an admin principal: it may act on every episode.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import ipaddress
import itertools
import logging
import re
import socket
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from t2mem_protos.errors import ErrorCode, T2MemError, protocol_error
from t2mem_sessions.owners import Principal

log = logging.getLogger("t2mem.auth")

FRONTENDS = ("grpc", "http", "openpi")
FAILURE_REASONS = ("missing", "malformed", "wrong_token")
ANONYMOUS = "none"  # the identity of a call on a server without tokens
ADMIN_MARK = "admin"  # the word after a token in the token file that makes it an admin
PRINCIPAL_OPTION = "principal="  # the token file's principal=NAME after a token
# A NAME: a label, or another token's principal token:<fingerprint> (a rotated token keeps its
# predecessor's episodes).
PRINCIPAL_LABEL = re.compile(r"[A-Za-z0-9._-]{1,48}|token:[0-9a-f]{8}")
MIN_TOKEN_CHARS = 16  # shorter tokens are accepted with a warning


class TokenError(ValueError):
    """A token or token file that cannot be used; the message names the source and the line, never
    the token."""


def fingerprint(token: str) -> str:
    """A token's public name: the first 8 hex digits of SHA-256 of its UTF-8 bytes."""
    return hashlib.sha256(token.encode()).hexdigest()[:8]


def check_token(token: str, where: str) -> str:
    """``token`` if it can travel in ``authorization: Bearer <token>`` (visible ASCII, no spaces);
    else ``TokenError`` naming ``where``."""
    if not token:
        raise TokenError(f"{where}: expected a token, got an empty one")
    bad = next((c for c in token if not 0x21 <= ord(c) <= 0x7E), None)
    if bad is not None:
        kind = "a space" if bad.isspace() else "a character outside visible ASCII"
        raise TokenError(f"{where}: expected visible ASCII characters without spaces, got {kind}")
    return token


def parse_token_file(text: str, path: Path | str) -> TokenSet:
    """The tokens of a token file's ``text``: one token per line, optionally followed by the words
    ``admin`` (the token may act on every episode) and ``principal=NAME`` (the principal its
    episodes belong to: tokens of one name share their episodes, so a robot's token rotates
    without losing them; default ``token:<fingerprint>``); blank lines and lines starting with
    ``#`` are skipped, and a line may end with whitespace and a ``# comment``. A token on several
    lines counts once (admin if any line says so, its first name). ``TokenError`` (naming the file
    and line, never the token) for anything else, for two tokens with one fingerprint, or for a
    file without tokens."""
    tokens: dict[str, None] = {}
    admins: set[str] = set()
    names: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"token file {path} line {number}"
        token = check_token(fields[0], where)
        words = list(itertools.takewhile(lambda w: not w.startswith("#"), fields[1:]))
        admin, name = _token_options(words, where)
        tokens[token] = None
        if admin:
            admins.add(token)
        if name is not None:
            names.setdefault(token, name)
    if not tokens:
        raise TokenError(f"token file {path}: expected at least one token line, got none")
    seen: dict[str, str] = {}
    for token in tokens:
        other = seen.setdefault(fingerprint(token), token)
        if other != token:
            raise TokenError(
                f"token file {path}: expected tokens with distinct fingerprints, got two with "
                f"fingerprint {fingerprint(token)} (replace one)"
            )
    return TokenSet.of(tokens, admins, names)


def _token_options(words: list[str], where: str) -> tuple[bool, str | None]:
    """The words after a token: (``admin`` given, the ``principal=NAME`` name or None)."""
    admin, name = False, None
    for word in words:
        if word == ADMIN_MARK and not admin:
            admin = True
        elif word.startswith(PRINCIPAL_OPTION) and name is None:
            name = word[len(PRINCIPAL_OPTION) :]
            if PRINCIPAL_LABEL.fullmatch(name) is None or name == ANONYMOUS:
                raise TokenError(
                    f"{where}: expected {PRINCIPAL_OPTION}NAME with NAME 1 to 48 of [A-Za-z0-9._-] "
                    f"(not '{ANONYMOUS}') or token:<8 hex digits>, got {word[:60]!r}"
                )
        else:
            raise TokenError(
                f"{where}: expected one token, optionally followed by '{ADMIN_MARK}' and "
                f"'{PRINCIPAL_OPTION}NAME' (once each), then '# comment', got another word"
            )
    return admin, name


@dataclass(frozen=True)
class TokenSet:
    """The tokens accepted at one moment (immutable: a reload replaces the whole set), with the
    admin tokens and the principal names given to tokens (by fingerprint)."""

    tokens: tuple[bytes, ...]
    fingerprints: tuple[str, ...]
    admins: frozenset[str] = frozenset()  # fingerprints of the admin tokens
    names: tuple[tuple[str, str], ...] = ()  # (fingerprint, principal name) of the named tokens

    @classmethod
    def of(
        cls, tokens: Iterable[str], admins: Iterable[str] = (), names: Mapping[str, str] | None = None
    ) -> TokenSet:
        unique = tuple(dict.fromkeys(tokens))
        admin = frozenset(fingerprint(t) for t in admins)
        named = tuple((fingerprint(t), n) for t, n in (names or {}).items())
        return cls(tuple(t.encode() for t in unique), tuple(fingerprint(t) for t in unique), admin, named)

    def principal_of(self, fp: str) -> Principal:
        """The principal of the token with fingerprint ``fp``: its name (default
        ``token:<fingerprint>``) and whether it is an admin."""
        name = dict(self.names).get(fp, f"token:{fp}")
        return Principal(name, admin=fp in self.admins)

    def accepts(self, value: str) -> bool:
        """Whether ``value`` is one of the tokens. Every token is compared (constant time each), so
        the time taken says nothing about which one matched or how much of it."""
        presented = value.encode("utf-8", "surrogateescape")
        found = False
        for token in self.tokens:
            found |= hmac.compare_digest(presented, token)
        return found

    def describe(self) -> str:
        """``2 tokens (fingerprints 1a2b3c4d, 5e6f7a8b)``: for the start-up and reload lines."""
        n = len(self.tokens)
        plural = "s" if n != 1 else ""
        named = dict(self.names)
        listed = ", ".join(
            f + (" admin" if f in self.admins else "") + (f" principal={named[f]}" if f in named else "")
            for f in self.fingerprints
        )
        return f"{n} token{plural} (fingerprint{plural} {listed})"

    def short(self) -> tuple[str, ...]:
        """Fingerprints of tokens shorter than ``MIN_TOKEN_CHARS``."""
        return tuple(f for t, f in zip(self.tokens, self.fingerprints) if len(t) < MIN_TOKEN_CHARS)


@dataclass(frozen=True)
class TokenSource:
    """Where the tokens come from: a file (re-read by ``Authenticator.reload``) or fixed values
    (``--token`` / ``$T2MEM_TOKEN``, named by ``origin``)."""

    origin: str
    path: Path | None = None
    fixed: tuple[str, ...] = ()

    @classmethod
    def from_file(cls, path: Path) -> TokenSource:
        return cls(f"token file {path}", path=path)

    @classmethod
    def from_value(cls, token: str, origin: str) -> TokenSource:
        return cls(origin, fixed=(check_token(token, origin),))

    def load(self) -> TokenSet:
        """The tokens now (reads the file); ``TokenError`` if the file is missing, unreadable or
        holds no valid token."""
        if self.path is None:
            return TokenSet.of(self.fixed)
        try:
            text = self.path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            reason = err.strerror if isinstance(err, OSError) and err.strerror else type(err).__name__
            raise TokenError(
                f"token file {self.path}: expected a readable UTF-8 file, got {reason}"
            ) from None
        return parse_token_file(text, self.path)


class FailureCounter(Protocol):
    """Where refusals are counted (``ServerMetrics``)."""

    def count_auth_failure(self, frontend: str, reason: str) -> None: ...

    def set_auth_backoff_waiting(self, calls: int) -> None: ...


@dataclass(frozen=True)
class BackoffConfig:
    """Refusals of one client address: the first ``free`` within ``forget_s`` of each other are
    answered at once, each later one waits ``base_s * 2**k`` (k = 0, 1, ...), at most ``max_s``
    (0: never wait). At most ``max_waiting`` refused calls wait at a time (past that they are
    answered at once: waiting calls hold memory). ``max_addresses`` bounds the table of addresses;
    ``log_every_s`` is how often one address is logged, ``max_log_lines`` how many refusal lines
    per ``log_every_s`` in all."""

    free: int = 3
    base_s: float = 0.1
    max_s: float = 2.0
    forget_s: float = 60.0
    max_waiting: int = 256
    max_addresses: int = 4096
    log_every_s: float = 60.0
    max_log_lines: int = 60

    def delay(self, failures: int) -> float:
        """Seconds the ``failures``-th recent refusal of an address waits."""
        if failures <= self.free or self.max_s <= 0:
            return 0.0
        return min(self.max_s, self.base_s * 2.0 ** min(failures - self.free - 1, 40))


@dataclass
class _Address:
    failures: int = 0  # refusals within forget_s of each other
    last_failure: float = 0.0
    logged_at: float | None = None
    unlogged: int = 0  # refusals since the last line about this address


@dataclass
class FailureTable:
    """Recent refusals per client address, least recently refused first (bounded: the oldest entry
    goes when a new address would exceed ``max_addresses``). Pure bookkeeping, no I/O."""

    config: BackoffConfig
    clock: Callable[[], float] = time.monotonic
    _addresses: OrderedDict[str, _Address] = field(default_factory=OrderedDict)
    _window_start: float = float("-inf")
    _window_lines: int = 0
    _suppressed: int = 0

    def __len__(self) -> int:
        return len(self._addresses)

    def record(self, address: str) -> tuple[float, str | None]:
        """Record one refusal of ``address``: (seconds it should wait, the log line to write or None)."""
        now = self.clock()
        entry = self._addresses.pop(address, None) or _Address()
        if now - entry.last_failure > self.config.forget_s:
            entry.failures = 0
        entry.failures += 1
        entry.last_failure = now
        entry.unlogged += 1
        self._addresses[address] = entry
        while len(self._addresses) > self.config.max_addresses:
            self._addresses.popitem(last=False)
        return self.config.delay(entry.failures), self._line(address, entry, now)

    def _line(self, address: str, entry: _Address, now: float) -> str | None:
        if entry.logged_at is not None and now - entry.logged_at < self.config.log_every_s:
            return None
        if now - self._window_start >= self.config.log_every_s:
            self._window_start, self._window_lines = now, 0
        if self._window_lines >= self.config.max_log_lines:
            self._suppressed += 1
            return None
        self._window_lines += 1
        entry.logged_at = now
        count, entry.unlogged = entry.unlogged, 0
        line = f"refused {count} call{'s' if count != 1 else ''} from {address}"
        if self._suppressed:
            line += f" ({self._suppressed} refusals from other addresses not logged)"
            self._suppressed = 0
        return line


def peer_address(peer: str) -> str:
    """The client address of a peer string, without the source port (which changes on every new
    connection): ``ipv4:10.0.0.7:5555`` / ``10.0.0.7:5555`` -> ``10.0.0.7``,
    ``ipv6:[::1]:5555`` / ``[::1]:5555`` -> ``::1``; anything else (``unix:...``) unchanged."""
    rest = peer
    for prefix in ("ipv4:", "ipv6:"):
        if rest.startswith(prefix):
            rest = rest[len(prefix) :]
            break
    else:
        if ":" not in rest or rest.startswith("unix"):
            return rest
    if rest.startswith("["):
        return rest[1:].split("]", 1)[0]
    host, sep, port = rest.rpartition(":")
    return host if sep and port.isdigit() and ":" not in host else rest


def bearer_value(header: str | None) -> str | None:
    """The credential of ``Bearer <credential>`` (scheme case-insensitive), else None."""
    if header is None:
        return None
    scheme, _, value = header.strip().partition(" ")
    value = value.strip()
    return value if scheme.lower() == "bearer" and value else None


def unauthenticated() -> T2MemError:
    return protocol_error(
        ErrorCode.UNAUTHENTICATED,
        "authorization: expected 'Bearer <token>' with one of the server's tokens, "
        "got a missing or wrong token",
        field="authorization",
    )


class Authenticator:
    """The token check of every front-end (see the module docstring). Thread-safe reads: a reload
    replaces ``tokens`` in one assignment."""

    def __init__(
        self,
        source: TokenSource,
        *,
        tokens: TokenSet | None = None,
        counter: FailureCounter | None = None,
        backoff: BackoffConfig = BackoffConfig(),
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
    ) -> None:
        """``tokens``: the source's tokens as already loaded (default: ``source.load()`` now)."""
        self.source = source
        self.tokens = tokens if tokens is not None else source.load()
        self.counter = counter
        self.backoff = backoff
        self.failures = FailureTable(backoff, clock)
        self._sleep = sleep
        self.waiting = 0  # refused calls in their backoff now

    def verify(self, header: str | None) -> str | None:
        """None if ``header`` carries an accepted token, else why not (one of ``FAILURE_REASONS``)."""
        if header is None or not header.strip():
            return "missing"
        value = bearer_value(header)
        if value is None:
            return "malformed"
        return None if self.tokens.accepts(value) else "wrong_token"

    @staticmethod
    def identity(header: str | None) -> str:
        """The identity of an accepted call's ``authorization`` value: ``token:<fingerprint>``."""
        value = bearer_value(header)
        return f"token:{fingerprint(value)}" if value is not None else ANONYMOUS

    def principal(self, header: str | None) -> Principal:
        """The principal of an accepted call's ``authorization`` value: its identity, admin when
        the token set marks its token so (read at the call's start, like the token check)."""
        value = bearer_value(header)
        if value is None:
            return Principal(ANONYMOUS)
        return self.tokens.principal_of(fingerprint(value))

    async def refuse(self, frontend: str, peer: str, reason: str) -> T2MemError:
        """Account for one refused call and return the error to answer it with: counted (labels
        from fixed sets), logged at most once per address per ``log_every_s``, and, after an
        address's first ``free`` recent refusals, delayed by an ``asyncio`` sleep of this call
        only. Never raises (but for cancellation of the call itself)."""
        delay = 0.0
        try:
            if self.counter is not None:
                self.counter.count_auth_failure(frontend, reason)
            address = peer_address(peer)
            delay, line = self.failures.record(address)
            if line is not None:
                log.warning("%s (last: %s, %s); tokens are not logged", line, frontend, reason)
        except Exception:  # accounting must never turn a refusal into a crash
            log.exception("auth failure accounting failed")
        if delay > 0 and self.waiting < self.backoff.max_waiting:
            self._set_waiting(+1)
            try:
                await self._sleep(delay)
            finally:
                self._set_waiting(-1)
        return unauthenticated()

    def _set_waiting(self, step: int) -> None:
        self.waiting += step
        if self.counter is not None:
            try:
                self.counter.set_auth_backoff_waiting(self.waiting)
            except Exception:
                log.exception("auth backoff gauge failed")

    def reload(self) -> str:
        """Re-read the token file: the new set applies to calls that start from now on. On an error
        the current set stays. Returns a line for the operator (no token in it)."""
        if self.source.path is None:
            return f"tokens come from {self.source.origin}, not a file: nothing to reload"
        try:
            tokens = self.source.load()
        except TokenError as err:
            return f"{err}; still accepting the previous {self.tokens.describe()}"
        self.tokens = tokens
        return f"{self.source.origin} reloaded: {tokens.describe()}"


# ---------------------------------------------------------------------------------------------
# Where the server listens


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` serves this machine only: a loopback address (127.0.0.0/8, ::1) or
    a name every address of which is loopback (``localhost``). ``0.0.0.0`` and ``::`` are every
    interface, hence not loopback; a name that does not resolve counts as not loopback."""
    name = host.strip("[]")
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(name, None, proto=socket.IPPROTO_TCP)
    except (OSError, UnicodeError):
        return False
    addresses = {info[4][0] for info in infos}
    return bool(addresses) and all(ipaddress.ip_address(a.split("%", 1)[0]).is_loopback for a in addresses)
