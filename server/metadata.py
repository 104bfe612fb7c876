"""What the server says about itself: the Metadata reply (model, cameras, dims, horizons, session
budget, limits, write plan), the package version and the model config's fingerprint."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from functools import cache
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from t2mem.policy import T2MemPolicy
from t2mem_protos import messages
from t2mem_protos.calls import MAX_EPISODE_ID_LENGTH, PROTOCOL_VERSION
from t2mem_server.frontend import Limits
from t2mem_sessions import SessionStore


@cache  # a distribution lookup costs ~0.3 ms: not on every Metadata call
def server_version() -> str:
    try:
        return version("t2mem")
    except PackageNotFoundError:
        return "0+unknown"


def config_fingerprint(policy: T2MemPolicy) -> str:
    """Hash of the model config (and of the memory mode when it is off: pi0.5 is another model
    of the same weights): snapshots carry it and refuse to load into another model."""
    text = json.dumps(policy.cfg.to_dict(), sort_keys=True)
    if not policy.memory_on:
        text += "|memory=off"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def metadata_reply(
    policy: T2MemPolicy,
    store: SessionStore,
    limits: Limits,
    *,
    execution_horizon: int,
    write_stride: int,
    max_batch: int,
) -> messages.Metadata:
    """The Metadata reply without timings (it does not change while the server runs; the write
    plan is the policy's at the time of the call: build it after ``plan_writes``)."""
    cfg = policy.cfg
    caps = store.stats()["capacity"]
    size = cfg.vision.image_size
    return messages.Metadata(
        protocol_version=PROTOCOL_VERSION,
        server_version=server_version(),
        model_name=cfg.name,
        model_fingerprint=store.spec.fingerprint,
        cameras=tuple(messages.CameraSpec(c, size, size) for c in cfg.cameras),
        proprio_dim=cfg.proprio_dim,
        action_dim=cfg.action_dim,
        action_pad_dim=cfg.action_pad_dim,
        prediction_horizon=cfg.horizon,
        execution_horizon=execution_horizon,
        write_stride=write_stride,
        max_prompt_tokens=cfg.max_prompt_tokens,
        state_bytes=store.spec.nbytes,
        session_budget=messages.SessionBudget(
            caps["device"]["episodes"],
            caps["host"]["episodes"],
            caps["disk"]["episodes"],
            store.config.idle_ttl_s or 0.0,
        ),
        max_batch=max_batch,
        max_request_bytes=limits.max_request_bytes,
        max_restore_bytes=limits.max_restore_bytes,
        max_episode_id_length=MAX_EPISODE_ID_LENGTH,
        write_plan=write_plan_message(policy.write_plan.as_dict()),
    )


def write_plan_message(plan: Mapping[str, Any]) -> messages.WritePlan:
    """The policy's write plan (``WritePlan.as_dict()``) as the protocol's message."""
    return messages.WritePlan(
        mode=plan["mode"],
        ranges=tuple(
            messages.WriteRange(r["min_batch"], r["max_batch"] or 0, r["path"]) for r in plan["ranges"]
        ),
        measured=tuple(
            messages.WriteTiming(m["batch"], m["fused_ms"], m["torch_ms"]) for m in plan["measured"]
        ),
        reason=plan["reason"],
        cpu=plan["cpu"],
        isa=plan["isa"],
        kernel=plan["kernel"],
        threads=plan["threads"],
    )


def metadata_fields(reply: messages.Metadata) -> dict[str, Any]:
    """The Metadata reply's fields without its timings (openpi's metadata frame, the presets)."""
    return {k: getattr(reply, k) for k in reply.__dataclass_fields__ if k != "timings"}
