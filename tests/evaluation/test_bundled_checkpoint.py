"""The bundled checkpoint: what the server serves by default, small, documented, and its memory
matters on held-out VideoUnmask episodes (the full figures: ``make bench-eval``)."""

from __future__ import annotations

import json

from t2mem.checkpoint import load
from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_client.tasks import make
from t2mem_evaluation.cli import task_facts
from t2mem_evaluation.conditions import conflicting_donors, run_condition
from t2mem_evaluation.runner import noise_seed
from t2mem_server.cli import DEFAULT_CKPT

SEEDS = [100_000, 100_001]  # held out: the training episodes are seeds 0..119


def test_bundled_checkpoint_is_small_and_documented():
    files = {p.name: p.stat().st_size for p in DEFAULT_CKPT.iterdir()}
    assert {"config.json", "model.safetensors", "norm_stats.json", "README.md"} <= set(files)
    assert sum(files.values()) <= 20 * 2**20, files
    assert json.loads((DEFAULT_CKPT / "config.json").read_text())["config"]["name"] == "tiny"
    policy = load(DEFAULT_CKPT)
    stats = json.loads((DEFAULT_CKPT / "norm_stats.json").read_text())
    assert policy.cfg.name == "tiny"
    # trained normalization, not the identity a random checkpoint carries
    assert set(policy.norm_stats.actions.std or (1.0,)) != {1.0}, stats


def test_bundled_memory_carries_the_binding():
    pool = list(range(100_100, 100_130))
    facts = task_facts("VideoUnmask", "easy", [*SEEDS, *pool])
    donors = conflicting_donors(SEEDS, lambda s: (facts[s]["colour"], facts[s]["cup"]), pool)
    env = make("VideoUnmask", image_size=64)
    with LocalServer.start(None, ["--threads", "1"]) as server:  # no --ckpt: the bundled default
        with T2MemClient(server.address("grpc"), "grpc") as client:
            assert client.metadata.model_name == "tiny"
            for s in SEEDS:
                ns = noise_seed(s, 0)
                normal = run_condition("normal", env, client, s, 0, ns)
                assert normal.success, normal
                # the prompted colour's donor memory points at another cup: the policy follows it
                swapped = run_condition("conflict", env, client, s, 0, ns, donor=donors[s])
                assert not swapped.success, swapped
    env.close()
