"""What the gRPC and HTTP front-ends share besides the call runner (``t2mem_server.calls``): TLS files and
request size limits (the token check is ``t2mem_server.auth``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from t2mem_protos.errors import ErrorCode, protocol_error

_MIB = 1 << 20


@dataclass(frozen=True)
class TlsFiles:
    """PEM certificate (chain) and private key, used by both front-ends."""

    cert: Path
    key: Path


@dataclass(frozen=True)
class Limits:
    """Request size limits in bytes: every call, and Restore (which carries a whole state)."""

    max_request_bytes: int
    max_restore_bytes: int

    @classmethod
    def for_state(cls, max_request_bytes: int, state_bytes: int) -> Limits:
        """Restore may carry a snapshot: one state plus its cached reply and header (1 MiB slack)."""
        return cls(max_request_bytes, max(max_request_bytes, state_bytes + _MIB))

    def limit(self, call: str) -> int:
        return self.max_restore_bytes if call == "restore" else self.max_request_bytes

    def check(self, call: str, size: int) -> None:
        limit = self.limit(call)
        if size > limit:
            raise protocol_error(
                ErrorCode.PAYLOAD_TOO_LARGE,
                f"request: expected at most {limit} bytes for {call}, got {size}",
                field="request",
                limit=limit,
                size=size,
            )
