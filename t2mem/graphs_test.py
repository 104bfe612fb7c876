"""The denoise loop at batch buckets (t2mem.graphs), and the serving path's precision and caching.

On a CPU only the eager path runs: padded-bucket rows must equal the unpadded rows of the same
batch (the denoise loop is per row; FP32, the same matmuls at another batch size may block
differently, hence atol 2e-5 as in policy_test). CUDA graph capture needs a CUDA device and is
not exercised here (nothing is mocked); its agreement with the eager path is checked on the
device by ``loadtest/gpu_check.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from t2mem import graphs
from t2mem.graphs import BucketError, DenoiseGraphs, GraphModeError, bucket_for, buckets_up_to, pad_context
from t2mem.policy import DenoiseContext, T2MemPolicy
from t2mem.runtime import build_policy
from t2mem.testing import random_observation, tiny_policy, torch_threads

ATOL = 2e-5


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def policy() -> T2MemPolicy:
    return tiny_policy(0)


def _obs(policy: T2MemPolicy, batch: int, seed: int):
    rng = np.random.default_rng(seed)
    return policy.prepare([random_observation(policy.cfg, rng) for _ in range(batch)])


def _context(policy: T2MemPolicy, batch: int, seed: int):
    obs = _obs(policy, batch, seed)
    states = policy.new_state(batch)
    with torch.no_grad():
        states = policy.observe(_obs(policy, batch, seed + 1), states).states  # not W0
        prefix = policy.encode_prefix(obs)
        ctx = policy.denoise_context(prefix, policy.run_interface(prefix, states), obs.state)
    noise = policy.make_noise(batch, torch.Generator().manual_seed(seed))
    return obs, states, ctx, noise


def test_bucket_choice():
    assert [bucket_for(b) for b in range(1, 17)] == [1, 2, 4, 4, 8, 8, 8, 8] + [16] * 8
    assert bucket_for(3, (3, 5)) == 3 and bucket_for(4, (3, 5)) == 5
    assert buckets_up_to(16) == (1, 2, 4, 8, 16)
    assert buckets_up_to(12) == (1, 2, 4, 8, 12)
    assert buckets_up_to(1) == (1,)


@pytest.mark.parametrize("batch", [0, -1, 17, 2.0, True])
def test_bad_batch_sizes_raise_typed_errors(batch):
    with pytest.raises(BucketError, match="batch"):
        bucket_for(batch)


@pytest.mark.parametrize("buckets", [(), (0, 2), (2, 2), (4, 2), (1, 2.5)])
def test_bad_bucket_lists_raise_typed_errors(policy, buckets):
    with pytest.raises(BucketError, match="buckets"):
        DenoiseGraphs(policy, buckets)


def test_bad_modes_raise_typed_errors(policy):
    with pytest.raises(GraphModeError, match="mode"):
        DenoiseGraphs(policy, mode="compiled")
    with pytest.raises(GraphModeError, match="CUDA"):  # the policy is on the CPU
        DenoiseGraphs(policy, mode="graph")
    with pytest.raises(BucketError, match="max_batch"):
        buckets_up_to(0)


def test_padding_repeats_the_last_row(policy):
    _, _, ctx, _ = _context(policy, 3, 0)
    padded = pad_context(ctx, 4)
    for a, p in zip([*ctx.k, *ctx.v, *ctx[2:]], [*padded.k, *padded.v, *padded[2:]]):
        assert p.shape == (4, *a.shape[1:])
        assert torch.equal(p[:3], a) and torch.equal(p[3], a[2])
    with pytest.raises(BucketError, match="rows"):
        pad_context(ctx, 2)


@pytest.mark.parametrize("batch", [3, 5])
def test_padded_bucket_rows_equal_the_unpadded_loop(policy, batch):
    """Batch 3 runs at bucket 4, 5 at 8: each real row equals the unpadded loop's row."""
    _, _, ctx, noise = _context(policy, batch, 10 + batch)
    ref = policy.sample(ctx, noise)  # [B,H,A], no padding
    got = DenoiseGraphs(policy).sample(ctx, noise)
    assert got.shape == ref.shape and got.dtype == torch.float32
    torch.testing.assert_close(got, ref, atol=ATOL, rtol=1e-5)
    assert not torch.allclose(got, noise, atol=1e-2)  # it did denoise
    # and each row is the row's own result (batch 1): nothing leaks across rows
    for i in range(batch if batch == 3 else 0):
        one = policy.sample(DenoiseContext(**_row(ctx, i)), noise[i : i + 1])
        torch.testing.assert_close(got[i : i + 1], one, atol=ATOL, rtol=1e-5)


def _row(ctx, i: int) -> dict:
    return {
        "k": [t[i : i + 1] for t in ctx.k],
        "v": [t[i : i + 1] for t in ctx.v],
        **{f: getattr(ctx, f)[i : i + 1] for f in ("mask", "cos", "sin", "proprio")},
    }


def test_act_through_the_denoiser_equals_plain_act(policy):
    obs, states, _, noise = _context(policy, 3, 40)
    plain = policy.act(obs, states, noise=noise).normalized
    try:
        installed = graphs.install(policy, "eager")
        assert policy.denoiser is installed and installed.captured == ()
        bucketed = policy.act(obs, states, noise=noise).normalized
    finally:
        graphs.install(policy, "off")
    assert policy.denoiser is None
    torch.testing.assert_close(bucketed, plain, atol=ATOL, rtol=1e-5)
    # auto on a CPU: the traced loop or the unpadded eager one, never padded buckets
    try:
        auto = graphs.install(policy, "auto")
        assert auto is None or auto.mode == "traced"
    finally:
        graphs.install(policy, "off")


def test_warm_up_runs_every_bucket(policy):
    ms = DenoiseGraphs(policy, (1, 2, 4)).warm_up()
    assert list(ms) == [1, 2, 4] and all(v > 0 for v in ms.values())


def test_prefix_is_encoded_once_and_reused_by_every_euler_step(policy):
    """Counting calls on the instance: one prefix and one interface pass per act, num_steps
    velocity calls, each over the same cached key/value tensors."""
    obs, states, _, noise = _context(policy, 2, 50)
    calls = {"prefix": 0, "interface": 0}
    seen: list[tuple[int, int]] = []
    enc, run, vel = policy.encode_prefix, policy.run_interface, policy.velocity

    def encode(o):
        calls["prefix"] += 1
        return enc(o)

    def interface(p, s):
        calls["interface"] += 1
        return run(p, s)

    def velocity(ctx, x, tau):
        seen.append((ctx.k[0].data_ptr(), ctx.v[-1].data_ptr()))
        return vel(ctx, x, tau)

    policy.encode_prefix, policy.run_interface, policy.velocity = encode, interface, velocity
    try:
        policy.act(obs, states, noise=noise)
    finally:
        del policy.encode_prefix, policy.run_interface, policy.velocity
    assert calls == {"prefix": 1, "interface": 1}
    assert len(seen) == policy.cfg.num_steps == 10 and len(set(seen)) == 1


def test_attention_runs_through_sdpa(policy):
    obs, states, _, noise = _context(policy, 1, 60)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        policy.act(obs, states, noise=noise)
    names = {e.key for e in prof.key_averages()}
    assert "aten::scaled_dot_product_attention" in names


def test_bf16_weights_keep_w0_rho_and_the_fast_state_in_fp32():
    """The reference-scale serving precision, on the tiny config: BF16 weights, FP32 W0, rho and
    fast state (before and after an in-place write), FP32 actions; the denoise context in BF16."""
    policy = build_policy("tiny", torch.device("cpu"), torch.bfloat16, seed=0)
    keep = policy.fp32_names()
    assert keep and policy.dtype == torch.bfloat16
    for name, p in policy.named_parameters():
        assert p.dtype == (torch.float32 if name in keep else torch.bfloat16), name
    assert all(n.rsplit(".", 1)[-1] in ("w1", "b1", "w2", "b2", "rho") for n in keep)
    obs, states, ctx, noise = _context(policy, 2, 70)
    assert all(t.dtype == torch.float32 for s in states for t in s)
    assert all(t.dtype == torch.bfloat16 for t in [*ctx.k, *ctx.v, ctx.mask, ctx.proprio])
    res = policy.act(obs, states, noise=noise, write=True)
    assert res.actions.dtype == torch.float32 and torch.isfinite(res.actions).all()
    policy.commit_write(res.pending, in_place=True)
    assert all(t.dtype == torch.float32 for s in states for t in s)
    padded = DenoiseGraphs(policy).sample(ctx, noise)
    torch.testing.assert_close(padded, policy.sample(ctx, noise), atol=2e-2, rtol=2e-2)


CUDA = torch.cuda.is_available()


@pytest.mark.skipif(not CUDA, reason="CUDA graph capture needs a CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_cuda_graphs_agree_with_the_eager_loop_on_cuda(dtype):
    """On the device: every bucket captured at warm-up; graph replays equal the unpadded eager
    loop (FP32: 1e-4; BF16 weights: 5e-2 on unit-scale actions) at batches that pad (3, 5) and
    that fill a bucket (16), and a second call with other inputs is not served stale buffers."""
    policy = tiny_policy(0).to("cuda")
    if dtype != torch.float32:
        policy.cast_weights(dtype)
    tol = 1e-4 if dtype == torch.float32 else 5e-2
    cap = DenoiseGraphs(policy, mode="graph")
    cap.warm_up()
    assert cap.captured == (1, 2, 4, 8, 16)
    for batch, seed in ((3, 0), (5, 1), (16, 2), (3, 3)):
        _, _, ctx, noise = _context(policy, batch, 80 + seed)
        ref = policy.sample(ctx, noise)
        got = cap.sample(ctx, noise)
        assert got.shape == ref.shape and got.dtype == torch.float32
        torch.testing.assert_close(got, ref, atol=tol, rtol=tol)
        assert not torch.allclose(got, noise, atol=1e-2)
    policy.denoiser = cap
    obs, states, _, noise = _context(policy, 2, 90)
    try:
        via_graph = policy.act(obs, states, noise=noise).normalized
    finally:
        policy.denoiser = None
    torch.testing.assert_close(via_graph, policy.act(obs, states, noise=noise).normalized, atol=tol, rtol=tol)
