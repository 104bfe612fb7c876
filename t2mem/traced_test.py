"""The traced denoise loop (t2mem.traced): the eager loop's output, split or not, and its guards."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from t2mem import graphs
from t2mem.graphs import GraphModeError
from t2mem.policy import DenoiseContext, T2MemPolicy
from t2mem.testing import random_observation, tiny_policy, torch_threads
from t2mem.traced import TracedDenoiser, TraceMismatch, buffer_form, split_rows

ATOL = 2e-5  # FP32 matmuls at another batch size may block differently (t2mem/graphs_test.py)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def policy() -> T2MemPolicy:
    return tiny_policy(0)


@pytest.fixture(scope="module")
def traced(policy: T2MemPolicy) -> TracedDenoiser:
    denoiser = TracedDenoiser(policy, workers=2)
    yield denoiser
    denoiser.close()


PROMPTS = ("lift", "lift the cup that hides the red cube, then put it back where it was", "press")


def _context(policy: T2MemPolicy, batch: int, seed: int) -> tuple[DenoiseContext, torch.Tensor]:
    """A denoise context of real observations (prompts of different lengths, a padding camera in
    row 0) read from written states (not W0), in inference mode as the server makes it."""
    rng = np.random.default_rng(seed)
    raw = [random_observation(policy.cfg, rng, PROMPTS[i % len(PROMPTS)]) for i in range(batch)]
    raw[0]["image_mask"] = {policy.cfg.cameras[-1]: False}
    with torch.inference_mode():
        obs = policy.prepare(raw)
        states = policy.observe(obs, policy.new_state(batch)).states
        prefix = policy.encode_prefix(obs)
        ctx = policy.denoise_context(prefix, policy.interface_pass(prefix, states), obs.state)
    return ctx, policy.make_noise(batch, torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("batch", [1, 2, 3, 5])
def test_unsplit_the_trace_gives_the_eager_loop_bit_for_bit(policy, traced, batch):
    ctx, noise = _context(policy, batch, seed=batch)
    with torch.inference_mode():
        want = policy.sample(ctx, noise)
        got = traced.sample(ctx, noise)  # one torch thread: one slice, on this thread
    assert traced.last_split == (batch,)
    assert torch.equal(got, want)


def test_a_split_batch_runs_on_worker_threads_and_gives_the_rows_of_the_whole(policy, traced):
    ctx, noise = _context(policy, 5, seed=11)
    with torch.inference_mode():
        want = policy.sample(ctx, noise)
    seen: set[str] = set()
    run = traced._run

    def spy(*args):
        seen.add(threading.current_thread().name)
        return run(*args)

    traced._run = spy
    try:
        with torch_threads(2), torch.inference_mode():
            got = traced.sample(ctx, noise)
    finally:
        del traced._run
    assert traced.last_split == (3, 2)
    assert len(seen) == 2 and all(name.startswith("t2mem-denoise") for name in seen)
    torch.testing.assert_close(got, want, atol=ATOL, rtol=0)


def test_split_rows_gives_contiguous_slices_the_first_ones_longer():
    assert split_rows(8, 2) == [slice(0, 4), slice(4, 8)]
    assert split_rows(5, 2) == [slice(0, 3), slice(3, 5)]
    assert split_rows(3, 3) == [slice(0, 1), slice(1, 2), slice(2, 3)]
    assert split_rows(7, 1) == [slice(0, 7)]


def test_one_worker_never_splits(policy):
    one = TracedDenoiser(policy, workers=1)
    ctx, noise = _context(policy, 4, seed=3)
    with torch_threads(2), torch.inference_mode():
        want = policy.sample(ctx, noise)
        got = one.sample(ctx, noise)
    assert one.last_split == (4,) and torch.equal(got, want)


def test_under_no_grad_the_trace_runs_and_where_eager_takes_another_branch_eager_runs(policy, traced):
    ctx, noise = _context(policy, 2, seed=5)

    def plain() -> DenoiseContext:  # ordinary tensors (made outside inference mode), fresh buffers
        return DenoiseContext(
            [k.clone() for k in ctx.k], [v.clone() for v in ctx.v], *[t.clone() for t in ctx[2:]]
        )

    with torch.no_grad():  # as policy.act runs (an openpi BasePolicy calls it so)
        want = policy.sample(plain(), noise.clone())
        traced.last_split = ()
        with torch_threads(2):
            got = traced.sample(plain(), noise.clone())  # split over the 2 workers, grad off there too
        assert traced.last_split == (1, 1) and not got.requires_grad
        torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
        traced.last_split = ()
        assert torch.equal(traced.sample(plain(), noise.clone()), want) and traced.last_split == (2,)
        traced.last_split = ()
        eager = traced.sample(ctx, noise)  # inference tensors outside inference mode: eager's cat branch
        assert traced.last_split == () and torch.equal(eager, want)
    traced.last_split = ()
    with torch.enable_grad():  # training: eager (the trace's in-place writes are not autograd-safe)
        graded = traced.sample(plain(), noise.clone())
    assert traced.last_split == () and torch.equal(graded.detach(), want)
    s = policy.cfg.horizon + ctx.proprio.shape[1]  # the stream: proprio tokens and actions
    cached = DenoiseContext(
        [k[:, :, : k.shape[2] - s] for k in ctx.k], [v[:, :, : v.shape[2] - s] for v in ctx.v], *ctx[2:]
    )
    assert not buffer_form(cached) and buffer_form(ctx)
    with torch.inference_mode():
        got = traced.sample(cached, noise)
        want = policy.sample(cached, noise)
    assert traced.last_split == () and torch.equal(got, want)


def test_the_check_catches_a_weight_reassigned_after_the_trace():
    policy = tiny_policy(1)
    denoiser = TracedDenoiser(policy)
    denoiser.check()  # the trace matches the policy it was taken of
    weight = policy.action_in.weight
    policy.action_in.weight = torch.nn.Parameter(weight.detach() * 1.5)  # what cast_weights does
    with pytest.raises(TraceMismatch, match="expected the eager loop's output"):
        denoiser.check()


def test_install_traced_serves_acts_with_the_eager_actions(policy):
    rng = np.random.default_rng(7)
    raw = [random_observation(policy.cfg, rng) for _ in range(3)]
    noise = policy.make_noise(3, torch.Generator().manual_seed(7))
    with torch.inference_mode():
        states = policy.new_state(3)
        want = policy.act(raw, states, noise=noise).actions
        denoiser = graphs.install(policy, "traced", workers=2)
        try:
            assert policy.denoiser is denoiser and denoiser.mode == "traced"
            assert set(denoiser.last_warm_up_ms) == {1, 2}
            got = policy.act(raw, states, noise=noise).actions
        finally:
            graphs.install(policy, "off")
    assert policy.denoiser is None
    assert torch.equal(got, want)


def test_auto_on_a_cpu_keeps_the_eager_loop_when_the_trace_is_slower(policy, monkeypatch, caplog):
    monkeypatch.setattr(TracedDenoiser, "faster_than_eager", lambda self, runs=3: (False, 40.0, 30.0))
    assert graphs.install(policy, "auto") is None and policy.denoiser is None
    assert "the traced loop was slower: at 1 row traced 40.0 ms, eager 30.0 ms" in caplog.text
    monkeypatch.setattr(TracedDenoiser, "faster_than_eager", lambda self, runs=3: (True, 20.0, 30.0))
    chosen = graphs.install(policy, "auto")
    try:
        assert isinstance(chosen, TracedDenoiser) and policy.denoiser is chosen
        assert "chosen by auto: at 1 row traced 20.0 ms, eager 30.0 ms" in chosen.summary()
    finally:
        graphs.install(policy, "off")


def test_the_measurement_behind_auto_times_both_loops(policy, traced):
    faster, traced_ms, eager_ms = traced.faster_than_eager(runs=2)
    assert traced_ms > 0 and eager_ms > 0 and faster == (traced_ms <= eager_ms)


def test_an_unknown_mode_and_a_non_cpu_policy_are_refused(policy):
    with pytest.raises(GraphModeError, match="expected one of"):
        graphs.install(policy, "jit")
    meta = tiny_policy(2).to("meta")
    with pytest.raises(ValueError, match="expected a CPU policy"):
        TracedDenoiser(meta)
