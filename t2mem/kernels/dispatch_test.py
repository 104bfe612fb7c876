"""The serving write's dispatch: the plan honours pins, auto never serves the path that measured
slower (timings injected, not wall clock), and both paths commit the same write."""

from __future__ import annotations

import json
import random

import pytest
import torch

from t2mem import memory
from t2mem.kernels import cpu_write, dispatch
from t2mem.kernels.cpu_write_test import make_layers, multipliers, torch_writes
from t2mem.memory import FastState


def layers_init(size="tiny", tokens=16):
    states, inits, ks, vs, rhos = make_layers(layers=2, batch=2, size=size, tokens=tokens)
    return states, inits, ks, vs, rhos


def table_timer(table):
    """A timer from {(path, B): ms}; unlisted entries fail the test."""
    return lambda path, batch: table[(path, batch)]


def refusing_timer(path, batch):
    raise AssertionError(f"timed {path} at B={batch}: a pinned plan measures nothing")


def test_plan_batches():
    assert dispatch.plan_batches(1) == (1,)
    assert dispatch.plan_batches(16) == (1, 4, 16)
    assert dispatch.plan_batches(32) == (1, 4, 16, 32)
    assert dispatch.plan_batches(5) == (1, 4, 5)
    with pytest.raises(ValueError, match="max_batch"):
        dispatch.plan_batches(0)


@pytest.mark.parametrize(
    ("value", "mode"),
    [
        (None, "auto"),
        ("", "auto"),
        ("auto", "auto"),
        ("1", "on"),
        ("on", "on"),
        ("0", "off"),
        (" OFF ", "off"),
    ],
)
def test_mode_values(value, mode):
    assert dispatch.parse_mode(value) == mode


def test_bad_mode_names_the_field(monkeypatch):
    with pytest.raises(ValueError, match=r"--fused-write: expected one of 0, 1, auto.*'yes'"):
        dispatch.parse_mode("yes", "--fused-write")
    monkeypatch.setenv(dispatch.ENV_MODE, "2")
    with pytest.raises(ValueError, match="T2MEM_FUSED_WRITE: expected"):
        dispatch.mode_from_env()


def test_auto_serves_the_faster_path_per_batch_range():
    _, inits, _, _, rhos = layers_init()
    rho = torch.stack(rhos)
    table = {("fused", 1): 1.0, ("torch", 1): 3.0, ("fused", 4): 2.0, ("torch", 4): 2.5}
    table |= {("fused", 16): 9.0, ("torch", 16): 6.0}
    plan = dispatch.plan_writes(inits, rho, 16, mode="auto", max_batch=16, timer=table_timer(table))
    assert plan.ranges == ((1, 15, "fused"), (16, None, "torch"))
    assert [plan.path_for(b) for b in (1, 2, 4, 15, 16, 64)] == ["fused"] * 4 + ["torch"] * 2
    assert plan.measured == ((1, 1.0, 3.0), (4, 2.0, 2.5), (16, 9.0, 6.0))
    assert plan.serves_fused()
    line = plan.summary()
    assert line.startswith("B=1-15 fused CPU kernel; B>=16 torch closed form [auto")
    assert "B=16 fused 9.00 / torch 6.00" in line and plan.cpu in line


def test_auto_never_serves_a_path_that_measured_slower():
    """Random timings: at every measured B the served path is the faster one (a tie: torch)."""
    rng = random.Random(0)
    for _ in range(200):
        batches = sorted(rng.sample(range(1, 65), rng.randint(1, 5)))
        measured = []
        for b in batches:
            f = rng.choice([rng.uniform(0.1, 10.0), None])
            t = rng.uniform(0.1, 10.0) if rng.random() > 0.1 else f
            measured.append((b, f, t if t is not None else 1.0))
        ranges, _ = dispatch.choose("auto", True, measured)
        plan = dispatch.WritePlan("auto", ranges, tuple(measured), "", "", "", "", 1)
        assert ranges[0][0] == 1 and ranges[-1][1] is None
        for (_, hi, _), (lo, _, _) in zip(ranges, ranges[1:]):
            assert lo == hi + 1  # contiguous, no gap
        for b, f, t in measured:
            faster = f is not None and f < t
            assert plan.path_for(b) == ("fused" if faster else "torch"), (measured, ranges)


@pytest.mark.parametrize(("mode", "path"), [("on", "fused"), ("off", "torch")])
def test_pins_are_honoured_without_measuring(mode, path, monkeypatch):
    _, inits, _, _, rhos = layers_init()
    plan = dispatch.plan_writes(inits, torch.stack(rhos), 16, mode=mode, timer=refusing_timer)
    assert plan.ranges == ((1, None, path),) and plan.measured == () and plan.mode == mode
    monkeypatch.setenv(dispatch.ENV_MODE, {"on": "1", "off": "0"}[mode])
    from_env = dispatch.plan_writes(inits, torch.stack(rhos), 16, timer=refusing_timer)
    assert from_env.ranges == plan.ranges and from_env.mode == mode


def test_shapes_the_kernel_cannot_take_stay_in_torch_even_pinned_on():
    _, inits, _, _, rhos = layers_init()
    plan = dispatch.plan_writes(inits, torch.stack(rhos), 12, mode="on", timer=refusing_timer)
    assert plan.ranges == ((1, None, "torch"),)
    assert "cannot run" in plan.reason and "N=12" in plan.kernel


def test_as_dict_is_json():
    _, inits, _, _, rhos = layers_init()
    table = {(p, b): ms for p in dispatch.PATHS for b, ms in ((1, 1.0), (4, 2.0))}
    plan = dispatch.plan_writes(
        inits, torch.stack(rhos), 16, mode="auto", max_batch=4, timer=table_timer(table)
    )
    d = json.loads(json.dumps(plan.as_dict()))
    assert d["mode"] == "auto" and d["ranges"] == [{"min_batch": 1, "max_batch": None, "path": "torch"}]
    assert d["measured"][1] == {"batch": 4, "fused_ms": 2.0, "torch_ms": 2.0}
    assert d["isa"] == plan.isa and d["kernel"].startswith(f"{cpu_write.native().lanes} lanes")


def test_measure_times_both_paths_within_its_budget():
    _, inits, _, _, rhos = layers_init(size="small")
    rows = dispatch.measure(inits, torch.stack(rhos), 16, [1, 4], repeats=1)
    assert [b for b, _, _ in rows] == [1, 4] and all(f > 0 and t > 0 for _, f, t in rows)
    first_only = dispatch.measure(inits, torch.stack(rhos), 16, [4, 1], repeats=1, budget_s=0.0)
    assert [b for b, _, _ in first_only] == [1]


def pinned(path: str) -> dispatch.WritePlan:
    return dispatch.WritePlan("on" if path == "fused" else "off", ((1, None, path),), (), "", "", "", "", 1)


@torch.no_grad()
@pytest.mark.parametrize("masked", [False, True])
def test_both_paths_commit_the_same_write(masked):
    """write_in_place by each path: the fused one bit-equal to the kernel called directly, the
    torch one to memory.write, and the two within FP32 rounding of each other."""
    states, inits, ks, vs, rhos = layers_init()
    mask = torch.tensor([True, False]) if masked else None
    by_path = {}
    for path in dispatch.PATHS:
        out = [s.map(torch.clone) for s in states]
        stats = dispatch.write_in_place(pinned(path), out, inits, ks, vs, rhos, adaptive=True, mask=mask)
        by_path[path] = (out, stats)
    direct = [s.map(torch.clone) for s in states]
    cpu_write.write_layers(direct, inits, ks, vs, multipliers(rhos), mask=mask)
    plain, _ = torch_writes(states, inits, ks, vs, rhos, mask=mask)
    for a, b, c, d in zip(by_path["fused"][0], direct, by_path["torch"][0], plain):
        for name, x, y, z, w in zip(FastState._fields, a, b, c, d):
            assert torch.equal(x, y) and torch.equal(z, w), name
            torch.testing.assert_close(x, z, atol=1e-6, rtol=1e-5, msg=name)
    assert not all(
        torch.equal(x, z) for a, c in zip(by_path["fused"][0], by_path["torch"][0]) for x, z in zip(a, c)
    )
    torch.testing.assert_close(by_path["fused"][1][0].beta, by_path["torch"][1][0].beta, rtol=2e-4, atol=1e-6)


@torch.no_grad()
def test_states_the_kernel_does_not_take_fall_back_to_torch():
    """A fused plan with FP64 states (which the kernel refuses) still writes, in torch."""
    states, inits, ks, vs, rhos = layers_init()
    f64 = [s.map(torch.Tensor.double) for s in states]
    want = [s.map(torch.clone) for s in f64]
    for s, w0, k, v, r in zip(want, inits, ks, vs, rhos):
        memory.write(s, w0.map(torch.Tensor.double), k.double(), v.double(), r, out=s)
    got = [s.map(torch.clone) for s in f64]
    i64 = [w0.map(torch.Tensor.double) for w0 in inits]
    dispatch.write_in_place(
        pinned("fused"),
        got,
        i64,
        [k.double() for k in ks],
        [v.double() for v in vs],
        rhos,
        adaptive=True,
        mask=None,
    )
    assert all(torch.equal(x, y) for a, b in zip(got, want) for x, y in zip(a, b))
