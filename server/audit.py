"""The audit log: one line (logger ``t2mem.audit``) for every call that changes an episode from
outside its robot loop. The call runner calls ``AuditLog`` after each successful call that changes
an episode (``CallSpec.changes``: Reset, Restore, SetWrites, End).

    audit call=restore episode="ep-7" frontend=grpc peer="ipv4:10.0.0.9:51234"
          identity=token:1a2b3c4d time=2026-12-17T05:51:41.123Z        (one line)

Lines: every Restore and SetWrites; an End by another client than the one that last reset the
episode (``reset_by`` names that one, or ``unknown`` if this process did not see the Reset or has
forgotten it). A client is its address without the source port (which changes when it reconnects)
plus its token identity (``token:<fingerprint>``, ``none`` without tokens), followed by
``principal=NAME`` when the token file names the token's principal (``t2mem_server.auth``) and
``admin=true`` when it marks the token admin; a token is never written. Client-supplied text
(episode id, peer) is JSON-quoted, so a line cannot be forged by newlines in an episode id.
"""

from __future__ import annotations

import json
import logging
from collections import OrderedDict
from collections.abc import Callable
from datetime import datetime, timezone
from typing import TYPE_CHECKING

from t2mem_server.auth import ANONYMOUS, Authenticator, peer_address

if TYPE_CHECKING:  # the call runner imports the engine; the audit needs only the context's type
    from t2mem_server.calls import CallContext

log = logging.getLogger("t2mem.audit")


def utc_now() -> str:
    """The current time, ISO 8601 in UTC with milliseconds (``2026-12-17T05:51:41.123Z``)."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class AuditLog:
    """The audit hook ``audit(call, episode_id, ctx)``. ``auth`` None: a server without tokens (every
    identity is ``none``). Remembers who last reset each of at most ``max_episodes`` episodes
    (least recently reset forgotten first)."""

    def __init__(
        self,
        auth: Authenticator | None,
        *,
        max_episodes: int = 65536,
        logger: logging.Logger = log,
        clock: Callable[[], str] = utc_now,
    ) -> None:
        if max_episodes < 1:
            raise ValueError(f"max_episodes: expected at least 1, got {max_episodes}")
        self.auth = auth
        self.max_episodes = max_episodes
        self.logger = logger
        self.clock = clock
        self._reset_by: OrderedDict[str, tuple[str, str]] = OrderedDict()  # episode -> (address, identity)

    def identity(self, ctx: CallContext) -> str:
        """``token:<fingerprint>`` of the call's token, or ``none`` on a server without tokens."""
        return ANONYMOUS if self.auth is None else self.auth.identity(ctx.authorization)

    def __call__(self, call: str, episode_id: str, ctx: CallContext) -> None:
        """Record one successful call; never raises (the call has already succeeded)."""
        try:
            self._record(call, episode_id, ctx)
        except Exception:
            self.logger.exception("audit: recording %s failed", call)

    def _record(self, call: str, episode_id: str, ctx: CallContext) -> None:
        identity = self.identity(ctx)
        principal = self.auth.principal(ctx.authorization) if self.auth is not None else None
        marks = ""
        if principal is not None and principal.name != identity:
            marks += f" principal={principal.name}"
        if principal is not None and principal.admin:
            marks += " admin=true"
        client = (peer_address(ctx.peer), identity)
        if call == "reset":
            self._reset_by.pop(episode_id, None)
            self._reset_by[episode_id] = client
            while len(self._reset_by) > self.max_episodes:
                self._reset_by.popitem(last=False)
            return
        extra = ""
        if call == "end":
            owner = self._reset_by.pop(episode_id, None)
            if owner == client:
                return
            extra = " reset_by=" + ("unknown" if owner is None else f"{json.dumps(owner[0])}/{owner[1]}")
        elif call not in ("restore", "set_writes"):
            return
        self.logger.info(
            "audit call=%s episode=%s frontend=%s peer=%s identity=%s%s%s time=%s",
            call,
            json.dumps(episode_id),
            ctx.frontend if ctx.frontend.isidentifier() else json.dumps(ctx.frontend),
            json.dumps(ctx.peer),
            identity,
            marks,
            extra,
            self.clock(),
        )
