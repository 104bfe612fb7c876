"""The protocol's errors surface as typed exceptions with the server's message, on both transports."""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from t2mem_client import (
    DeadlineExceeded,
    EpisodeNotFound,
    InvalidArgument,
    RetryPolicy,
    T2MemClient,
    T2MemError,
    Unauthenticated,
    Unavailable,
    WrongStep,
)
from t2mem_protos.wire import WireError

MakeClient = Callable[..., T2MemClient]
pytestmark = pytest.mark.parametrize("transport", ["grpc", "http"])


def observation(prompt: str = "press the button") -> dict[str, Any]:
    rng = np.random.default_rng(0)
    return {
        "images": {cam: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for cam in ("front", "wrist")},
        "state": np.zeros(5, dtype=np.float32),
        "prompt": prompt,
    }


def test_wrong_step_names_the_expected_step(make_client: MakeClient, transport: str) -> None:
    client = make_client(transport)
    client.reset()
    client.observe(observation())
    client.next_step = 5  # out of step with the server
    with pytest.raises(WrongStep, match="expected step 1") as info:
        client.observe(observation())
    assert info.value.expected == 1
    assert isinstance(info.value, T2MemError) and info.value.attempts == 1  # not retried
    client.next_step = 0  # a repeat of the last completed step is answered, not refused
    assert client.observe(observation()).replayed


def test_unknown_episode(make_client: MakeClient, transport: str) -> None:
    client = make_client(transport)
    client.reset()
    client.end()
    client.episode_id = "never-reset"
    with pytest.raises(EpisodeNotFound, match="never-reset"):
        client.observe(observation())
    client.episode_id = None


def test_invalid_field_is_named(make_client: MakeClient, transport: str) -> None:
    client = make_client(transport)
    client.reset()
    with pytest.raises(InvalidArgument, match="observation.prompt") as info:
        client.act(observation("word " * 500))  # over max_prompt_tokens: refused by the server
    assert info.value.field == "observation.prompt"
    assert client.next_step == 0 and client.t == 0  # nothing advanced
    bad = observation()
    bad["images"]["front"] = bad["images"]["front"][:, :, :2]
    with pytest.raises(WireError, match="observation.images.front"):  # refused before sending
        client.act(bad)


def test_missing_token(make_client: MakeClient, transport: str) -> None:
    client = make_client(transport, token=None)
    with pytest.raises(Unauthenticated, match="authorization"):
        client.reset()


def test_unreachable_server_is_retried_then_unavailable(make_client: MakeClient, transport: str) -> None:
    with socket.create_server(("127.0.0.1", 0)) as sock:
        port = sock.getsockname()[1]  # closed again before the client connects
    policy = RetryPolicy(retries=2, base_s=0.01, max_s=0.05)
    client = make_client(transport, address=f"127.0.0.1:{port}", retry_policy=policy, timeout_s=5.0)
    with pytest.raises(Unavailable) as info:
        client.reset()
    assert info.value.attempts == 3


def test_deadline(make_client: MakeClient, transport: str) -> None:
    client = make_client(transport, retries=0)
    client.reset()
    assert client.metadata.action_dim == 5  # fetched with the normal deadline
    client.timeout_s = 1e-4
    with pytest.raises(DeadlineExceeded):
        client.act(observation())
