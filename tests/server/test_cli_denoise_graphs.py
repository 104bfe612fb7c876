"""``t2mem-serve --denoise-graphs``: the denoise loop's buckets, warmed up before ``ready``.

On a CPU: ``auto`` takes the traced loop where it is not slower than the eager one, else the
unpadded loop (a log line says why), ``traced`` warms 1 row and the widest split up, ``eager``
pads to the buckets and warms each up, ``graph`` is refused before the model loads. The CUDA
capture itself needs a CUDA device (``loadtest/gpu_check.py``).
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from t2mem.testing import tiny_policy
from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_server import app, cli


def test_default_is_auto():
    assert cli.parse_args([]).denoise_graphs == "auto"


def test_eager_warms_every_bucket_up_to_max_batch():
    policy = tiny_policy(0)
    line = app.install_denoise_loop(policy, "eager", max_batch=4)
    assert policy.denoiser is not None and policy.denoiser.buckets == (1, 2, 4)
    assert line.startswith("eager, padded to batch buckets (1, 2, 4); warm-up ms per bucket: 1: ")
    assert list(policy.denoiser.last_warm_up_ms) == [1, 2, 4]


def test_auto_on_a_cpu_takes_the_traced_loop_or_says_why_not():
    policy = tiny_policy(0)
    line = app.install_denoise_loop(policy, "auto", max_batch=16, workers=2)
    if policy.denoiser is None:  # the start-up measurement found the trace slower here
        assert line == "eager, unpadded (auto: the traced loop failed its check or was slower; see the log)"
    else:
        assert policy.denoiser.mode == "traced" and policy.denoiser.workers == 2
        assert line.startswith(
            "traced (one TorchScript trace, any batch size; rows split over up to 2 threads; "
            "chosen by auto: at 1 row traced "
        )
        assert "; warm-up ms per rows: 1: " in line and ", 2: " in line


def test_traced_warms_one_row_and_the_widest_split():
    policy = tiny_policy(0)
    line = app.install_denoise_loop(policy, "traced", max_batch=16, workers=2)
    assert policy.denoiser.mode == "traced" and list(policy.denoiser.last_warm_up_ms) == [1, 2]
    assert line.startswith("traced (one TorchScript trace, any batch size; rows split over up to 2 threads)")
    assert policy.denoiser.last_split == (1, 1)  # the warm-up's 2 rows ran on the 2 workers


@pytest.mark.slow  # a t2mem-serve process
def test_graph_on_a_cpu_is_refused_before_loading():
    proc = subprocess.run(
        [sys.executable, "-m", "t2mem_server.cli", "--device", "cpu", "--denoise-graphs", "graph"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "--denoise-graphs graph: CUDA graphs need --device cuda, got cpu" in proc.stderr
    assert "model" not in proc.stdout  # nothing was loaded


def _output_through_ready(server: LocalServer, wait_s: float = 60.0) -> list[str]:
    """The server's output up to its ``ready`` line: the ready file comes first, and the output
    reaches ``server.output`` through a reader thread, so wait for the line (bounded)."""
    deadline = time.monotonic() + wait_s
    while not any(line.endswith("t2mem-serve: ready") for line in server.output):
        if time.monotonic() > deadline:
            raise AssertionError("no 'ready' line in the server's output: " + "\n".join(server.output))
        time.sleep(0.05)
    return list(server.output)


@pytest.mark.slow
def test_a_server_with_padded_buckets_serves_acts():
    with LocalServer.start(None, ["--device", "cpu", "--denoise-graphs", "eager", "--max-batch", "4"]) as srv:
        lines = _output_through_ready(srv)
        assert any("denoise loop: eager, padded to batch buckets (1, 2, 4)" in line for line in lines)
        with T2MemClient(srv.address("grpc")) as client:
            meta = client.metadata
            client.reset(prompt="pick")
            obs = {
                "images": {c.name: np.zeros((c.height, c.width, 3), np.uint8) for c in meta.cameras},
                "state": np.zeros(meta.proprio_dim, np.float32),
                "prompt": "pick",
            }
            action = client.act(obs)
    assert action.shape == (meta.action_dim,) and np.isfinite(action).all()
