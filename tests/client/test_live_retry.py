"""A connection cut after the server has run a request but before its reply arrives: the client
re-sends the same step, the server answers from its cache, and nothing is written twice.

The ``proxy`` fixture (tests/client/conftest.py, ``CuttingProxy``) forwards TCP between the client
and the live server and, once armed, drops both connections at the first byte of the next reply.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from safetensors.numpy import load as load_safetensors

from t2mem_client import CallRecord, RetryPolicy, T2MemClient

MakeClient = Callable[..., T2MemClient]


def fast_state(client: T2MemClient) -> dict[str, np.ndarray]:
    tensors = load_safetensors(client.snapshot().data)
    tensors.pop("reply", None)
    return tensors


def run_calls(client: T2MemClient, observations: list[dict[str, Any]], cut: Any | None, at: str) -> Any:
    """Act (step 0, with its write), Observe (step 1), Observe (step 2); cut the reply of ``at``."""
    client.reset(prompt="lift the cup hiding the red cube")
    assert client.metadata.prediction_horizon == 64  # fetched before the cut
    if cut is not None and at == "Act":
        cut.armed.set()
    chunk = client.infer(observations[0], write=True, noise_seed=11)
    if cut is not None and at == "Observe":
        cut.armed.set()
    client.observe(observations[1])
    client.observe(observations[2])
    return chunk


@pytest.mark.parametrize("at", ["Act", "Observe"])
def test_cut_connection_is_retried_once_and_writes_once(
    make_client: MakeClient, proxy: Any, transport: str, at: str, observations: list[dict[str, Any]]
) -> None:
    address = f"127.0.0.1:{proxy.port}"
    records: list[CallRecord] = []
    policy = RetryPolicy(retries=5, base_s=0.05, max_s=0.5)
    cut_client = make_client(transport, address=address, retry_policy=policy, on_call=records.append)
    cut_chunk = run_calls(cut_client, observations, proxy, at)
    assert proxy.cuts == 1

    (retried,) = [r for r in records if r.attempts > 1]
    assert retried.method == at and retried.replayed  # the repeat was answered from the cache
    assert [r.step for r in records if r.step is not None] == [0, 1, 2]
    assert cut_client.snapshot().next_step == 3  # three steps, not four

    clean = make_client(transport)
    clean_chunk = run_calls(clean, observations, None, at)
    np.testing.assert_array_equal(cut_chunk, clean_chunk)
    cut_state, clean_state = fast_state(cut_client), fast_state(clean)
    assert all(np.array_equal(cut_state[k], clean_state[k]) for k in clean_state)

    # One more write changes the state, so a double write would have shown above.
    clean.observe(observations[1])
    assert not all(np.array_equal(cut_state[k], v) for k, v in fast_state(clean).items())
