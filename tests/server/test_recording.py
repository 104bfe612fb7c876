"""The recorder in process (``t2mem_server.recording``, ``t2mem_server.recorded``): calls in, a
LeRobotDataset v3.0 out; the bounds (a full queue drops calls and never blocks, the disk bound
pauses), a kill at every step of a commit, reopening, who an episode is from.

The calls are the protocol's own typed requests and replies (``t2mem_protos``), fed through
the hook's two entries as the call runner does; the server process itself is
``test_recording_server.py``.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from prometheus_client import CollectorRegistry

from t2mem.train import lerobot, mixture
from t2mem_protos.calls import CALLS, ActRequest, ObserveRequest, ResetRequest, SetWritesRequest
from t2mem_protos.messages import ActReply, EndReply, ObserveReply, ResetReply, RestoreReply, SetWritesReply
from t2mem_server.auth import Authenticator, TokenSource
from t2mem_server.calls import CallContext
from t2mem_server.observations import CheckedObservation
from t2mem_server.recorded import (
    PARTIAL_DIR,
    RecordedDataset,
    RecordingError,
    RecordSpec,
    read_episodes,
    seed_from_column,
    seed_to_column,
)
from t2mem_server.recording import ByteQueue, RecordConfig, Recorder, principal_name

CAMERAS = ("front", "wrist")
P, A, H = 5, 5, 8
TOKEN = "a-long-secret-token-0123456789abcdef"
SPEC = RecordSpec(CAMERAS, (), P, A, H)
SOURCE = {
    "t2mem/checkpoint": "sha256:" + "ab" * 32,
    "t2mem/model_fingerprint": "0123456789abcdef",
    "t2mem/serving": {
        "threads": 1,
        "write_plan": {"ranges": [{"min_batch": 1, "max_batch": None, "path": "torch"}]},
    },
}


def sample(registry: CollectorRegistry, name: str, **labels: str) -> float:
    value = registry.get_sample_value(name, labels or None)
    return 0.0 if value is None else value


class Robot:
    """One client's calls as the call runner hands them to the hook: parsed requests, replies."""

    def __init__(
        self, recorder: Recorder, episode_id: str, *, size: int = 16, seed: int = 0, token: str | None = TOKEN
    ):
        self.rec, self.ep, self.size = recorder, episode_id, size
        self.rng = np.random.default_rng(seed)
        self.ctx = CallContext("grpc", "ipv4:127.0.0.1:5000", f"Bearer {token}" if token else None)
        self.step, self.writes, self.sent_actions = 0, True, {}

    def obs(self, image_mask: dict[str, bool] | None = None) -> CheckedObservation:
        images = {c: self.rng.integers(0, 256, (self.size, self.size, 3), dtype=np.uint8) for c in CAMERAS}
        state = self.rng.normal(size=P).astype(np.float32)
        return CheckedObservation(images, state, f"task of {self.ep}", [1, 2, 3], image_mask)

    def _call(self, name: str, request: Any, reply: Any) -> Any:
        request = self.rec.admit(CALLS[name], request)
        self.rec.finished(CALLS[name])
        self.rec.record(CALLS[name], request, reply, {"total_ms": 1.5, "decode_ms": 0.25}, self.ctx)
        return request

    def reset(self, disable_writes: bool = False, keep_step: bool = False) -> None:
        self.writes = not disable_writes
        self.step = self.step if keep_step else 0
        self._call(
            "Reset",
            ResetRequest(self.ep, disable_writes, keep_step),
            ResetReply(self.ep, self.step, self.writes),
        )

    def observe(self, **kw: Any) -> None:
        self._call(
            "Observe",
            ObserveRequest(self.ep, self.step, self.obs(**kw)),
            ObserveReply(self.ep, self.step, self.writes, False),
        )
        self.step += 1

    def act(self, write: bool = True, noise_seed: int | None = None, replayed: bool = False) -> ActRequest:
        actions = self.rng.normal(size=(H, A)).astype(np.float32)
        req = ActRequest(self.ep, self.step, self.obs(), write, noise_seed)
        reply = ActReply(self.ep, self.step, actions, write and self.writes, replayed)
        req = self._call("Act", req, reply)
        self.sent_actions[self.step] = actions
        self.step += 0 if replayed else 1
        return req

    def set_writes(self, enabled: bool) -> None:
        self.writes = enabled
        self._call("SetWrites", SetWritesRequest(self.ep, enabled), SetWritesReply(self.ep, enabled))

    def restore(self) -> None:
        req = CALLS["Restore"].request(self.ep, b"snapshot bytes", True)
        self._call("Restore", req, RestoreReply(self.ep, self.step, self.writes))

    def end(self) -> None:
        self._call("End", CALLS["End"].request(self.ep), EndReply(self.ep))


def recorder(root: Path, registry: CollectorRegistry | None = None, **config: Any) -> Recorder:
    auth = Authenticator(TokenSource.from_value(TOKEN, "--token"))
    rec = Recorder(
        RecordConfig(root, **config), SPEC, SOURCE, principal=principal_name(auth),
        registry=registry or CollectorRegistry(),
    )  # fmt: skip
    rec.start()
    return rec


def one_episode(rec: Recorder, ep: str, seed: int = 0) -> Robot:
    r = Robot(rec, ep, seed=seed)
    r.reset()
    r.observe()
    r.act()
    r.observe()
    r.act(noise_seed=(1 << 64) - 3)
    r.end()
    return r


# ---------------------------------------------------------------------------------------------
# What is recorded


def test_an_episode_becomes_frames_interventions_and_facts(tmp_path):
    rec = recorder(tmp_path / "rec")
    r = Robot(rec, "ep-1")
    r.reset(disable_writes=True)
    r.observe()  # before the first Act: the demonstration prefix
    r.observe(image_mask={"wrist": False})
    seeded = r.act(write=True, noise_seed=12345)
    r.set_writes(True)
    drawn = r.act(write=True)  # no seed: the hook draws one
    r.act(write=False, replayed=True)  # a retry answered from the cache: no new frame
    r.reset(keep_step=True)
    r.observe()
    r.end()
    rec.close()
    [ep] = list(read_episodes(tmp_path / "rec"))
    assert [f.step for f in ep.frames] == [0, 1, 2, 3, 4]
    assert [f.act for f in ep.frames] == [False, False, True, True, False]
    assert [f.wrote for f in ep.frames] == [False, False, False, True, True]
    assert [f.writes_enabled for f in ep.frames] == [False, False, False, True, True]
    assert ep.frames[2].noise_seed == seeded.noise_seed == 12345
    assert drawn.noise_seed is not None and ep.frames[3].noise_seed == drawn.noise_seed
    assert ep.frames[1].image_mask == {"front": True, "wrist": False} and ep.frames[0].image_mask is None
    for step in (2, 3):
        assert ep.frames[step].actions.tobytes() == r.sent_actions[step].tobytes()
    assert [(iv["call"], iv["at_frame"]) for iv in ep.interventions] == [
        ("reset", 0), ("set_writes", 3), ("reset", 4), ("end", 5),
    ]  # fmt: skip
    assert ep.interventions[0]["disable_writes"] is True and ep.interventions[2]["keep_step"] is True
    assert ep.interventions[0]["timings_ms"]["total_ms"] == 1.5
    assert (ep.finish, ep.complete, ep.dropped_calls) == ("end", True, 0)
    assert ep.principal == f"token:{_fingerprint(TOKEN)}" and ep.checkpoint == SOURCE["t2mem/checkpoint"]
    table = pq.read_table(tmp_path / "rec/data/chunk-000/file-000.parquet")
    assert table.column("demonstration").to_pylist() == [True, True, False, False, False]
    assert table.column("t2mem.timings_ms").to_pylist()[0][-1] == 1.5  # total_ms, the last field
    rows = pq.read_table(tmp_path / "rec/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert rows[0]["t2mem/retries"] == 1


def _fingerprint(token: str) -> str:
    import hashlib

    return hashlib.sha256(token.encode()).hexdigest()[:8]


def test_no_file_of_a_recording_holds_the_token(tmp_path):
    rec = recorder(tmp_path / "rec")
    one_episode(rec, "ep")
    rec.close()
    for path in (tmp_path / "rec").rglob("*"):
        if path.is_file():
            assert TOKEN.encode() not in path.read_bytes(), path


def test_the_images_and_states_are_kept_bit_for_bit(tmp_path):
    rec = recorder(tmp_path / "rec")
    r = Robot(rec, "ep")
    sent = []
    r.reset()
    for _ in range(3):
        obs = r.obs()
        sent.append(obs)
        req = ActRequest("ep", r.step, obs, True, 7)
        rec.record(
            CALLS["Act"], req, ActReply("ep", r.step, np.zeros((H, A), np.float32), True, False), {}, r.ctx
        )
        r.step += 1
    r.end()
    rec.close()
    [ep] = list(read_episodes(tmp_path / "rec"))
    for frame, obs in zip(ep.frames, sent):
        assert all(np.array_equal(frame.images[c], obs.images[c]) for c in CAMERAS)
        assert frame.state.tobytes() == obs.state.tobytes() and frame.prompt == obs.prompt


def test_seeds_past_two_to_the_63_survive_the_int64_column():
    for seed in (0, 1, (1 << 63) - 1, 1 << 63, (1 << 64) - 1):
        assert seed_from_column(seed_to_column(seed)) == seed
        assert -(1 << 63) <= seed_to_column(seed) < 1 << 63


def test_admit_fills_only_a_missing_act_seed(tmp_path):
    rec = recorder(tmp_path / "rec")
    obs = Robot(rec, "x").obs()
    given = ActRequest("x", 0, obs, True, 99)
    assert rec.admit(CALLS["Act"], given) is given
    seeds = {rec.admit(CALLS["Act"], ActRequest("x", 0, obs)).noise_seed for _ in range(20)}
    assert len(seeds) == 20 and all(0 <= s < 1 << 64 for s in seeds)
    observe = ObserveRequest("x", 0, obs)
    assert rec.admit(CALLS["Observe"], observe) is observe
    rec.close()


def test_what_is_not_written_is_counted(tmp_path):
    registry = CollectorRegistry()
    rec = recorder(tmp_path / "rec", registry)
    one_episode(rec, "first")  # fixes the image size: 16 x 16
    r = Robot(rec, "writes-only")
    r.reset()
    r.observe()
    r.end()
    big = Robot(rec, "bigger-images", size=24)
    big.reset()
    big.act()
    big.end()
    rec.close()
    assert [e.episode_id for e in read_episodes(tmp_path / "rec")] == ["first"]
    assert sample(registry, "t2mem_record_episodes_total", outcome="written") == 1
    assert sample(registry, "t2mem_record_episodes_total", outcome="no_act") == 1
    assert sample(registry, "t2mem_record_episodes_total", outcome="image_shape") == 1
    assert not list((tmp_path / "rec" / PARTIAL_DIR).glob("*"))


def test_an_episode_ends_at_a_new_reset_at_idle_and_at_the_drain(tmp_path):
    clock = [1000.0]
    rec = Recorder(RecordConfig(tmp_path / "rec", idle_s=5.0), SPEC, SOURCE, clock=lambda: clock[0])
    rec.start()
    a = Robot(rec, "a")
    a.reset()
    a.act()
    a.reset()  # a new episode of the same ID: the first one is finished
    a.act()
    b = Robot(rec, "b")
    b.reset()
    b.act()
    clock[0] += 10.0  # "a" and "b" idle past 5 s
    deadline = time.monotonic() + 10
    while sum(1 for _ in _rows(tmp_path / "rec")) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    c = Robot(rec, "c")
    c.reset()
    c.act()
    rec.close()
    finishes = {
        (r["t2mem/episode_id"], r["t2mem/finish"], r["t2mem/complete"]) for r in _rows(tmp_path / "rec")
    }
    assert finishes == {
        ("a", "reset", False),
        ("a", "idle", False),
        ("b", "idle", False),
        ("c", "drain", False),
    }


def _rows(root: Path) -> list[dict[str, Any]]:
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    return pq.read_table(path).to_pylist() if path.is_file() else []


# ---------------------------------------------------------------------------------------------
# Readers: LeRobot's layout, t2mem-train's


def test_the_recording_reads_as_lerobot_does(tmp_path):
    rec = recorder(tmp_path / "rec")
    for i in range(3):
        one_episode(rec, f"ep-{i}", seed=i)
    rec.close()
    root = tmp_path / "rec"
    info = json.loads((root / "meta/info.json").read_text())
    assert (info["codebase_version"], info["total_episodes"], info["total_frames"]) == ("v3.0", 3, 12)
    data = pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet"))])
    assert data.column("index").to_pylist() == list(range(12))  # hf_dataset[idx] in file order
    assert data.column("episode_index").to_pylist() == [i for i in range(3) for _ in range(4)]
    for key, feature in info["features"].items():
        assert key in data.column_names, key
        if feature["dtype"] == "image":
            assert set(data.column(key).type.names) == {"bytes", "path"}
    episodes = pa.concat_tables(
        [pq.read_table(p) for p in sorted((root / "meta/episodes").glob("*/*.parquet"))]
    )
    assert episodes.column("dataset_from_index").to_pylist() == [0, 4, 8]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["observation.state"]["count"] == [12] and len(stats["observation.images.front"]["mean"]) == 3


def test_t2mem_train_reads_the_recording(tmp_path):
    rec = recorder(tmp_path / "rec")
    one_episode(rec, "ep-0")
    one_episode(rec, "ep-1", seed=1)
    rec.close()
    [dataset], _ = mixture.load_sources([str(tmp_path / "rec")])
    assert [(e.demo_frames, e.steps) for e in dataset.episodes] == [(1, 3), (1, 3)]
    assert dataset.manifest.cameras == CAMERAS and dataset.manifest.action_dim == A
    act = dataset.episodes[0].actions  # [steps, A]: an Act's first action, an Observe's zeros
    assert np.all(act[1] == 0) and np.any(act[0] != 0)


# ---------------------------------------------------------------------------------------------
# Bounds


def test_byte_queue_refuses_past_its_bound_without_blocking():
    q = ByteQueue(100)
    assert q.put("a", 60) and not q.put("b", 60) and q.put("c", 40)
    assert q.bytes == 100
    assert q.get(0.01) == "a" and q.put("d", 60)
    big = ByteQueue(10)
    assert big.put("alone", 1000)  # an item alone always goes in
    assert ByteQueue(1).get(0.01) is None


def test_a_full_queue_drops_calls_never_blocks_and_marks_the_episode(tmp_path, caplog):
    registry = CollectorRegistry()
    rec = Recorder(
        RecordConfig(tmp_path / "rec", queue_bytes=2 * 16 * 16 * 3 * 3), SPEC, SOURCE, registry=registry
    )
    r = Robot(rec, "ep")  # the writer is not started: nothing leaves the queue
    with caplog.at_level(logging.WARNING, "t2mem.record"):
        started = time.perf_counter()
        r.reset()
        for _ in range(6):
            r.act()
        r.end()
        elapsed = time.perf_counter() - started
    assert elapsed < 5.0  # a full queue returns at once (a blocked put would never return here)
    dropped = sample(registry, "t2mem_record_dropped_calls_total")
    assert dropped >= 4
    assert "recording queue full" in caplog.text
    rec.start()
    rec.close()
    [row] = _rows(tmp_path / "rec")
    assert row["t2mem/complete"] is False and row["t2mem/dropped_calls"] >= 1


def test_the_writer_waits_while_a_call_is_in_the_engine(tmp_path):
    registry = CollectorRegistry()
    rec = recorder(tmp_path / "rec", registry, defer_s=30.0)
    busy = rec.admit(CALLS["Act"], ActRequest("other", 0, None, True, 1))  # in the engine
    one_episode(rec, "ep-0")
    time.sleep(1.0)
    assert not (tmp_path / "rec" / PARTIAL_DIR).is_dir() or not any(
        (tmp_path / "rec" / PARTIAL_DIR).iterdir()
    )
    assert sample(registry, "t2mem_record_queue_bytes") > 0  # every call waits in the queue
    rec.finished(CALLS["Act"])  # the engine is idle: the writer goes on
    assert busy.noise_seed == 1
    deadline = time.monotonic() + 30
    while sample(registry, "t2mem_record_episodes_total", outcome="written") < 1:
        assert time.monotonic() < deadline, "not written once the engine was idle"
        time.sleep(0.05)
    rec.close()
    assert [e.episode_id for e in read_episodes(tmp_path / "rec")] == ["ep-0"]


def test_a_busy_engine_delays_the_writer_by_at_most_defer_s(tmp_path):
    registry = CollectorRegistry()
    rec = recorder(tmp_path / "rec", registry, defer_s=0.05)
    rec.admit(CALLS["Act"], ActRequest("other", 0, None, True, 1))  # never finished
    one_episode(rec, "ep-0")
    deadline = time.monotonic() + 30
    while sample(registry, "t2mem_record_episodes_total", outcome="written") < 1:
        assert time.monotonic() < deadline, "a busy engine held the writer back for good"
        time.sleep(0.05)
    rec.close()


def test_the_disk_bound_pauses_recording_and_what_is_there_stays_readable(tmp_path, caplog):
    registry = CollectorRegistry()
    probe = recorder(tmp_path / "probe")
    for i in range(2):
        one_episode(probe, f"ep-{i}", seed=i)
    probe.close()
    bound = probe.dataset.disk_bytes()  # two episodes' recording: five do not fit
    with caplog.at_level(logging.WARNING, "t2mem.record"):
        rec = recorder(tmp_path / "rec", registry, max_bytes=bound)
        for i in range(5):
            one_episode(rec, f"ep-{i}", seed=i)
        rec.close()
    kept = [e.episode_id for e in read_episodes(tmp_path / "rec")]
    assert kept in (
        ["ep-0"],
        ["ep-0", "ep-1"],
    )  # the first ones, while they fit (a commit briefly needs two copies)
    assert rec.dataset.disk_bytes() <= bound
    assert sample(registry, "t2mem_record_paused") == 1
    assert sample(registry, "t2mem_record_episodes_total", outcome="disk_full") == 5 - len(kept)
    assert sample(registry, "t2mem_record_bytes") <= bound
    assert caplog.text.count("recording paused") == 1
    lerobot.load(tmp_path / "rec")  # t2mem's reader takes what is there


# ---------------------------------------------------------------------------------------------
# A kill at any point, and reopening


def test_a_kill_at_any_step_of_a_commit_leaves_the_finished_episodes_readable(tmp_path, monkeypatch):
    """Every rename of a commit, in turn, is where the process dies (the rename and all after it
    never happen); the recording then reads with its earlier episodes, as LeRobot reads it (its
    ``total_frames`` rows, in file order) and as t2mem does, and the next open repairs it."""
    renames = 6  # tasks, data file, episode rows, stats, t2mem.json, info
    for k in range(renames):
        root = tmp_path / f"kill-{k}"
        rec = recorder(root)
        one_episode(rec, "before")
        rec.close()
        calls = []
        real = os.replace

        def dies(src, dst, calls=calls, k=k, real=real):
            calls.append(dst)
            if len(calls) > k:
                raise KeyboardInterrupt  # the process is gone from here on
            real(src, dst)

        dataset = RecordedDataset(root, {"checkpoint": "x"})
        staged = dataset.stage(dataset.spec)
        robot = Robot(None, "after", seed=9)
        staged.add(_frame(robot))
        monkeypatch.setattr(os, "replace", dies)
        with pytest.raises(KeyboardInterrupt):
            dataset.commit(staged, {**SOURCE, **_row("after")})
        monkeypatch.setattr(os, "replace", real)
        ids = [e.episode_id for e in read_episodes(root)]
        assert ids[0] == "before" and ids in (["before"], ["before", "after"]), (k, ids)
        info = json.loads((root / "meta/info.json").read_text())
        data = pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet"))])
        first = data.slice(0, info["total_frames"]).column("episode_index").to_pylist()
        assert set(first) == set(range(info["total_episodes"])), k
        reopened = RecordedDataset(root, {"checkpoint": "x"})  # repairs: totals from the rows
        assert (
            reopened.totals.episodes
            == len(ids)
            == json.loads((root / "meta/info.json").read_text())["total_episodes"]
        )
        assert reopened.dropped_partial == (1 if k < 2 else 0) and not (root / PARTIAL_DIR).exists()


def _frame(robot: Robot):
    from t2mem_server.recorded import Frame

    obs = robot.obs()
    return Frame(
        0,
        True,
        obs.images,
        None,
        obs.state,
        obs.prompt,
        True,
        True,
        True,
        5,
        np.ones((H, A), np.float32),
        {},
        0.0,
    )


def _row(ep: str) -> dict[str, Any]:
    return {
        "t2mem/episode_id": ep, "t2mem/principal": "none", "t2mem/principals": ["none"],
        "t2mem/interventions": [{"call": "reset", "at_frame": 0}], "t2mem/finish": "end",
        "t2mem/complete": True, "t2mem/dropped_calls": 0, "t2mem/retries": 0,
    }  # fmt: skip


def test_reopening_appends_and_refuses_another_model_or_a_foreign_directory(tmp_path):
    rec = recorder(tmp_path / "rec")
    one_episode(rec, "one")
    rec.close()
    rec = recorder(tmp_path / "rec")
    one_episode(rec, "two")
    rec.close()
    assert [(e.index, e.episode_id) for e in read_episodes(tmp_path / "rec")] == [(0, "one"), (1, "two")]
    other = RecordSpec(CAMERAS, (), P, A + 1, H)
    with pytest.raises(RecordingError, match="action_dim"):
        Recorder(RecordConfig(tmp_path / "rec"), other, SOURCE)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(RecordingError, match="not a recording"):
        Recorder(RecordConfig(tmp_path / "foreign"), SPEC, SOURCE)


def test_a_writer_failure_drops_that_episode_and_the_writer_goes_on(tmp_path, monkeypatch, caplog):
    rec = recorder(tmp_path / "rec")
    from t2mem_server import recorded

    real, failed = recorded.encode_png, threading.Event()

    def once(image):
        if not failed.is_set():
            failed.set()
            raise OSError("disk error")
        return real(image)

    monkeypatch.setattr(recorded, "encode_png", once)
    with caplog.at_level(logging.ERROR, "t2mem.record"):
        one_episode(rec, "broken")
        one_episode(rec, "fine")
        rec.close()
    assert [e.episode_id for e in read_episodes(tmp_path / "rec")] == ["fine"]
    assert "recording failed" in caplog.text
