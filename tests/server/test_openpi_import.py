"""End to end: ``t2mem-import`` of an openpi pi0.5 checkpoint (scaled-down, openpi's exact key
layout) -> ``t2mem-serve --ckpt`` -> served Acts equal the in-process policy's, over gRPC and HTTP.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from t2mem import checkpoint
from t2mem.config import get_config
from t2mem.openpi_layout import tiny_sentencepiece, write_openpi_checkpoint
from t2mem_client.local_server import LocalServer

IMPORT = [str(Path(sys.executable).with_name("t2mem-import"))]  # the installed console script
ATOL = 1e-4
RTOL = 1e-4
STATS = {
    "state": {"mean": [0.0] * 5, "std": [1.0] * 5, "q01": [-2.0] * 5, "q99": [2.0] * 5},
    "actions": {"mean": [0.0] * 5, "std": [1.0] * 5, "q01": [-0.5] * 5, "q99": [1.5] * 5},
}


def _noise(seed: int) -> torch.Tensor:
    """The noise recipe of protos/README.md (``noise_seed``), batch 1."""
    return torch.randn((64, 32), generator=torch.Generator(device="cpu").manual_seed(seed)).unsqueeze(0)


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("pi05")
    write_openpi_checkpoint(
        root / "openpi",
        get_config("tiny"),
        seed=11,
        norm_stats=STATS,
        tokenizer_model=tiny_sentencepiece(200),
    )
    out = root / "t2mem"
    done = subprocess.run(
        [
            *IMPORT,
            *("--openpi", str(root / "openpi"), "--config", "tiny", "--out", str(out)),
            *("--max-token-len", "48", "--discrete-state-input", "false"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "tensors mapped" in done.stdout
    return out


@pytest.fixture(scope="module")
def server(imported):
    with LocalServer.start(imported, args=["--threads", "1"]) as s:
        yield s


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_served_acts_equal_the_in_process_policy(imported, server, connect, make_obs, one_thread, frontend):
    client = connect(SimpleNamespace(grpc_target=server.grpc_address, http_url=server.http_address), frontend)
    ep = f"pi05-{frontend}"
    obs0, obs1 = make_obs(70, prompt="pick up the red cube"), make_obs(71, prompt="open the top drawer")
    client.reset(ep)
    a0 = client.act(ep, 0, obs0, write=True, noise_seed=3)["actions"]
    a1 = client.act(ep, 1, obs1, noise_seed=4)["actions"]
    client.end(ep)
    client.close()

    p = checkpoint.load(imported)
    assert p.cfg.tokenizer == "gemma" and p.norm_stats.mode == "quantile"
    states = p.new_state(1)
    r0 = p.act(p.prepare(obs0), states, noise=_noise(3), write=True)
    written = p.commit_write(r0.pending).states
    r1 = p.act(p.prepare(obs1), written, noise=_noise(4))
    np.testing.assert_allclose(a0, r0.actions[0].numpy(), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(a1, r1.actions[0].numpy(), rtol=RTOL, atol=ATOL)
    other = p.act(p.prepare(obs1), written, noise=_noise(5)).actions[0].numpy()
    assert np.abs(other - a1).max() > 100 * ATOL  # the comparison can fail
