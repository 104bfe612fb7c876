"""A T2Mem checkpoint served by openpi's own server: ``openpi_server.WebsocketPolicyServer`` (the
PyPI ``openpi-server`` wheel) with ``T2MemBasePolicy``, an openpi ``BasePolicy`` over the policy.

This is the peer ``make bench-peers`` measures t2mem against: the server a robot team would run
instead, on the same checkpoint, the same openpi preset and the same compute per request. openpi's
server handles each request on its event loop: it unpacks the frame (``openpi_client.msgpack_numpy``),
calls ``policy.infer(obs)`` there (the model runs on the loop, one request at a time across every
connection) and packs the reply.

``T2MemBasePolicy.infer`` is one Act of t2mem's openpi port with its write off: the same preset
mapping (``t2mem_server.openpi_presets``), the same validation and prompt tokens
(``ObservationRules``), the same resize with padding (``prepare_checked``) and ``policy.act``
against the checkpoint's initial fast state (W0: a fresh episode's memory, never written: openpi's
server has no episodes to keep it in). t2mem's control keys (``t2mem/write`` ...) are accepted and
ignored, so both servers can take the same frames, but for ``t2mem/noise_seed``: the same initial
noise as t2mem's Act with that seed (``t2mem_server.steps.seeded_noise``), so the two servers'
actions can be compared exactly. Its Acts run on ``--threads``, as t2mem's batches of one row do
(``t2mem_server.act_threads``: only batches of 3 rows or more may run on more), through the denoise
loop ``t2mem-serve`` installs by default (``--denoise-graphs auto``: on a CPU the traced loop of
``t2mem.traced`` where it is not slower at start-up; a batch of one row is never split).

    python -m t2mem_loadtest.openpi_peer --ckpt checkpoints/tiny-unmask-frozen-vlm --port 8000 --preset libero
"""

from __future__ import annotations

import argparse
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from openpi_client.base_policy import BasePolicy

from t2mem.checkpoint import load
from t2mem.graphs import INSTALL_MODES
from t2mem.policy import T2MemPolicy
from t2mem_server.app import install_denoise_loop
from t2mem_server.cli import DEFAULT_CKPT
from t2mem_server.observations import ObservationRules
from t2mem_server.openpi_presets import PRESETS, CheckpointShapes, ObservationMap
from t2mem_server.openpi_ws import CONTROL_KEYS
from t2mem_server.steps import seeded_noise


def checkpoint_shapes(policy: T2MemPolicy) -> CheckpointShapes:
    """What an ``ObservationMap`` needs of the policy: its cameras, image size and state size."""
    cfg = policy.cfg
    return CheckpointShapes(cfg.name, tuple(cfg.cameras), cfg.vision.image_size, cfg.proprio_dim)


class T2MemBasePolicy(BasePolicy):
    """openpi's ``BasePolicy`` over a ``T2MemPolicy``: ``infer(obs)`` maps an openpi request dict of
    ``preset`` and returns ``{"actions": float32 [horizon, action_dims]}`` (see the module docstring).

    Cost per call: the preset mapping (views), one validation and tokenization, the resize of each
    camera not at the model's size, and the model's Act at batch 1 (prefix, memory reads, the
    denoise loop). Not thread-safe (openpi's server calls it from its event loop only).
    """

    def __init__(self, policy: T2MemPolicy, preset: str = "libero") -> None:
        self.policy = policy
        self.mapping = ObservationMap(preset, checkpoint_shapes(policy))
        self.rules = ObservationRules.for_policy(policy)
        self.states = policy.init_states()  # W0, batch 1: never written

    def infer(self, obs: dict) -> dict:
        keys = {k: v for k, v in obs.items() if k not in CONTROL_KEYS}
        mapped = self.mapping.observation(keys)
        checked = self.rules.check(mapped)
        batch = self.policy.prepare_checked([checked], [checked.token_ids])
        seed, cfg = obs.get("t2mem/noise_seed"), self.policy.cfg
        noise = None if seed is None else seeded_noise(int(seed), cfg.horizon, cfg.action_pad_dim)[None]
        result = self.policy.act(batch, self.states, noise=noise)
        actions = result.actions[0].detach().to("cpu", torch.float32).numpy()
        return {"actions": self.mapping.actions(actions, mapped)}

    def metadata(self) -> dict[str, Any]:
        """The metadata frame openpi's server sends on connect."""
        cfg = self.policy.cfg
        return {
            "model_name": cfg.name,
            "preset": self.mapping.name,
            "cameras": self.mapping.camera_keys,
            "action_horizon": cfg.horizon,
        }


def free_port(host: str = "127.0.0.1") -> int:
    """A port free at the time of the call (openpi's server cannot bind port 0 and report it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def warm_up(adapter: T2MemBasePolicy, frame: Mapping[str, Any]) -> None:
    """One ``infer`` before the server listens (the first call allocates)."""
    adapter.infer(dict(frame))


def _warm_up_frame(adapter: T2MemBasePolicy) -> dict[str, Any]:
    """A request of the adapter's preset at the model's image size (zeros, a zero state)."""
    preset, shapes = PRESETS.get(adapter.mapping.name), adapter.mapping.shapes
    size = shapes.image_size
    if preset is None:
        images = {c: np.zeros((size, size, 3), np.uint8) for c in shapes.cameras}
        return {"images": images, "state": np.zeros(shapes.proprio_dim, np.float32), "prompt": ""}
    frame: dict[str, Any] = {}
    for key in preset.cameras[: len(shapes.cameras)]:
        image = np.zeros((3, size, size) if preset.channel_first else (size, size, 3), np.uint8)
        target = frame
        for part in key[:-1]:
            target = target.setdefault(part, {})
        target[key[-1]] = image
    parts = preset.state
    for i, key in enumerate(parts):  # the first parts share the state; the last takes one value
        n = shapes.proprio_dim - (len(parts) - 1) if i == 0 else 1
        frame[key[0]] = np.zeros(n, np.float64)
    frame["prompt"] = ""
    return frame


def main(argv: list[str] | None = None) -> None:
    from openpi_server import WebsocketPolicyServer  # the dev extra's wheel (the Makefile's setup)

    p = argparse.ArgumentParser(
        prog="python -m t2mem_loadtest.openpi_peer", description=__doc__.splitlines()[0]
    )
    p.add_argument("--ckpt", type=Path, default=DEFAULT_CKPT, help="checkpoint directory")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--preset", choices=sorted(PRESETS), default="libero", help="openpi request keys")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument(
        "--denoise-graphs",
        choices=INSTALL_MODES,
        default="auto",
        help="the denoise loop (t2mem-serve's flag)",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    policy = load(args.ckpt)
    loop = install_denoise_loop(policy, args.denoise_graphs, max_batch=1, workers=args.threads)
    print(f"openpi-peer: denoise loop: {loop}", flush=True)
    adapter = T2MemBasePolicy(policy, args.preset)
    warm_up(adapter, _warm_up_frame(adapter))
    print(f"openpi-peer: {adapter.mapping.describe()} on {args.host}:{args.port}", flush=True)
    WebsocketPolicyServer(
        adapter, host=args.host, port=args.port, metadata=adapter.metadata()
    ).serve_forever()


if __name__ == "__main__":
    main()
