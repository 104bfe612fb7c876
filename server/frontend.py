"""What the gRPC and HTTP front-ends share: TLS files, request limits, Metadata, timings (the token
check is ``server.auth``)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.engine import MAX_EPISODE_ID_LENGTH, PROTOCOL_VERSION, Engine, server_version
from server.errors import ErrorCode, ServeError

TIMING_KEYS = (
    "queue_ms",
    "decode_ms",
    "prepare_ms",
    "prefix_ms",
    "interface_ms",
    "denoise_ms",
    "write_ms",
    "total_ms",
)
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
            raise ServeError(
                ErrorCode.PAYLOAD_TOO_LARGE,
                f"request: expected at most {limit} bytes for {call}, got {size}",
                field="request",
                limit=limit,
                size=size,
            )


def finish_timings(timings: dict[str, float], started: float, decode_ms: float) -> dict[str, float]:
    """A reply's full timings: the engine's stages, the front-end's decode, total since ``started``."""
    out = {key: timings.get(key, 0.0) for key in TIMING_KEYS}
    out["decode_ms"] = decode_ms
    out["total_ms"] = (time.perf_counter() - started) * 1e3
    return out


def metadata(engine: Engine, limits: Limits) -> dict[str, Any]:
    """The Metadata reply as a dict (field names of ``t2mem.v1.MetadataResponse``), without timings."""
    info = engine.info
    return {
        "protocol_version": PROTOCOL_VERSION,
        "server_version": server_version(),
        "model_name": info.model_name,
        "model_fingerprint": info.fingerprint,
        "cameras": [
            {"name": c, "height": info.image_size, "width": info.image_size, "channels": 3, "dtype": "uint8"}
            for c in info.cameras
        ],
        "proprio_dim": info.proprio_dim,
        "action_dim": info.action_dim,
        "action_pad_dim": info.action_pad_dim,
        "prediction_horizon": info.prediction_horizon,
        "execution_horizon": info.execution_horizon,
        "write_stride": info.write_stride,
        "max_prompt_tokens": info.max_prompt_tokens,
        "state_bytes": info.state_bytes,
        "session_budget": {
            "device_sessions": info.device_sessions,
            "host_sessions": info.host_sessions,
            "disk_sessions": info.disk_sessions,
            "idle_ttl_s": info.idle_ttl_s or 0.0,
        },
        "max_batch": info.max_batch,
        "max_request_bytes": limits.max_request_bytes,
        "max_restore_bytes": limits.max_restore_bytes,
        "max_episode_id_length": MAX_EPISODE_ID_LENGTH,
    }
