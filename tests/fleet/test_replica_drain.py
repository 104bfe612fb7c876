"""A replica's drain stores every episode with unstored steps (``--store-every`` large: none by
write-through), so the store then holds exactly the state the episode had."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_server.shared_store import SharedStore, start_embedded


def test_drain_stores_the_unstored_steps(tmp_path: Path) -> None:
    redis_server, url = start_embedded(str(tmp_path / "store.db"))
    try:
        args = ["--threads", "1", "--store", url, "--store-every", "1000", "--replica-id", "replica-d"]
        server = LocalServer.start(args=args)
        try:
            client = T2MemClient(server.grpc_address)  # not closed: closing would end the episode
            meta = client.metadata
            size, dim = meta.cameras[0].height, meta.proprio_dim
            obs = {
                "images": {
                    c.name: np.full((size, size, 3), 7 * i, np.uint8) for i, c in enumerate(meta.cameras)
                },
                "state": np.zeros(dim, np.float32),
                "prompt": "pick the cup",
            }
            episode = client.reset("ep-drain")
            client.observe(obs)
            client.infer(obs, write=True, noise_seed=1)
            client.observe(obs)
            expected = client.snapshot().data
            shared = SharedStore(url, "reader")
            assert shared.stored(episode) != expected  # only the Reset was stored (every 1000 steps)
        finally:
            assert server.stop() == 0
        assert shared.stored(episode) == expected
        assert "stored 1 episodes with unstored steps" in "\n".join(server.output)
    finally:
        redis_server.shutdown()


def test_store_every_must_be_positive() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "t2mem_server.cli", "--store-every", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "--store-every: expected an integer >= 1, got 0" in result.stderr
