"""Large requests off the event loop: a DROID-sized openpi frame (two 1280x720 cameras) is unpacked,
validated and resized on a decode thread (``t2mem_server.calls.OFF_LOOP_BYTES``), so while it
decodes the server's event loop still answers ``/healthz``, and the resize no longer waits in line
on the engine's thread. The actions are those of the policy computing the same frame itself.

Each stage is held (its function wrapped to wait for the test) until a ``/healthz`` request made
while it is held has been answered: were the stage on the event loop, that request could not be
answered and the test fails on it, not on a time."""

from __future__ import annotations

import asyncio
import threading

import httpx
import numpy as np
import pytest
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

import t2mem.observation
import t2mem_server.openpi_ws
from t2mem_server.calls import OFF_LOOP_BYTES, CallRunner
from t2mem_server.engine import Engine, EngineConfig
from t2mem_server.frontend import Limits
from t2mem_server.metrics import ServerMetrics
from t2mem_server.observations import ObservationRules
from t2mem_server.openpi_presets import CheckpointShapes, ObservationMap
from t2mem_server.openpi_ws import start_openpi
from t2mem_server.replies import ReplyCache
from t2mem_server.steps import seeded_noise
from t2mem_sessions import SessionStore, StoreConfig

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")
HELD_S = 10.0  # how long a held stage waits for the test's /healthz answer


def droid_frame(policy, width: int, height: int, seed: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observation/exterior_image_1_left": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        "observation/wrist_image_left": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        "observation/joint_position": rng.normal(size=policy.cfg.proprio_dim - 1),
        "observation/gripper_position": rng.normal(size=1),
        "prompt": "pick up the cube",
        "t2mem/write": False,
        "t2mem/noise_seed": 11,
    }


def droid_map(policy) -> ObservationMap:
    cfg = policy.cfg
    return ObservationMap(
        "droid", CheckpointShapes(cfg.name, tuple(cfg.cameras), cfg.vision.image_size, cfg.proprio_dim)
    )


class Held:
    """``module.name`` wrapped: each call records its thread, then waits until ``release``."""

    def __init__(self, module, name: str, monkeypatch) -> None:
        self.real = getattr(module, name)
        self.entered, self.release = threading.Event(), threading.Event()
        self.threads: list[str] = []
        self.released_in_time: list[bool] = []
        monkeypatch.setattr(module, name, self)

    def __call__(self, *args, **kwargs):
        self.threads.append(threading.current_thread().name)
        self.entered.set()
        self.released_in_time.append(self.release.wait(HELD_S))
        return self.real(*args, **kwargs)


@pytest.fixture
def engine_parts(reference_policy, one_thread):
    policy = reference_policy
    replies = ReplyCache.for_model(policy.cfg)
    spec = Engine.state_spec(policy)
    store = SessionStore(spec, policy.init_states(), StoreConfig(max_sessions=2), reply_check=replies.check)
    metrics = ServerMetrics(store)
    limits = Limits.for_state(16 << 20, spec.nbytes)
    engine = Engine(policy, store, EngineConfig(), metrics, replies=replies, limits=limits)
    runner = CallRunner(engine, ObservationRules.for_policy(policy), limits, metrics)
    engine.start()
    yield engine, runner, metrics
    asyncio.run(engine.drain())
    store.close()


def _serve_one_large_frame(policy, engine_parts, frame: dict, held: Held) -> tuple[np.ndarray, int | None]:
    """The frame's actions through the openpi front-end, and the status of a /healthz made while
    ``held`` holds its stage (None: not answered)."""
    engine, runner, metrics = engine_parts
    status: list[int | None] = []

    async def main():
        frontend = await start_openpi(
            runner, metrics, droid_map(policy), host="127.0.0.1", port=0, auth=None, tls=None
        )
        loop = asyncio.get_running_loop()

        def robot() -> np.ndarray:
            return WebsocketClientPolicy(host="127.0.0.1", port=frontend.port).infer(frame)["actions"]

        def probe() -> None:
            try:
                if held.entered.wait(HELD_S):
                    reply = httpx.get(f"http://127.0.0.1:{frontend.port}/healthz", timeout=3.0)
                    status.append(reply.status_code)
            except httpx.HTTPError:
                status.append(None)
            finally:
                held.release.set()

        try:
            actions, _ = await asyncio.gather(
                loop.run_in_executor(None, robot), loop.run_in_executor(None, probe)
            )
        finally:
            await frontend.stop(1.0)
        return actions

    actions = asyncio.run(main())
    return actions, status[0] if status else None


def _expected_actions(policy, frame: dict) -> np.ndarray:
    """The policy's own actions for the frame (its resize, the seed's noise, W0), DROID's 8 values."""
    mapping = droid_map(policy)
    obs = mapping.observation({k: v for k, v in frame.items() if not k.startswith("t2mem/")})
    noise = seeded_noise(frame["t2mem/noise_seed"], policy.cfg.horizon, policy.cfg.action_pad_dim)[None]
    result = policy.act(policy.prepare(obs), policy.init_states(), noise=noise)
    return mapping.actions(result.actions[0].numpy(), obs)


@pytest.mark.parametrize(
    "module, name",
    [(t2mem_server.openpi_ws, "unpack_frame"), (t2mem.observation, "resize_with_pad")],
    ids=["frame decode", "resize"],
)
def test_a_large_frame_decodes_off_the_event_loop(reference_policy, engine_parts, monkeypatch, module, name):
    policy = reference_policy
    frame = droid_frame(policy, 1280, 720)
    held = Held(module, name, monkeypatch)
    actions, healthz = _serve_one_large_frame(policy, engine_parts, frame, held)
    assert healthz == 200, f"/healthz was not answered while {name} ran (on the event loop)"
    assert held.released_in_time and all(held.released_in_time)
    assert "MainThread" not in held.threads  # asyncio.run's loop runs on the test's main thread
    assert "t2mem-engine" not in held.threads  # nor in line with the model on the engine's thread
    expected = _expected_actions(policy, frame)
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-5)


def test_the_decode_threads_resize_gives_the_engines_pixels(reference_policy):
    """``ObservationRules.resize`` (decode thread) gives the model the inputs the engine's own
    resize gives; a masked camera and an image already at the size are left as sent."""
    policy = reference_policy
    rules = ObservationRules.for_policy(policy)
    size = policy.cfg.vision.image_size
    rng = np.random.default_rng(0)
    front, wrist = policy.cfg.cameras[:2]
    sent = {
        "images": {
            front: rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8),
            wrist: rng.integers(0, 256, (180, 320, 3), dtype=np.uint8),
        },
        "state": rng.normal(size=policy.cfg.proprio_dim).astype(np.float32),
        "prompt": "pick",
    }
    checked = rules.check(sent)
    resized = rules.resize(checked)
    assert {c: img.shape for c, img in resized.images.items()} == {c: (size, size, 3) for c in (front, wrist)}
    ours = policy.prepare_checked([resized], [resized.token_ids])
    engine = policy.prepare_checked([checked], [checked.token_ids])
    assert torch.equal(ours.images, engine.images)
    masked = rules.check({**sent, "image_mask": {front: True, wrist: False}})
    kept = rules.resize(masked)
    assert kept.images[wrist] is masked.images[wrist]
    at_size = rules.check({**sent, "images": {front: resized.images[front], wrist: resized.images[wrist]}})
    assert rules.resize(at_size) is at_size


def test_small_requests_stay_on_the_loops_path():
    """The threshold: the 64x64 and 320x180 frames robots send are below it, 1280x720 above."""
    assert 2 * 180 * 320 * 3 < OFF_LOOP_BYTES < 2 * 720 * 1280 * 3
