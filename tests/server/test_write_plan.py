"""The serving write's plan (chosen at start-up) is in Metadata on both transports and in /metrics."""

from __future__ import annotations

import httpx
import pytest

from t2mem_client import T2MemClient


@pytest.fixture(scope="module")
def pinned(serve):
    server = serve("--fused-write", "off")
    yield server
    server.terminate()


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_metadata_names_the_write_path_of_every_batch_size(pinned, transport):
    address = pinned.grpc_target if transport == "grpc" else pinned.http_url
    with T2MemClient(address, transport=transport) as policy:
        plan = policy.metadata.write_plan
    assert plan.mode == "off" and plan.ranges and plan.ranges[0].min_batch == 1
    assert {r.path for r in plan.ranges} == {"torch"}  # pinned off: never the fused kernel
    assert plan.path_for(1) == plan.path_for(64) == "torch"
    assert plan.cpu and plan.threads >= 1


def test_metrics_carry_the_plan(pinned):
    text = httpx.get(f"{pinned.http_url}/metrics").text
    assert 't2mem_write_path{max_batch="",min_batch="1",path="torch"} 1.0' in text, text[-2000:]
