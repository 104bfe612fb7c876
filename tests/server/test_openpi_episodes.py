"""VideoUnmask episodes through openpi's own client package against the bundled checkpoint, side by
side with t2mem's SDK, both through one real ``t2mem-serve`` process (gRPC for the SDK, the openpi
port with the LIBERO preset for ``openpi_client``).

The openpi loop is a LIBERO-style robot loop: ``WebsocketClientPolicy`` + ``ActionChunkBroker``
(``action_horizon`` = the server's execution horizon), the observation under LIBERO's keys. What
it adds through t2mem's optional request keys: the demonstration prefix as ``t2mem/observe``
frames at the write stride (the first with ``reset`` and an ``episode_id``), the midpoint write
of each chunk as one more ``t2mem/observe`` frame, and ``t2mem/noise_seed`` = seed + step (the
SDK's rule). The server then sees the same calls as from the SDK's default schedule.

``python tests/server/test_openpi_episodes.py N`` runs the larger comparison (N seeds, and the
plain loop without the midpoint writes and seeds) and prints the success counts.
"""

from __future__ import annotations

import os
import re
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

from openpi_client.action_chunk_broker import ActionChunkBroker  # noqa: E402
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from client.rollout import run_episode  # noqa: E402
from client.schedule import demo_frames  # noqa: E402
from client.sdk import T2MemClient  # noqa: E402
from evaluation.runner import noise_seed  # noqa: E402

BUNDLED = Path(__file__).resolve().parents[2] / "checkpoints" / "tiny-videounmask"
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")  # openpi_client's
FIRST_SEED = 100_000  # held out (training used seeds 0..119)
OPENPI_LINE = re.compile(r"openpi listening on wss?://(\S+):(\d+)")


@dataclass(frozen=True)
class Episode:
    seed: int
    success: bool
    steps: int
    first_chunk: np.ndarray  # the first Act's actions [prediction_horizon, action_dim]


def libero(obs: Mapping[str, Any]) -> dict[str, Any]:
    """A VideoUnmask observation under LIBERO's keys (front -> image, wrist -> wrist_image)."""
    return {
        "observation/image": obs["images"]["front"],
        "observation/wrist_image": obs["images"]["wrist"],
        "observation/state": np.asarray(obs["state"], dtype=np.float64),  # as LIBERO's loop sends it
        "prompt": obs["prompt"],
    }


class RecordingPolicy:
    """``WebsocketClientPolicy.infer`` keeping the first actions it saw (the broker's inner policy)."""

    def __init__(self, policy: WebsocketClientPolicy) -> None:
        self.policy = policy
        self.first_chunk: np.ndarray | None = None

    def infer(self, obs: dict) -> dict:
        reply = self.policy.infer(obs)
        if self.first_chunk is None and "actions" in reply:
            self.first_chunk = np.array(reply["actions"])
        return reply

    def reset(self) -> None:
        self.policy.reset()


def openpi_episode(
    env: Any,
    policy: WebsocketClientPolicy,
    seed: int,
    sample_seed: int | None,
    meta: Mapping[str, Any],
    *,
    midpoint_writes: bool = True,
) -> Episode:
    """One episode through openpi's client: prefix as observe frames, then the broker's loop."""
    obs, info = env.reset(seed=seed, difficulty="easy")
    stride, execution = meta["write_stride"], meta["execution_horizon"]
    start = {"reset": True, "episode_id": f"openpi-test-{seed}-{sample_seed}"}
    for i in demo_frames(len(info["demo"]), stride):
        frame = {**info["demo"][i], "prompt": obs["prompt"]}
        policy.infer({**libero(frame), "t2mem/observe": True, **start})
        start = {}
    recorder = RecordingPolicy(policy)
    broker = ActionChunkBroker(recorder, action_horizon=execution)
    steps = 0
    while True:
        request = libero(obs)
        if sample_seed is not None:
            request["t2mem/noise_seed"] = sample_seed + steps
        if midpoint_writes and steps % execution != 0 and steps % stride == 0:
            policy.infer({**libero(obs), "t2mem/observe": True})
        action = broker.infer(request)["actions"]
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            assert recorder.first_chunk is not None
            return Episode(seed, bool(info["success"]), steps, recorder.first_chunk)


def sdk_episode(env: Any, client: T2MemClient, seed: int, sample_seed: int) -> Episode:
    first: list[np.ndarray] = []
    act = client.act

    def recording_act(obs: Mapping[str, Any]) -> np.ndarray:
        action = act(obs)
        if not first:
            first.append(np.array(client._chunk.actions))  # the chunk the first act executes
        return action

    client.act = recording_act  # type: ignore[method-assign]
    try:
        r = run_episode(env, client, seed, "easy", noise_seed=sample_seed)
    finally:
        del client.act
    return Episode(seed, r.success, r.steps, first[0])


def openpi_address(lines: list[str], timeout_s: float = 10.0) -> tuple[str, int]:
    """The openpi port a t2mem-serve printed (``openpi listening on ws://HOST:PORT``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in list(lines):
            m = OPENPI_LINE.search(line)
            if m:
                return m.group(1), int(m.group(2))
        time.sleep(0.05)
    raise AssertionError("no 'openpi listening on' line:\n" + "".join(lines))


def compare(
    grpc_target: str, ws_host: str, ws_port: int, seeds: list[int], make_env: Callable[[], Any], plain: bool
) -> dict[str, list[Episode]]:
    """Each seed through the SDK and through openpi's client (and the plain loop if ``plain``)."""
    env = make_env()
    out: dict[str, list[Episode]] = {"sdk": [], "openpi": [], "openpi-plain": []}
    try:
        with T2MemClient(grpc_target, "grpc") as client:
            for seed in seeds:
                out["sdk"].append(sdk_episode(env, client, seed, noise_seed(seed, 0)))
        policy = WebsocketClientPolicy(ws_host, ws_port)
        meta = policy.get_server_metadata()
        for seed in seeds:
            out["openpi"].append(openpi_episode(env, policy, seed, noise_seed(seed, 0), meta))
            if plain:
                out["openpi-plain"].append(
                    openpi_episode(env, policy, seed, None, meta, midpoint_writes=False)
                )
        policy._ws.close()
    finally:
        env.close()
    return out


@pytest.fixture(scope="module")
def bundled_server(serve):
    server = serve("--ckpt", str(BUNDLED), "--openpi-port", "0", "--openpi-preset", "libero")
    return server, openpi_address(server.lines)


def _make_env() -> Any:
    from client.tasks import make

    return make("VideoUnmask", image_size=64)


def test_openpi_client_succeeds_as_often_as_the_sdk(bundled_server) -> None:
    server, (host, port) = bundled_server
    seeds = list(range(FIRST_SEED, FIRST_SEED + 3))
    runs = compare(server.grpc_target, host, port, seeds, _make_env, plain=False)
    sdk, openpi = runs["sdk"], runs["openpi"]
    # The same calls (steps, writes, seeds, observations) reach the same engine: the first chunk of
    # every episode is the SDK's, and so is every outcome.
    for a, b in zip(sdk, openpi):
        np.testing.assert_allclose(b.first_chunk, a.first_chunk, rtol=0, atol=1e-5)
    assert [(e.success, e.steps) for e in openpi] == [(e.success, e.steps) for e in sdk]
    assert sum(e.success for e in sdk) >= 2  # the checkpoint's memory works (148/150 in its README)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from client.local_server import LocalServer

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    args = ["--openpi-port", "0", "--openpi-preset", "libero", "--threads", "1"]
    with LocalServer.start(BUNDLED, args) as local:
        host, port = openpi_address(local.output)
        started = time.perf_counter()
        result = compare(
            local.grpc_address, host, port, list(range(FIRST_SEED, FIRST_SEED + n)), _make_env, True
        )
        wall = time.perf_counter() - started
    for name, episodes in result.items():
        wins = sum(e.success for e in episodes)
        print(f"{name:13s} {wins}/{len(episodes)} succeeded")
    same = sum(a.success == b.success and a.steps == b.steps for a, b in zip(result["sdk"], result["openpi"]))
    print(f"sdk vs openpi: {same}/{n} episodes with the same outcome and length; {wall:.0f} s")
