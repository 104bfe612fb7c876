"""``T2MemClient`` bookkeeping with a scripted transport (no server): step numbers, prompts,
horizon overrides, ending episodes, retries of End."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pytest

from client import EpisodeExpired, EpisodeNotFound, RetryPolicy, T2MemClient, T2MemError, Unavailable
from client.messages import (
    ActReply,
    CameraSpec,
    EndReply,
    Metadata,
    ObserveReply,
    ResetReply,
    SessionBudget,
)

META = Metadata(
    protocol_version=1, server_version="0", model_name="tiny", model_fingerprint="f",
    cameras=(CameraSpec("front", 8, 8), CameraSpec("wrist", 8, 8)), proprio_dim=5, action_dim=5,
    prediction_horizon=64, execution_horizon=32, write_stride=16, max_prompt_tokens=48, state_bytes=1,
    session_budget=SessionBudget(), max_batch=1, max_request_bytes=1 << 20, max_restore_bytes=1 << 20,
    max_episode_id_length=256,
)  # fmt: skip


class ScriptedTransport:
    """Answers every call like a healthy server; ``fail`` maps a method to errors raised first."""

    def __init__(self, fail: Mapping[str, list[Exception]] | None = None) -> None:
        self.requests: list[tuple[str, dict[str, Any]]] = []
        self.fail = {k: list(v) for k, v in (fail or {}).items()}
        self.closed = False
        self.meta = META

    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any:
        self.requests.append((method, dict(request)))
        if self.fail.get(method):
            raise self.fail[method].pop(0)
        step = request.get("step", 0)
        replies: dict[str, Callable[[], Any]] = {
            "Metadata": lambda: self.meta,
            "Reset": lambda: ResetReply(request["episode_id"], 0, True),
            "Observe": lambda: ObserveReply(request["episode_id"], step, True, False),
            "Act": lambda: ActReply(
                request["episode_id"],
                step,
                np.full((64, 5), step, np.float32) + np.arange(64)[:, None],
                True,
                False,
            ),
            "End": lambda: EndReply(request["episode_id"]),
        }
        return replies[method]()

    def close(self) -> None:
        self.closed = True


def client_with(transport: ScriptedTransport, **kwargs: Any) -> T2MemClient:
    return T2MemClient(
        "scripted", transport, retry_policy=RetryPolicy(retries=2, base_s=0.0, max_s=0.0), **kwargs
    )


def obs(state: Any = None, **extra: Any) -> dict[str, Any]:
    images = {c: np.zeros((8, 8, 3), np.uint8) for c in ("front", "wrist")}
    return {"images": images, "state": np.zeros(5) if state is None else state, **extra}


def test_step_numbers_prompt_and_state_dtype() -> None:
    transport = ScriptedTransport()
    client = client_with(transport)
    episode = client.reset(prompt="press the button")
    assert episode.startswith("ep-") and client_with(ScriptedTransport()).reset() != episode
    actions = [client.act(obs()) for _ in range(33)]
    sent = [(m, r["step"], r.get("write")) for m, r in transport.requests if "step" in r]
    assert sent == [("Act", 0, True), ("Observe", 1, None), ("Act", 2, True)]
    first = next(r for m, r in transport.requests if m == "Act")["observation"]
    assert first["prompt"] == "press the button" and first["state"].dtype == np.float32
    assert [a[0] for a in actions[:3]] == [0.0, 1.0, 2.0] and actions[32][0] == 2.0  # chunk of step 2
    own = next(r for m, r in transport.requests if m == "Observe")["observation"]
    assert own["prompt"] == "press the button"
    client.observe(obs(prompt="its own prompt"))
    assert transport.requests[-1][1]["observation"]["prompt"] == "its own prompt"


def test_infer_does_not_move_the_act_loop() -> None:
    transport = ScriptedTransport()
    client = client_with(transport)
    client.reset()
    client.act(obs())
    chunk = client.infer(obs(), write=False)
    assert chunk.shape == (64, 5) and client.t == 1 and client.next_step == 2
    assert transport.requests[-1][1]["write"] is False
    assert client.act(obs())[0] == 1.0  # still the first chunk: its action 1


def test_horizon_overrides() -> None:
    transport = ScriptedTransport()
    client = client_with(transport, execution_horizon=8, write_stride=4)
    client.reset()
    for _ in range(13):
        client.act(obs())
    assert [m for m, r in transport.requests if "step" in r] == ["Act", "Observe", "Act", "Observe"]
    with pytest.raises(ValueError, match="execution_horizon"):
        client_with(ScriptedTransport(), execution_horizon=65).horizons  # noqa: B018


def test_reset_ends_the_previous_episode_and_the_context_manager_ends_the_last() -> None:
    transport = ScriptedTransport()
    with client_with(transport) as client:
        first = client.reset("a")
        client.reset("b")
    assert [(m, r["episode_id"]) for m, r in transport.requests if m in ("Reset", "End")] == [
        ("Reset", first), ("End", "a"), ("Reset", "b"), ("End", "b"),
    ]  # fmt: skip
    assert transport.closed and client.episode_id is None


def test_a_retried_end_that_finds_no_episode_succeeded() -> None:
    transport = ScriptedTransport(
        {"End": [Unavailable("cut"), EpisodeNotFound("episode_id: no episode 'a'")]}
    )
    client = client_with(transport)
    client.reset("a")
    client.end()  # the first attempt took effect before the connection broke
    assert client.episode_id is None
    transport = ScriptedTransport({"End": [EpisodeNotFound("episode_id: no episode 'a'")]})
    client = client_with(transport)
    client.reset("a")
    with pytest.raises(EpisodeNotFound):
        client.end()


def test_reset_after_the_server_dropped_the_episode() -> None:
    transport = ScriptedTransport({"End": [EpisodeExpired("episode_id: episode 'a' expired after 5 s idle")]})
    client = client_with(transport)
    client.reset("a")
    assert client.reset("b") == "b"  # the expired episode's End is not an error for the next reset


def test_other_protocol_versions_are_refused() -> None:
    transport = ScriptedTransport()
    transport.meta = dataclasses.replace(META, protocol_version=2)
    with pytest.raises(T2MemError, match="protocol_version: expected 1, got 2"):
        client_with(transport).metadata  # noqa: B018


def test_calls_need_an_episode() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        client_with(ScriptedTransport()).act(obs())
