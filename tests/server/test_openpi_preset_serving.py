"""Served through the openpi port, each preset's chunk is the in-process policy's chunk.

For LIBERO, DROID and ALOHA: a random three-camera checkpoint with openpi's camera names and the
preset's state size (DROID's and ALOHA's with the discretized state in the prompt, as their
pi0.5 configs), ``t2mem-serve --openpi-preset P`` (LIBERO and ALOHA with ``--memory off``, pi0.5;
DROID with the memory on), one request from openpi's own client with a fixed noise seed; the
reply's actions must equal ``ObservationMap.actions`` of the policy's actions on the preset's
mapped observation (padding camera masked, ALOHA's state in pi0's space), computed here.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from t2mem import checkpoint
from t2mem.config import get_config
from t2mem.normalize import NormStats
from t2mem.policy import T2MemPolicy
from t2mem_server.openpi_presets import CheckpointShapes, ObservationMap
from t2mem_server.steps import seeded_noise

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")
CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
CASES = {  # preset: (state dim, action dim, state in the prompt, memory)
    "libero": (8, 7, False, "off"),
    "droid": (8, 8, True, "on"),
    "aloha": (14, 14, True, "off"),
}
NOISE_SEED = 5


def request(preset: str, rng: np.random.Generator) -> dict:
    def img(*shape: int) -> np.ndarray:
        return rng.integers(0, 256, shape, dtype=np.uint8)

    if preset == "libero":
        return {"observation/image": img(48, 64, 3), "observation/wrist_image": img(48, 64, 3),
                "observation/state": rng.normal(size=8), "prompt": "put the bowl on the plate"}  # fmt: skip
    if preset == "droid":
        return {"observation/exterior_image_1_left": img(45, 80, 3),
                "observation/wrist_image_left": img(45, 80, 3),
                "observation/joint_position": rng.normal(size=7),
                "observation/gripper_position": 0.3, "prompt": "open the drawer"}  # fmt: skip
    state = np.r_[rng.normal(size=6), 0.4, rng.normal(size=6), 0.7]
    return {"images": {"cam_high": img(3, 48, 64), "cam_left_wrist": img(3, 48, 64)}, "state": state,
            "prompt": "fold the towel"}  # fmt: skip


def make_checkpoint(directory: Path, preset: str) -> Path:
    state_dim, action_dim, in_prompt, _ = CASES[preset]
    cfg = dataclasses.replace(
        get_config("tiny"), cameras=CAMERAS, proprio_dim=state_dim, action_dim=action_dim,
        state_in_prompt=in_prompt, max_prompt_tokens=96, horizon=10,
    )  # fmt: skip
    stats = NormStats.from_dict(
        {
            "mode": "quantile",
            "state": {"q01": [-2.0] * state_dim, "q99": [2.0] * state_dim},
            "actions": {"q01": [-1.0] * action_dim, "q99": [3.0] * action_dim},
        },
        state_dim,
        action_dim,
    )
    return checkpoint.save(T2MemPolicy(cfg, norm_stats=stats, seed=3), directory)


def serve(ckpt: Path, preset: str, memory: str, ready: Path) -> tuple[subprocess.Popen, int, list[str]]:
    cmd = [str(Path(sys.executable).with_name("t2mem-serve")), "--ckpt", str(ckpt), "--threads", "1"]
    cmd += ["--grpc-port", "0", "--http-port", "0", "--openpi-port", "0", "--openpi-preset", preset]
    cmd += ["--memory", memory, "--ready-file", str(ready)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    deadline = time.monotonic() + 90
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("t2mem-serve did not become ready:\n" + "".join(lines))
        time.sleep(0.05)
    return proc, json.loads(ready.read_text())["openpi"]["port"], lines


@pytest.mark.parametrize("preset", sorted(CASES))
def test_openpi_port_chunk_equals_the_in_process_chunk(tmp_path, preset):
    _, _, _, memory = CASES[preset]
    ckpt = make_checkpoint(tmp_path / "ckpt", preset)
    req = request(preset, np.random.default_rng(11))
    proc, port, lines = serve(ckpt, preset, memory, tmp_path / "ready.json")
    try:
        client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        served = np.asarray(client.infer({**req, "reset": True, "t2mem/noise_seed": NOISE_SEED})["actions"])
    finally:
        proc.terminate()
        proc.wait(30)
    assert any(f"memory {memory}" in line for line in lines), "".join(lines)
    policy = checkpoint.load(ckpt, memory=memory)
    cfg = policy.cfg
    mapping = ObservationMap(
        preset, CheckpointShapes(cfg.name, cfg.cameras, cfg.vision.image_size, cfg.proprio_dim)
    )
    obs = mapping.observation(req)
    assert obs["image_mask"]["right_wrist_0_rgb"] is False  # the padding camera (ALOHA: a missing wrist)
    noise = seeded_noise(NOISE_SEED, cfg.horizon, cfg.action_pad_dim)[None]
    with torch.no_grad():
        res = policy.act(policy.prepare([obs]), policy.new_state(1), noise=noise)
    want = mapping.actions(res.actions[0].numpy(), obs)
    assert served.shape == want.shape == (cfg.horizon, CASES[preset][1])
    np.testing.assert_allclose(served, want, rtol=0, atol=1e-6)
    # the padding camera is masked, not seen: an image there would change nothing
    shown = dict(
        obs, images={**obs["images"], "right_wrist_0_rgb": np.full_like(obs["images"]["base_0_rgb"], 200)}
    )
    with torch.no_grad():
        again = policy.act(policy.prepare([shown]), policy.new_state(1), noise=noise).actions
    torch.testing.assert_close(again, res.actions, rtol=0, atol=0)
