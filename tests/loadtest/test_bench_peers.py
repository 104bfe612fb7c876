"""``make bench-peers``: its pure parts (requests, figures, tables) at tiny sizes, the openpi
``BasePolicy`` adapter against the policy itself, and openpi's real ``WebsocketPolicyServer``
(``openpi-server`` 0.1.0) serving it beside a real ``t2mem-serve``: the same frame and noise seed
give both servers' robots the same actions (the same compute), and a block of robots runs on each."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
import torch

from t2mem_loadtest import bench_peers as bp
from t2mem_loadtest.openpi_peer import T2MemBasePolicy, _warm_up_frame, checkpoint_shapes
from t2mem_protos.errors import ErrorCode, T2MemError
from t2mem_server.openpi_presets import ObservationMap
from t2mem_server.steps import seeded_noise

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")


@pytest.fixture(scope="module")
def policy():
    from t2mem.testing import tiny_policy

    torch.set_num_threads(1)
    return tiny_policy(0)


# ---------------------------------------------------------------------------------------------
# Pure parts


def test_calls_each_shares_the_block_and_keeps_a_minimum():
    assert bp.calls_each(1, 32, 4) == 32
    assert bp.calls_each(3, 32, 4) == 11  # rounded up: every robot makes as many
    assert bp.calls_each(16, 32, 4) == 4


def test_block_order_rotates_every_round():
    names = ["a", "b", "c"]
    assert [bp.block_order(names, r) for r in range(4)] == [
        ["a", "b", "c"],
        ["b", "c", "a"],
        ["c", "a", "b"],
        ["a", "b", "c"],
    ]


def test_a_lone_robots_block_is_cut_into_slices_of_as_many_calls():
    assert bp.block_plan(1, 64, 8) == (8, 8)
    assert bp.block_plan(1, 10, 8) == (8, 2)  # rounded up: at least the block's calls
    assert bp.block_plan(1, 3, 8) == (3, 1)  # no slice without a call
    assert bp.block_plan(1, 64, 1) == (1, 64)
    assert bp.block_plan(4, 16, 8) == (1, 16)  # more robots: one block a round


def test_block_sequence_alternates_the_servers_slice_by_slice():
    cfg = bp.PeersConfig(rounds=2, lone_slices=2, min_calls=1)
    seq = list(bp.block_sequence(["a", "b"], (1, 4), cfg, calls=8))
    lone = [(r, s, name, each) for r, n, s, name, each in seq if n == 1]
    assert lone == [
        (0, 0, "a", 4), (0, 0, "b", 4), (0, 1, "b", 4), (0, 1, "a", 4),
        (1, 0, "b", 4), (1, 0, "a", 4), (1, 1, "a", 4), (1, 1, "b", 4),
    ]  # fmt: skip
    four = [(r, name, each) for r, n, _, name, each in seq if n == 4]
    assert four == [(0, "a", 2), (0, "b", 2), (1, "b", 2), (1, "a", 2)]
    for n, per_robot in ((1, 16), (4, 4)):  # every server as many calls, the rounds' calls in all
        for name in "ab":
            assert sum(e for _, m, _, x, e in seq if m == n and x == name) == per_robot


def test_the_report_lists_each_size_class_choices_in_order():
    from t2mem_server.act_threads import Choice

    lines = [
        "t2mem-serve: ready",
        f"t2mem-serve: t2mem.engine: {Choice('5-8', 1, 1, 2, 0.95)}",
        f"t2mem-serve: t2mem.engine: {Choice('3-4', 2, 1, 2, 0.8)}",
        f"t2mem-serve: t2mem.engine: {Choice('5-8', 2, 1, 2, 0.6)}",
    ]
    chosen = bp.chosen_act_threads(lines)
    assert chosen == {"5-8": [1, 2], "3-4": [2]}
    assert (
        bp.act_threads_line({"t2mem": chosen, "openpi": {}})
        == "t2mem 5-8: 1 then 2, 3-4: 2; openpi none chosen"
    )


def test_the_report_names_each_servers_denoise_loop():
    logs = {
        "openpi": [
            "openpi-peer: denoise loop: traced (one TorchScript trace, any batch size; rows split over "
            "up to 1 threads; chosen by auto: at 1 row traced 26.0 ms, eager 35.0 ms); "
            "warm-up ms per rows: 1: 30.1"
        ],
        "t2mem": [
            "t2mem-serve: ready",
            "t2mem-serve: denoise loop: eager, unpadded (auto: the traced loop failed "
            "its check or was slower; see the log)",
        ],
    }
    loops = bp.denoise_loops(logs)
    assert loops["openpi"].startswith("traced (") and loops["openpi"].endswith("eager 35.0 ms)")
    assert loops["t2mem"].startswith("eager, unpadded")


def test_every_server_warms_up_once_at_every_robot_count_before_the_rounds():
    cfg = bp.PeersConfig(warmup_calls=8)
    assert bp.warm_up_blocks(["a", "b"], (1, 8), cfg) == [(1, "a", 8), (1, "b", 8), (8, "a", 8), (8, "b", 8)]
    assert bp.warm_up_blocks(["a"], (1, 8), bp.PeersConfig(warmup_calls=0)) == []
    assert bp.VARIANTS["default"].warmup_calls >= 8  # a size class's probing runs within the warm-up


@pytest.mark.parametrize("preset", ["libero", "droid"])
@pytest.mark.parametrize("write", [True, False])
def test_frames_are_what_t2mems_openpi_port_maps_to_the_grpc_observation(policy, preset, write):
    """The gRPC robots' observation of a frame is what the openpi port's preset makes of it."""
    frame = bp.PRESET_FRAMES[preset](5, 12, 7, policy.cfg.proprio_dim, write)
    assert ("t2mem/write" in frame) is (not write)
    if not write:
        assert frame["t2mem/write"] is False
    images = [v for v in frame.values() if isinstance(v, np.ndarray) and v.ndim == 3]
    assert [img.shape for img in images] == [(7, 12, 3)] * 2 and all(i.dtype == np.uint8 for i in images)
    cameras = tuple(policy.cfg.cameras)
    mapped = ObservationMap(preset, checkpoint_shapes(policy)).observation(
        {k: v for k, v in frame.items() if not k.startswith("t2mem/")}
    )
    native = bp.native_observation(frame, cameras)
    assert native["prompt"] == mapped["prompt"] == bp.PROMPT
    assert native["state"].dtype == np.float32
    np.testing.assert_array_equal(native["state"], mapped["state"])
    for camera in cameras:
        np.testing.assert_array_equal(native["images"][camera], mapped["images"][camera])


def test_native_observation_refuses_a_frame_short_of_cameras(policy):
    frame = bp.libero_frame(0, 8, 8, policy.cfg.proprio_dim, True)
    del frame["observation/wrist_image"]
    with pytest.raises(ValueError, match="expected 2 cameras, got 1"):
        bp.native_observation(frame, tuple(policy.cfg.cameras))


def test_summaries_ratios_and_tables():
    a = bp.Block([10.0, 20.0, 30.0, 40.0], elapsed_s=2.0, served_ms=[(10.0, 9.0), (20.0, 17.0)])  # 2 calls/s
    b = bp.Block([50.0, 60.0], elapsed_s=0.5, served_ms=[(50.0, 45.0)])  # 4 calls/s
    s = bp.summarize([a, b])
    assert (s["inside_p50_ms"], s["outside_p50_ms"]) == (17.0, 3.0)
    assert math.isnan(bp.summarize([bp.Block([5.0], 1.0)])["inside_p50_ms"])  # no server timings
    assert s["calls"] == 6
    assert s["p50_ms"] == 35.0
    assert s["p99_ms"] == 60.0
    assert (s["calls_per_s"], s["calls_per_s_min"], s["calls_per_s_max"]) == (3.0, 2.0, 4.0)
    assert bp.nearest_rank(list(range(101)), 0.99) == 99
    assert math.isnan(bp.nearest_rank([], 0.5))
    base = {"p50_ms": 100.0, "p99_ms": 200.0, "calls_per_s": 2.0}
    ours = {"p50_ms": 50.0, "p99_ms": 50.0, "calls_per_s": 6.0}
    assert bp.compare(ours, base) == {"p50": 0.5, "p99": 0.25, "throughput": 3.0}

    results = {"openpi": {1: base, 8: base}, "t2mem-openpi": {8: ours, 1: base}}
    rows = bp.table_rows(results, "openpi")
    assert [(r["server"], r["robots"]) for r in rows] == [
        ("openpi", 1),
        ("openpi", 8),
        ("t2mem-openpi", 1),
        ("t2mem-openpi", 8),
    ]
    assert "vs_openpi_p50" not in rows[0]
    assert rows[3]["vs_openpi_throughput"] == 3.0 and rows[3]["vs_openpi_p99"] == 0.25
    for r in rows:
        r.update(calls_per_s_min=r["calls_per_s"], calls_per_s_max=r["calls_per_s"])
    md = bp.markdown_table(rows, "openpi").splitlines()
    assert len(md) == 2 + len(rows)
    assert md[-1] == "| t2mem-openpi | 8 | 50.0 | 50.0 | 6.00 (6.00–6.00) | 0.50x | 0.25x | 3.00x |"
    lines = bp.targets(results, "t2mem-openpi", "openpi")
    assert lines == [
        "t2mem-openpi at 1 robot: p50 1.00x openpi's (target <= 1)",
        "t2mem-openpi at 8 robots: throughput 3.00x openpi's (target >= 2), p99 0.25x (target <= 0.5)",
    ]
    timed = {
        name: {
            n: {**v, "inside_p50_ms": 9.0 + (name == "openpi"), "outside_p50_ms": 1.0} for n, v in by.items()
        }
        for name, by in results.items()
    }
    assert bp.targets(timed, "t2mem-openpi", "openpi")[0] == (
        "t2mem-openpi at 1 robot: p50 1.00x openpi's (target <= 1); inside the server p50 9.00 vs 10.00 ms, "
        "the rest of the round trip 1.00 vs 1.00 ms"
    )


def test_stage_where_follows_the_off_loop_thresholds():
    small, droid, large = bp.stage_where(100_000), bp.stage_where(345_600), bp.stage_where(5 << 20)
    assert small["frame decode"] == "event loop" and small["resize"] == "engine thread"
    assert droid["frame decode"] == droid["validation"] == "decode thread"  # 2 x 320x180: 0.33 MiB
    assert droid["resize"] == "engine thread"
    assert large["frame decode"] == "decode thread" and large["resize"] == "decode thread"
    assert small["model"] == droid["model"] == large["model"] == "engine thread"


class _Counting:
    def __init__(
        self, fail_on: int | None = None, inside_ms: float | None = None, delay_s: float = 0.0
    ) -> None:
        self.calls, self.closed, self.fail_on, self.inside_ms = 0, False, fail_on, inside_ms
        self.delay_s = delay_s

    def act(self) -> float | None:
        time.sleep(self.delay_s)
        self.calls += 1
        if self.calls == self.fail_on:
            raise RuntimeError("robot failed")
        return self.inside_ms

    def close(self) -> None:
        self.closed = True


def test_run_block_times_every_robots_calls_after_its_warm_up():
    robots = [_Counting(delay_s=0.005) for _ in range(3)]
    block = bp.run_block(lambda i: robots[i], 3, calls=4, warmup=2)
    assert len(block.latencies_ms) == 12 and block.elapsed_s > 0
    assert [r.calls for r in robots] == [7, 7, 7] and all(r.closed for r in robots)  # + 1 settle call
    assert block.elapsed_s < sum(block.latencies_ms) / 1e3  # a robot's span, not the three's sum
    assert len(bp.run_block(lambda i: _Counting(), 2, calls=3, settle=0).latencies_ms) == 6
    assert block.served_ms == []  # no robot told the server's time
    told = bp.run_block(lambda i: _Counting(inside_ms=0.0), 2, calls=3)
    assert len(told.served_ms) == 6 and all(rtt >= inside == 0.0 for rtt, inside in told.served_ms)
    with pytest.raises(RuntimeError, match="robot failed"):
        bp.run_block(lambda i: _Counting(fail_on=3 if i == 1 else None), 2, calls=4, warmup=1)


# ---------------------------------------------------------------------------------------------
# The adapter


def test_the_adapter_is_the_policys_act_at_w0(policy):
    adapter = T2MemBasePolicy(policy, "libero")
    frame = bp.libero_frame(1, 40, 30, policy.cfg.proprio_dim, write=False)
    frame["t2mem/noise_seed"] = 4
    out = adapter.infer(frame)
    assert set(out) == {"actions"}
    assert out["actions"].dtype == np.float32
    assert out["actions"].shape == (policy.cfg.horizon, min(7, policy.cfg.action_dim))
    obs = adapter.mapping.observation({k: v for k, v in frame.items() if not k.startswith("t2mem/")})
    noise = seeded_noise(4, policy.cfg.horizon, policy.cfg.action_pad_dim)[None]
    expected = policy.act(policy.prepare(obs), policy.init_states(), noise=noise).actions[0].numpy()
    np.testing.assert_allclose(out["actions"], expected[:, :7], rtol=1e-5, atol=1e-6)
    again = adapter.infer(frame)  # W0 is never written: the same frame, the same actions
    np.testing.assert_array_equal(again["actions"], out["actions"])
    warm = adapter.infer(_warm_up_frame(adapter))
    assert warm["actions"].shape == out["actions"].shape
    meta = adapter.metadata()
    assert meta["preset"] == "libero" and meta["cameras"] == adapter.mapping.camera_keys


def test_the_adapter_refuses_bad_frames_naming_the_key(policy):
    adapter = T2MemBasePolicy(policy, "libero")
    frame = bp.libero_frame(1, 16, 16, policy.cfg.proprio_dim, write=True)
    del frame["observation/wrist_image"]
    with pytest.raises(T2MemError) as err:
        adapter.infer(frame)
    assert err.value.code is ErrorCode.INVALID_ARGUMENT and err.value.field == "observation/wrist_image"
    bad = bp.libero_frame(1, 16, 16, policy.cfg.proprio_dim, write=True)
    bad["observation/state"] = np.full(policy.cfg.proprio_dim, np.nan)
    with pytest.raises(T2MemError) as err:
        adapter.infer(bad)
    assert err.value.field == "observation.state"


# ---------------------------------------------------------------------------------------------
# The real servers


def test_openpis_server_and_t2mem_give_the_same_actions(tmp_path, policy):
    """openpi's ``WebsocketPolicyServer`` with the adapter and ``t2mem-serve --openpi-port``
    (writes off, the same noise seed) answer ``openpi_client`` with the same actions; gRPC
    robots and openpi robots each run a block on them."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from t2mem.checkpoint import save

    ckpt = tmp_path / "tiny"
    save(policy, ckpt)
    frame = bp.libero_frame(2, 32, 24, policy.cfg.proprio_dim, write=False)
    frame["t2mem/noise_seed"] = 9
    with bp.serving(ckpt, "libero", threads=1) as served:
        replies = []
        for port in (served.peer_port, served.ws_port):
            client = WebsocketClientPolicy(host="127.0.0.1", port=port)
            replies.append(client.infer(frame)["actions"])
            client._ws.close()
        np.testing.assert_allclose(replies[0], replies[1], rtol=1e-5, atol=1e-6)
        for target in (bp.PEER, bp.T2MEM_WS, bp.T2MEM_GRPC):
            make = bp.robot_maker(
                served, target, lambda i: bp.libero_frame(i, 16, 16, served.state_dim, True), True, "t"
            )
            block = bp.run_block(make, 2, calls=2)
            assert len(block.latencies_ms) == 4 and block.rate > 0
        report = json.dumps(bp.summarize([block]))
        assert "p99_ms" in report
