"""``T2MemClient`` bookkeeping with a scripted transport (no server): step numbers, prompts,
horizon overrides, ending episodes, retries of End; the background lane (writes off the control
loop, errors on the next call, dropped calls, copies) and latency-hiding replans."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pytest

from t2mem_client import (
    EpisodeExpired,
    EpisodeNotFound,
    InvalidArgument,
    RetryPolicy,
    T2MemClient,
    T2MemError,
    Unavailable,
    WrongStep,
)
from t2mem_protos.messages import (
    ActReply,
    CameraSpec,
    EndReply,
    Metadata,
    ObserveReply,
    ResetReply,
    SessionBudget,
)

META = Metadata(
    protocol_version=1, server_version="0", model_name="tiny", model_fingerprint="f",
    cameras=(CameraSpec("front", 8, 8), CameraSpec("wrist", 8, 8)), proprio_dim=5, action_dim=5,
    prediction_horizon=64, execution_horizon=32, write_stride=16, max_prompt_tokens=48, state_bytes=1,
    session_budget=SessionBudget(), max_batch=1, max_request_bytes=1 << 20, max_restore_bytes=1 << 20,
    max_episode_id_length=256,
)  # fmt: skip


class ScriptedTransport:
    """Answers every call like a healthy server; ``fail`` maps a method to errors raised first."""

    def __init__(self, fail: Mapping[str, list[Exception]] | None = None) -> None:
        self.requests: list[tuple[str, dict[str, Any]]] = []
        self.fail = {k: list(v) for k, v in (fail or {}).items()}
        self.closed = False
        self.meta = META

    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any:
        self.requests.append((method, dict(request)))
        if self.fail.get(method):
            raise self.fail[method].pop(0)
        step = request.get("step", 0)
        replies: dict[str, Callable[[], Any]] = {
            "Metadata": lambda: self.meta,
            "Reset": lambda: ResetReply(request["episode_id"], 0, True),
            "Observe": lambda: ObserveReply(request["episode_id"], step, True, False),
            "Act": lambda: ActReply(
                request["episode_id"],
                step,
                np.full((64, 5), step, np.float32) + np.arange(64)[:, None],
                True,
                False,
            ),
            "End": lambda: EndReply(request["episode_id"]),
        }
        return replies[method]()

    def close(self) -> None:
        self.closed = True


def client_with(transport: ScriptedTransport, **kwargs: Any) -> T2MemClient:
    return T2MemClient(
        "scripted", transport, retry_policy=RetryPolicy(retries=2, base_s=0.0, max_s=0.0), **kwargs
    )


def obs(state: Any = None, **extra: Any) -> dict[str, Any]:
    images = {c: np.zeros((8, 8, 3), np.uint8) for c in ("front", "wrist")}
    return {"images": images, "state": np.zeros(5) if state is None else state, **extra}


def test_step_numbers_prompt_and_state_dtype() -> None:
    transport = ScriptedTransport()
    client = client_with(transport)
    episode = client.reset(prompt="press the button")
    assert episode.startswith("ep-") and client_with(ScriptedTransport()).reset() != episode
    actions = [client.act(obs()) for _ in range(33)]
    sent = [(m, r["step"], r.get("write")) for m, r in transport.requests if "step" in r]
    assert sent == [("Act", 0, True), ("Observe", 1, None), ("Act", 2, True)]
    first = next(r for m, r in transport.requests if m == "Act")["observation"]
    assert first["prompt"] == "press the button" and first["state"].dtype == np.float32
    assert [a[0] for a in actions[:3]] == [0.0, 1.0, 2.0] and actions[32][0] == 2.0  # chunk of step 2
    own = next(r for m, r in transport.requests if m == "Observe")["observation"]
    assert own["prompt"] == "press the button"
    client.observe(obs(prompt="its own prompt"))
    assert transport.requests[-1][1]["observation"]["prompt"] == "its own prompt"


def test_infer_does_not_move_the_act_loop() -> None:
    transport = ScriptedTransport()
    client = client_with(transport)
    client.reset()
    client.act(obs())
    chunk = client.infer(obs(), write=False)
    assert chunk.shape == (64, 5) and client.t == 1 and client.next_step == 2
    assert transport.requests[-1][1]["write"] is False
    assert client.act(obs())[0] == 1.0  # still the first chunk: its action 1


def test_horizon_overrides() -> None:
    transport = ScriptedTransport()
    client = client_with(transport, execution_horizon=8, write_stride=4)
    client.reset()
    for _ in range(13):
        client.act(obs())
    client.wait()  # the write of step 12 went to the background lane
    assert [m for m, r in transport.requests if "step" in r] == ["Act", "Observe", "Act", "Observe"]
    with pytest.raises(ValueError, match="execution_horizon"):
        client_with(ScriptedTransport(), execution_horizon=65).horizons  # noqa: B018


def test_reset_ends_the_previous_episode_and_the_context_manager_ends_the_last() -> None:
    transport = ScriptedTransport()
    with client_with(transport) as client:
        first = client.reset("a")
        client.reset("b")
    assert [(m, r["episode_id"]) for m, r in transport.requests if m in ("Reset", "End")] == [
        ("Reset", first), ("End", "a"), ("Reset", "b"), ("End", "b"),
    ]  # fmt: skip
    assert transport.closed and client.episode_id is None


def test_a_retried_end_that_finds_no_episode_succeeded() -> None:
    transport = ScriptedTransport(
        {"End": [Unavailable("cut"), EpisodeNotFound("episode_id: no episode 'a'")]}
    )
    client = client_with(transport)
    client.reset("a")
    client.end()  # the first attempt took effect before the connection broke
    assert client.episode_id is None
    transport = ScriptedTransport({"End": [EpisodeNotFound("episode_id: no episode 'a'")]})
    client = client_with(transport)
    client.reset("a")
    with pytest.raises(EpisodeNotFound):
        client.end()


def test_reset_after_the_server_dropped_the_episode() -> None:
    transport = ScriptedTransport({"End": [EpisodeExpired("episode_id: episode 'a' expired after 5 s idle")]})
    client = client_with(transport)
    client.reset("a")
    assert client.reset("b") == "b"  # the expired episode's End is not an error for the next reset


def test_other_protocol_versions_are_refused() -> None:
    transport = ScriptedTransport()
    transport.meta = dataclasses.replace(META, protocol_version=2)
    with pytest.raises(T2MemError, match="protocol_version: expected 1, got 2"):
        client_with(transport).metadata  # noqa: B018


def test_calls_need_an_episode() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        client_with(ScriptedTransport()).act(obs())


GATE_TIMEOUT_S = 20.0  # a gate never opened fails the test instead of hanging it


class GatedTransport(ScriptedTransport):
    """``ScriptedTransport`` whose calls of a gated method wait until the test opens the gate."""

    def __init__(self, gated: tuple[str, ...], fail: Mapping[str, list[Exception]] | None = None) -> None:
        super().__init__(fail)
        self.gates = {m: threading.Event() for m in gated}
        self.pending_seen: list[int] = []
        self.client: T2MemClient | None = None

    def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any:
        if self.client is not None:
            self.pending_seen.append(self.client.pending)
        gate = self.gates.get(method)
        if gate is not None and not gate.wait(GATE_TIMEOUT_S):
            raise RuntimeError(f"{method}: gate not opened")
        return super().call(method, request, timeout_s)


def tagged(t: int) -> dict[str, Any]:
    """An observation whose state names its control step."""
    return obs(state=np.array([t, 0, 0, 0, 0], np.float32))


def stepped(transport: ScriptedTransport) -> list[tuple[str, int, int]]:
    """(method, step, control step of the observation) of every Act / Observe sent."""
    return [(m, r["step"], int(r["observation"]["state"][0])) for m, r in transport.requests if "step" in r]


def test_the_midpoint_write_does_not_block_act() -> None:
    transport = GatedTransport(("Observe",))
    records: list[Any] = []
    client = client_with(transport, on_call=records.append)
    client.reset()
    actions = [client.act(tagged(t)) for t in range(32)]  # Observe of step 16 held on the wire
    assert client.pending == 1 and [a[0] for a in actions[16:18]] == [16.0, 17.0]
    transport.gates["Observe"].set()
    client.act(tagged(32))  # the boundary waits for the write, then sends its Act
    assert stepped(transport) == [("Act", 0, 0), ("Observe", 1, 16), ("Act", 2, 32)]
    assert [(r.method, r.background) for r in records if r.step is not None] == [
        ("Act", False), ("Observe", True), ("Act", False),
    ]  # fmt: skip


def test_a_failed_background_write_surfaces_on_the_next_call_and_rewinds_the_step() -> None:
    refused = WrongStep("step: expected 7, got 1", {"expected": 7})
    transport = GatedTransport(("Observe",), {"Observe": [refused]})
    client = client_with(transport)
    client.reset()
    for t in range(32):
        client.act(tagged(t))
    transport.gates["Observe"].set()  # the write fails now, after act has moved on
    with pytest.raises(WrongStep) as info:
        client.act(tagged(32))  # the boundary waits for the lane: the error is raised here
    assert info.value is refused and info.value.details["expected"] == 7
    assert client.t == 32 and client.next_step == 1 and client.pending == 0
    client.act(tagged(32))  # the episode goes on from the failed step
    assert stepped(transport) == [("Act", 0, 0), ("Observe", 1, 16), ("Act", 1, 32)]


def test_calls_behind_a_failed_one_are_dropped_unsent() -> None:
    transport = GatedTransport(
        ("Observe",), {"Observe": [InvalidArgument("observation.state: expected ...")]}
    )
    client = client_with(transport)
    client.reset()
    frames = [tagged(i) for i in range(64)]
    assert client.observe_demo(frames) == [8, 24, 40, 56]  # queued, the first held on the wire
    assert client.pending == 4 and client.next_step == 4
    transport.gates["Observe"].set()
    with pytest.raises(InvalidArgument, match="observation.state"):
        client.wait()
    assert stepped(transport) == [("Observe", 0, 8)] and client.next_step == 0 and client.pending == 0
    client.observe_demo(frames)  # the lane works again
    client.wait()
    assert [s for _, s, _ in stepped(transport)] == [0, 0, 1, 2, 3]


def test_max_in_flight_bounds_the_lane() -> None:
    transport = GatedTransport(())
    client = client_with(transport, max_in_flight=2)
    transport.client = client
    client.reset()
    client.observe_demo([tagged(i) for i in range(160)])  # 10 frames at stride 16
    assert client.pending <= 2
    client.wait()
    assert len(stepped(transport)) == 10 and max(transport.pending_seen) <= 2
    with pytest.raises(ValueError, match="max_in_flight"):
        client_with(ScriptedTransport(), max_in_flight=0)


def test_background_observations_are_copies() -> None:
    transport = GatedTransport(("Observe",))
    client = client_with(transport)
    client.reset()
    frame = tagged(8)
    client.observe_demo([frame] * 9)  # frame 8 only
    frame["state"][0] = -1.0
    frame["images"]["front"][:] = 255
    transport.gates["Observe"].set()
    client.wait()
    sent = transport.requests[-1][1]["observation"]
    assert sent["state"][0] == 8.0 and sent["images"]["front"].max() == 0


def test_replan_lead_requests_early_and_splices_by_time() -> None:
    transport = ScriptedTransport()
    client = client_with(transport, replan_lead=5)
    client.reset(noise_seed=100)
    actions = {}
    for t in range(65):
        if t in (31, 63):
            client.wait()  # the early chunk has arrived by its boundary (replies here are instant)
        actions[t] = client.act(tagged(t))
    client.wait()
    # Writes of steps 0, 16, 32, 48, 64 as without a lead; chunks requested at 27 and 59, no write on them.
    assert stepped(transport) == [
        ("Act", 0, 0), ("Observe", 1, 16), ("Act", 2, 27), ("Observe", 3, 32),
        ("Observe", 4, 48), ("Act", 5, 59), ("Observe", 6, 64),
    ]  # fmt: skip
    acts = [r for m, r in transport.requests if m == "Act"]
    assert [(r["write"], r["noise_seed"]) for r in acts] == [(True, 100), (False, 127), (False, 159)]
    assert actions[31][0] == 31.0  # chunk of step 0, action 31
    assert actions[32][0] == 2 + 5 and actions[58][0] == 2 + 31  # chunk of step 2 anchored at 27
    assert actions[64][0] == 5 + 5  # chunk of step 5 anchored at 59


def test_a_late_chunk_leaves_the_robot_on_the_previous_one() -> None:
    transport = GatedTransport(())
    client = client_with(transport, replan_lead=5)
    client.reset()
    client.act(tagged(0))
    transport.gates["Act"] = threading.Event()  # every later Act is held
    late = [client.act(tagged(t))[0] for t in range(1, 41)]
    assert late == [float(t) for t in range(1, 41)]  # chunk of step 0 runs on past its 32 actions
    transport.gates["Act"].set()
    client.wait()
    assert client.act(tagged(41))[0] == 2 + 41 - 27  # spliced in by time once received


def test_auto_lead_from_the_measured_act_latency_and_the_control_rate() -> None:
    class SlowActs(ScriptedTransport):
        def call(self, method: str, request: Mapping[str, Any], timeout_s: float) -> Any:
            if method == "Act":
                time.sleep(0.05)  # a lower bound on the measured latency
            return super().call(method, request, timeout_s)

    def first_early_act(control_hz: float) -> int:
        transport = SlowActs()
        client = client_with(transport, replan_lead="auto", control_hz=control_hz)
        client.reset()
        for t in range(32):
            client.act(tagged(t))
        client.wait()
        return next(s for m, _, s in stepped(transport)[1:] if m == "Act")

    assert first_early_act(1000.0) == 1  # >= 51 ticks of 1 ms: capped at 31 ticks before 32
    assert first_early_act(0.001) == 30  # far below one tick of 1000 s: rounded up to 1, plus 1
    with pytest.raises(ValueError, match="replan_lead"):
        T2MemClient("scripted", ScriptedTransport(), replan_lead=0)
    with pytest.raises(ValueError, match=r"ticks in 1\.\.31"):
        client_with(ScriptedTransport(), replan_lead=32).reset()
