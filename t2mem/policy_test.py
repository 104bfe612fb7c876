"""Tests of the policy on the tiny config: masks, read/write order, caching, batching, gradients.

Every zero-initialized parameter is perturbed first (``t2mem.testing.perturb``) so that no path
is inert, and each invariance test also checks that a change that should matter does matter.
Tolerances (FP32): cached vs uncached and batched vs one-at-a-time agree to atol 2e-5 on
unit-scale actions (the same math summed in another order / another kernel blocking).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from t2mem import flow
from t2mem.kernels import cpu_write
from t2mem.memory import FastState
from t2mem.policy import DenoiseContext, T2MemPolicy
from t2mem.testing import random_observation, sample_uncached, tiny_policy, torch_threads

ATOL = 2e-5


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def policy() -> T2MemPolicy:
    torch.manual_seed(0)
    return tiny_policy(0)


def make_obs(policy: T2MemPolicy, batch: int, seed: int):
    rng = np.random.default_rng(seed)
    return policy.prepare([random_observation(policy.cfg, rng) for _ in range(batch)])


def make_noise(policy: T2MemPolicy, batch: int, seed: int) -> torch.Tensor:
    return policy.make_noise(batch, torch.Generator().manual_seed(seed))


def written_states(policy: T2MemPolicy, batch: int, seed: int, writes: int = 2) -> list[FastState]:
    """States that are not W0: a few observations written into fresh states."""
    states = policy.new_state(batch)
    for i in range(writes):
        states = policy.observe(make_obs(policy, batch, seed + 100 + i), states).states
    return states


def states_equal(a: list[FastState], b: list[FastState]) -> bool:
    return all(torch.equal(x, y) for sa, sb in zip(a, b) for x, y in zip(sa, sb))


def row(states: list[FastState], i: int) -> list[FastState]:
    return [s.map(lambda t: t[i : i + 1]) for s in states]


def lists_equal(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b))


# ---------------------------------------------------------------------------------------------
# Masks


def test_suffix_reaches_neither_prefix_nor_interface_nor_bindings(policy):
    """In one joint pass over [prefix | interface | proprio | actions] with the full mask,
    changing the noisy actions, the flow time or the proprio state changes no prefix key/value,
    no interface key/value or state, no write binding and hence no write."""
    obs = make_obs(policy, 2, 0)
    states = written_states(policy, 2, 0)
    x1, x2 = make_noise(policy, 2, 1), make_noise(policy, 2, 2)
    tau1, tau2 = torch.tensor([0.3, 0.9]), torch.tensor([0.7, 0.1])
    obs2 = dataclasses.replace(obs, state=obs.state + torch.randn_like(obs.state))
    with torch.no_grad():
        a = policy.joint_forward(obs, states, x1, tau1)
        b = policy.joint_forward(obs2, states, x2, tau2)
    for name in ("prefix_k", "prefix_v", "iface_k", "iface_v", "mem_k", "mem_v"):
        assert lists_equal(getattr(a, name), getattr(b, name)), name
    assert torch.equal(a.iface_tokens, b.iface_tokens)
    wa, _ = policy.apply_write(states, a.mem_k, a.mem_v, None)
    wb, _ = policy.apply_write(states, b.mem_k, b.mem_v, None)
    assert states_equal(wa, wb)
    # The suffix did change, and it does reach the actions.
    assert not torch.allclose(a.velocity, b.velocity, atol=1e-3)


def test_observation_does_reach_interface_and_actions(policy):
    """Control for the test above: a different prompt / images change the interface."""
    states = written_states(policy, 1, 0)
    x, tau = make_noise(policy, 1, 1), torch.tensor([0.5])
    with torch.no_grad():
        a = policy.joint_forward(make_obs(policy, 1, 0), states, x, tau)
        b = policy.joint_forward(make_obs(policy, 1, 1), states, x, tau)
    assert not torch.allclose(a.iface_tokens, b.iface_tokens, atol=1e-3)
    assert not torch.allclose(a.mem_k[0], b.mem_k[0], atol=1e-3)
    assert not torch.allclose(a.velocity, b.velocity, atol=1e-3)


def test_padding_tokens_are_invisible(policy):
    """Changing the embedding input of padded prompt positions changes nothing valid."""
    obs = make_obs(policy, 1, 3)
    states = written_states(policy, 1, 3)
    pad = ~obs.token_mask
    assert pad.any()
    tokens = obs.tokens.clone()
    tokens[pad] = 77
    obs2 = dataclasses.replace(obs, tokens=tokens)
    noise = make_noise(policy, 1, 4)
    r1, r2 = (
        policy.act(obs, states, noise=noise, write=True),
        policy.act(obs2, states, noise=noise, write=True),
    )
    assert torch.allclose(r1.actions, r2.actions, atol=ATOL)
    assert all(torch.allclose(k1, k2, atol=ATOL) for k1, k2 in zip(r1.pending.keys, r2.pending.keys))


def test_missing_camera_is_masked(policy):
    """A camera absent from the observation contributes nothing (its image content is moot)."""
    rng = np.random.default_rng(5)
    o = random_observation(policy.cfg, rng)
    cam = policy.cfg.cameras[1]
    del o["images"][cam]
    obs = policy.prepare([o])
    assert not obs.image_mask[0, 1]
    obs2 = dataclasses.replace(obs, images=obs.images.clone())
    obs2.images[0, 1] = 200
    states = policy.new_state(1)
    noise = make_noise(policy, 1, 6)
    a1 = policy.act(obs, states, noise=noise).actions
    a2 = policy.act(obs2, states, noise=noise).actions
    assert torch.allclose(a1, a2, atol=ATOL)


# ---------------------------------------------------------------------------------------------
# Caching


def test_cached_prefix_and_interface_equal_the_joint_pass(policy):
    obs = make_obs(policy, 2, 10)
    states = written_states(policy, 2, 10)
    x, tau = make_noise(policy, 2, 11), torch.tensor([0.2, 0.8])
    with torch.no_grad():
        joint = policy.joint_forward(obs, states, x, tau)
        prefix = policy.encode_prefix(obs)
        iface = policy.run_interface(prefix, states)
        v = policy.velocity(policy.denoise_context(prefix, iface, obs.state), x, tau)
    for cached, ref in (
        (prefix.k, joint.prefix_k),
        (prefix.v, joint.prefix_v),
        (iface.k, joint.iface_k),
        (iface.v, joint.iface_v),
        (iface.mem_k, joint.mem_k),
        (iface.mem_v, joint.mem_v),
    ):
        for c, r in zip(cached, ref):
            torch.testing.assert_close(c, r, atol=ATOL, rtol=1e-5)
    torch.testing.assert_close(v, joint.velocity, atol=ATOL, rtol=1e-5)


def test_interface_once_equals_reading_at_every_step(policy):
    """act (prefix + interface once, 10 Euler steps over the cache) equals sampling that reruns
    the whole joint pass, memory reads included, at every step."""
    obs = make_obs(policy, 2, 20)
    states = written_states(policy, 2, 20)
    noise = make_noise(policy, 2, 21)
    cached = policy.act(obs, states, noise=noise).normalized
    uncached = sample_uncached(policy, obs, states, noise)
    torch.testing.assert_close(cached, uncached, atol=ATOL, rtol=1e-5)
    assert not torch.allclose(cached, noise, atol=1e-2)


def test_fixed_noise_gives_identical_actions(policy):
    obs = make_obs(policy, 2, 30)
    states = written_states(policy, 2, 30)
    a = policy.act(obs, states, noise=make_noise(policy, 2, 31)).actions
    b = policy.act(obs, states, noise=make_noise(policy, 2, 31)).actions
    c = policy.act(obs, states, noise=make_noise(policy, 2, 32)).actions
    g1 = policy.act(obs, states, generator=torch.Generator().manual_seed(5)).actions
    g2 = policy.act(obs, states, generator=torch.Generator().manual_seed(5)).actions
    assert torch.equal(a, b) and torch.equal(g1, g2)
    assert not torch.allclose(a, c, atol=1e-3)
    assert a.shape == (2, policy.cfg.horizon, policy.cfg.action_dim) and a.dtype == torch.float32


# ---------------------------------------------------------------------------------------------
# The denoise loop's KV buffers


class _KVLog(TorchDispatchMode):
    """Observes (does not change) the aten ops of a call: the 4-D inputs of every concatenation
    and the key/value storages of every SDPA call."""

    def __init__(self):
        super().__init__()
        self.cat_inputs: list[list[tuple[int, ...]]] = []
        self.sdpa_kv: list[tuple[int, int]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten.cat.default:
            self.cat_inputs.append([tuple(t.shape) for t in args[0] if t.dim() == 4])
        elif "scaled_dot_product" in func.__name__:
            self.sdpa_kv.append((args[1].data_ptr(), args[2].data_ptr()))
        return func(*args, **(kwargs or {}))

    def cached_copies(self, cached: int) -> int:
        """Concatenations that copy >= ``cached`` key positions (dim 2 of a [B,K,T,D] input)."""
        return sum(any(s[2] >= cached for s in shapes) for shapes in self.cat_inputs)


def _context(policy: T2MemPolicy, batch: int, seed: int):
    obs = make_obs(policy, batch, seed)
    states = written_states(policy, batch, seed)
    prefix = policy.encode_prefix(obs)
    return policy.denoise_context(prefix, policy.run_interface(prefix, states), obs.state)


def _cached_only(ctx: DenoiseContext, cached: int) -> DenoiseContext:
    """The same context with per-layer keys/values [B,K,P+N,D] (no stream slots): every step
    then concatenates the cache with the stream's keys (the loop before KV buffers)."""
    return ctx._replace(
        k=[t[:, :, :cached].contiguous() for t in ctx.k], v=[t[:, :, :cached].contiguous() for t in ctx.v]
    )


@torch.no_grad()
def test_euler_steps_reuse_the_kv_buffer_without_copying_the_prefix(policy):
    """Under no-grad, no step concatenates (copies) the prefix + interface KV: every SDPA call of
    layer l reads ctx.k[l] / ctx.v[l] themselves, whose stream tail the step overwrote in place,
    and whose cached part stays bit-identical. Control: the same observer counts 2 copies per
    layer per step on a cache-only context, so it does see a per-step copy when there is one."""
    c = policy.cfg
    ctx = _context(policy, 2, 35)
    cached = ctx.k[0].shape[2] - c.stream_len  # P + N
    assert all(t.shape[2] == ctx.mask.shape[-1] == cached + c.stream_len for t in [*ctx.k, *ctx.v])
    before = [t[:, :, :cached].clone() for t in [*ctx.k, *ctx.v]]
    ptrs = [t.data_ptr() for t in [*ctx.k, *ctx.v]]
    noise = make_noise(policy, 2, 36)
    with _KVLog() as log:
        policy.sample(ctx, noise)
    assert log.cached_copies(cached) == 0
    calls = c.num_steps * c.depth
    layer_kv = [(k.data_ptr(), v.data_ptr()) for k, v in zip(ctx.k, ctx.v)]
    assert log.sdpa_kv == [layer_kv[i % c.depth] for i in range(calls)]
    assert [t.data_ptr() for t in [*ctx.k, *ctx.v]] == ptrs
    assert all(torch.equal(t[:, :, :cached], b) for t, b in zip([*ctx.k, *ctx.v], before))
    assert all(t[:, :, cached:].abs().sum() > 0 for t in [*ctx.k, *ctx.v])  # the stream was written

    with _KVLog() as control:
        policy.sample(_cached_only(ctx, cached), noise)
    assert control.cached_copies(cached) == 2 * calls


@torch.no_grad()
def test_buffered_loop_equals_the_concatenating_loop(policy):
    """Bit for bit (CPU FP32): the KV-buffer loop, the per-step concatenation loop, and a second
    run over the same (already written) buffers; and through ``act``."""
    ctx = _context(policy, 3, 37)
    cached = ctx.k[0].shape[2] - policy.cfg.stream_len
    noise = make_noise(policy, 3, 38)
    ref = policy.sample(_cached_only(ctx, cached), noise)
    assert torch.equal(policy.sample(ctx, noise), ref)
    assert torch.equal(policy.sample(ctx, noise), ref)  # stale stream slots are never read
    assert not torch.allclose(ref, noise, atol=1e-2)


def test_training_velocity_concatenates_and_leaves_the_buffer_untouched(policy):
    """With grad on, ``velocity`` does not write the context's buffers (an in-place write would
    break a second differentiable call's backward): two calls on one context backpropagate, into
    the prefix's weights too, and equal the no-grad (in-place) velocity bit for bit."""
    ctx = _context(policy, 2, 39)
    cached = ctx.k[0].shape[2] - policy.cfg.stream_len
    assert ctx.k[0].requires_grad  # built with grad on: the buffers are part of the graph
    x, t1, t2 = make_noise(policy, 2, 40), torch.tensor([0.3, 0.7]), torch.tensor([0.9, 0.1])
    policy.zero_grad()
    v1, v2 = policy.velocity(ctx, x, t1), policy.velocity(ctx, x, t2)
    assert all(not t[:, :, cached:].any() for t in [*ctx.k, *ctx.v])  # stream slots still zero
    (v1.square().sum() + v2.square().sum()).backward()
    g = policy.vlm[0].attn.k.weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0
    with torch.no_grad():
        assert torch.equal(policy.velocity(ctx, x, t1), v1.detach())
        assert torch.equal(policy.velocity(ctx, x, t2), v2.detach())
    policy.zero_grad()


# ---------------------------------------------------------------------------------------------
# Reads precede writes, reset, write mask


def test_reads_precede_writes(policy):
    obs = make_obs(policy, 2, 40)
    states = written_states(policy, 2, 40)
    before = [s.map(torch.clone) for s in states]
    noise = make_noise(policy, 2, 41)
    with_write = policy.act(obs, states, noise=noise, write=True)
    without = policy.act(obs, states, noise=noise, write=False)
    assert without.pending is None and with_write.pending is not None
    assert torch.equal(with_write.actions, without.actions)
    assert states_equal(states, before)  # act wrote nothing
    after = policy.commit_write(with_write.pending).states
    assert states_equal(states, before)  # commit returns new states, inputs untouched
    assert not states_equal(after, before)
    nxt = policy.act(obs, after, noise=noise)
    assert not torch.allclose(nxt.actions, with_write.actions, atol=1e-5)
    # observe is the same read-then-write of the observation.
    observed = policy.observe(obs, states).states
    assert all(torch.allclose(x, y, atol=1e-6) for sa, sb in zip(observed, after) for x, y in zip(sa, sb))


def test_write_changes_every_layer_and_stats_are_sane(policy):
    obs = make_obs(policy, 2, 45)
    res = policy.observe(obs, policy.new_state(2))
    assert len(res.stats) == policy.cfg.depth
    for s0, s1, st in zip(policy.new_state(2), res.states, res.stats):
        assert not torch.equal(s0.w1, s1.w1)
        assert torch.all(st.step > 0) and torch.all(torch.isfinite(st.step))
        assert torch.all((st.beta >= 0.1) & (st.beta <= 1.0))
    assert set(res.timings) == {"prefix", "interface", "write"}


def test_reset_restores_w0_exactly(policy):
    w0 = policy.init_states()
    fresh = policy.new_state(3)
    for s, i in zip(fresh, w0):
        for t, t0 in zip(s, i):
            assert t.shape[0] == 3 and torch.equal(t, t0.expand_as(t)) and not t.requires_grad
    written = written_states(policy, 3, 50)
    assert not states_equal(written, fresh)
    reset = policy.reset_rows(written, torch.tensor([True, False, True]))
    assert states_equal(row(reset, 0), row(fresh, 0)) and states_equal(row(reset, 2), row(fresh, 2))
    assert states_equal(row(reset, 1), row(written, 1))
    fresh[0].w1.add_(1.0)  # copies are independent of W0 and of each other
    assert torch.equal(policy.new_state(1)[0].w1, w0[0].w1.detach())


def test_per_episode_write_mask(policy):
    obs = make_obs(policy, 3, 60)
    states = written_states(policy, 3, 60)
    mask = torch.tensor([True, False, True])
    r = policy.act(obs, states, noise=make_noise(policy, 3, 61), write=mask)
    new = policy.commit_write(r.pending).states
    assert states_equal(row(new, 1), row(states, 1))
    assert not states_equal(row(new, 0), row(states, 0)) and not states_equal(row(new, 2), row(states, 2))
    obs_new = policy.observe(obs, states, mask=mask).states
    assert states_equal(row(obs_new, 1), row(states, 1))
    with pytest.raises(ValueError, match="write mask"):
        policy.act(obs, states, write=torch.tensor([True, False]))


def test_in_place_writes_equal_functional_writes(policy):
    """The serving path commits into the given states, with the same result and the mask kept."""
    obs = make_obs(policy, 3, 65)
    states = written_states(policy, 3, 65)
    mask = torch.tensor([True, False, True])
    r = policy.act(obs, states, noise=make_noise(policy, 3, 66), write=mask)
    want = policy.commit_write(r.pending).states
    buf = [s.map(torch.clone) for s in states]
    ptrs = [t.data_ptr() for s in buf for t in s]
    got = policy.commit_write(r.pending, states=buf, in_place=True).states
    assert [t.data_ptr() for s in got for t in s] == ptrs
    assert all(torch.allclose(x, y, atol=1e-6) for sa, sb in zip(got, want) for x, y in zip(sa, sb))
    assert states_equal(row(got, 1), row(states, 1))
    observed = [s.map(torch.clone) for s in states]
    policy.observe(obs, observed, mask=mask, in_place=True)
    want_obs = policy.observe(obs, states, mask=mask).states
    assert all(torch.allclose(x, y, atol=1e-6) for sa, sb in zip(observed, want_obs) for x, y in zip(sa, sb))


def test_in_place_writes_follow_the_write_plan(policy):
    """Serving writes run by the plan's path: pinned on, the fused kernel (bit-equal to calling
    it directly); pinned off, the torch closed form (within FP32 rounding of the fused one);
    before any plan, the torch closed form."""
    old = policy.write_plan
    assert policy.write_kernel().startswith("B>=1 torch closed form")  # not planned yet
    obs = make_obs(policy, 2, 80)
    states = written_states(policy, 2, 80)
    pending = policy.act(obs, states, noise=make_noise(policy, 2, 81), write=True).pending
    try:
        assert policy.plan_writes("on").path_for(2) == "fused"
        assert policy.write_kernel().startswith("B>=1 fused CPU kernel")
        fused = [s.map(torch.clone) for s in states]
        policy.commit_write(pending, states=fused, in_place=True)
        direct = [s.map(torch.clone) for s in states]
        mems = policy.interface.memory
        rho = torch.stack([0.5 * torch.nn.functional.softplus(m.rho.detach()) for m in mems])
        with torch.no_grad():
            cpu_write.write_layers(direct, policy.init_states(), pending.keys, pending.values, rho)
        assert states_equal(fused, direct)
        plain = [s.map(torch.clone) for s in states]
        assert policy.plan_writes("off").path_for(2) == "torch"
        assert policy.write_kernel().startswith("B>=1 torch closed form")
        policy.commit_write(pending, states=plain, in_place=True)
    finally:
        policy.write_plan = old
    unplanned = [s.map(torch.clone) for s in states]
    policy.commit_write(pending, states=unplanned, in_place=True)
    assert states_equal(unplanned, plain)
    assert not states_equal(fused, plain)
    for sa, sb in zip(fused, plain):
        for x, y in zip(sa, sb):
            torch.testing.assert_close(x, y, atol=1e-6, rtol=1e-5)


def test_plan_writes_measures_both_paths_on_the_config_shapes(policy):
    """Under auto the plan times both paths at each batch size up to max_batch and serves the
    faster one at each (the choice itself is tested with injected timings in dispatch_test)."""
    old = policy.write_plan
    try:
        plan = policy.plan_writes("auto", max_batch=2, repeats=1)
    finally:
        policy.write_plan = old
    assert [b for b, _, _ in plan.measured] == [1, 2]
    for b, fused_ms, torch_ms in plan.measured:
        assert fused_ms > 0 and torch_ms > 0
        assert plan.path_for(b) == ("fused" if fused_ms < torch_ms else "torch")
    assert "ms per write" in plan.summary()


# ---------------------------------------------------------------------------------------------
# Batching


def test_batched_episodes_equal_one_at_a_time(policy):
    """Three episodes with different observations and histories, batched, equal the same
    episodes run one at a time (actions and writes), to atol 2e-5."""
    b = 3
    obs = make_obs(policy, b, 70)
    states = [s.map(torch.clone) for s in written_states(policy, b, 70)]
    # give the episodes different histories
    states = policy.observe(make_obs(policy, b, 71), states, mask=torch.tensor([True, False, True])).states
    noise = make_noise(policy, b, 72)
    batched = policy.act(obs, states, noise=noise, write=True)
    batched_states = policy.commit_write(batched.pending).states
    for i in range(b):
        single = policy.act(obs.rows([i]), row(states, i), noise=noise[i : i + 1], write=True)
        torch.testing.assert_close(single.actions, batched.actions[i : i + 1], atol=ATOL, rtol=1e-5)
        single_states = policy.commit_write(single.pending).states
        for sa, sb in zip(single_states, row(batched_states, i)):
            for x, y in zip(sa, sb):
                torch.testing.assert_close(x, y, atol=1e-6, rtol=1e-4)


def test_states_are_validated(policy):
    obs = make_obs(policy, 2, 80)
    with pytest.raises(ValueError, match="layers"):
        policy.act(obs, policy.new_state(2)[:-1])
    with pytest.raises(ValueError, match=r"states\[0\]\.w1"):
        policy.act(obs, policy.new_state(3))


# ---------------------------------------------------------------------------------------------
# Training


def test_loss_is_masked_and_normalized_per_chunk(policy):
    obs = make_obs(policy, 2, 90)
    states = policy.new_state(2)
    cfg = policy.cfg
    actions, mask = policy.prepare_actions(torch.randn(2, cfg.horizon, cfg.action_dim))
    valid = torch.ones(2, cfg.horizon, dtype=torch.bool)
    valid[1, cfg.horizon // 2 :] = False
    noise, tau = make_noise(policy, 2, 91), torch.tensor([0.4, 0.6])
    with torch.no_grad():
        out = policy.loss(obs, states, actions, valid, noise=noise, tau=tau)
        prefix = policy.encode_prefix(obs)
        ctx = policy.denoise_context(prefix, policy.run_interface(prefix, states), obs.state)
        v = policy.velocity(ctx, flow.noisy_actions(actions, noise, tau), tau)
    err = (v - (noise - actions))[..., : cfg.action_dim].pow(2)
    expect0 = err[0].mean()
    expect1 = err[1, : cfg.horizon // 2].mean()
    torch.testing.assert_close(out.loss, torch.stack([expect0, expect1]), atol=1e-6, rtol=1e-5)
    assert out.states is not states and states_equal(out.states, states) and out.stats is None
    assert mask.shape == (2, cfg.horizon, cfg.action_pad_dim) and not mask[..., cfg.action_dim :].any()


def test_loss_gradients_reach_memory_through_read_write_read():
    """Sequence: frame 0 reads and writes (no action loss), frame 1 reads and has the loss.
    Gradients reach W0, rho and the Q/K/V projections of every memory whose update has a
    consumer (all layers but the last)."""
    policy = tiny_policy(1).train()
    cfg = policy.cfg
    obs0, obs1 = make_obs(policy, 2, 100), make_obs(policy, 2, 101)
    actions, valid = policy.prepare_actions(torch.randn(2, cfg.horizon, cfg.action_dim))
    states = policy.new_state(2, differentiable=True)
    step0 = policy.loss(obs0, states, write=True)
    assert step0.loss is None and step0.stats is not None
    step1 = policy.loss(obs1, step0.states, actions, valid, generator=torch.Generator().manual_seed(0))
    step1.loss.mean().backward()
    for l in range(cfg.depth - 1):
        mem = policy.interface.memory[l]
        for name in ("w1", "b1", "w2", "b2", "rho", "alpha"):
            g = getattr(mem, name).grad
            assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, (l, name)
        for proj in (mem.q_proj, mem.k_proj, mem.v_proj):
            assert proj.weight.grad is not None and proj.weight.grad.abs().sum() > 0, l
    assert policy.interface.adapters[0].q.up.weight.grad.abs().sum() > 0
    assert policy.interface.embeddings.grad.abs().sum() > 0


def test_write_path_gradient_matches_finite_differences():
    """d loss(frame 1) / d rho_0 through the frame-0 write, autograd vs central differences (FP64)."""
    policy = tiny_policy(2).double().train()
    cfg = policy.cfg
    obs0, obs1 = make_obs(policy, 1, 110), make_obs(policy, 1, 111)
    obs0 = dataclasses.replace(obs0, state=obs0.state.double())
    obs1 = dataclasses.replace(obs1, state=obs1.state.double())
    actions, valid = policy.prepare_actions(torch.randn(1, cfg.horizon, cfg.action_dim))
    noise, tau = make_noise(policy, 1, 112).double(), torch.tensor([0.5], dtype=torch.float64)
    rho = policy.interface.memory[0].rho

    def objective() -> torch.Tensor:
        s1 = policy.loss(obs0, policy.new_state(1, differentiable=True), write=True).states
        return policy.loss(obs1, s1, actions.double(), valid, noise=noise, tau=tau).loss.sum()

    objective().backward()
    grad = rho.grad.item()
    h = 1e-4
    with torch.no_grad():
        rho += h
        up = objective().item()
        rho -= 2 * h
        down = objective().item()
        rho += h
    fd = (up - down) / (2 * h)
    assert abs(grad) > 1e-9
    assert abs(grad - fd) <= 1e-4 * abs(fd) + 1e-9, (grad, fd)
