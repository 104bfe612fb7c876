"""The bundled checkpoint: what the server serves by default, small, documented, and the episodes
its model card reports replay as recorded (the full figures: ``make bench-eval``)."""

from __future__ import annotations

import json
from pathlib import Path

from t2mem.checkpoint import load
from t2mem_client.local_server import LocalServer
from t2mem_client.sdk import T2MemClient
from t2mem_client.tasks import make
from t2mem_evaluation.conditions import run_condition
from t2mem_evaluation.runner import noise_seed
from t2mem_server.cli import DEFAULT_CKPT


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


CARD_EVAL = DEFAULT_CKPT / "eval" / "vu-easyc" / "eval.json"  # the model card's VideoUnmask table


def robust_seeds(doc: dict, n: int = 2) -> list[int]:
    """Card seeds (layouts never trained on) that succeeded with memory and failed with the
    conflicting donor memory for every sampling seed."""
    by = {}
    for o in doc["outcomes"]:
        by.setdefault((o["condition"], o["seed"]), []).append(o["success"])
    seeds = sorted({s for c, s in by if c == "normal"})
    return [s for s in seeds if all(by[("normal", s)]) and not any(by.get(("conflict", s), [True]))][:n]


def test_bundled_memory_carries_the_binding():
    """Two of the card's untrained easy-continuous layouts, replayed with sampling seed 0: the
    memory of the prefix picks the right cup, a donor's memory (the colour under another cup)
    the wrong one."""
    doc = json.loads(Path(CARD_EVAL).read_text())
    assert doc["meta"]["difficulty"] == "easy-continuous" and doc["meta"]["held_out"]["trained_on"] == []
    seeds = robust_seeds(doc)
    assert len(seeds) == 2, "the card's evaluation has no such seeds"
    env = make("VideoUnmask", image_size=64)
    with LocalServer.start(None, ["--threads", "1"]) as server:  # no --ckpt: the bundled default
        with T2MemClient(server.address("grpc"), "grpc") as client:
            assert client.metadata.model_name == "tiny"
            for s in seeds:
                ns = noise_seed(s, 0)
                normal = run_condition("normal", env, client, s, 0, ns, difficulty="easy-continuous")
                assert normal.success, normal
                donor = doc["donors"][str(s)]
                swapped = run_condition(
                    "conflict", env, client, s, 0, ns, difficulty="easy-continuous", donor=donor
                )
                assert not swapped.success, swapped
    env.close()
