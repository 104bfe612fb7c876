"""Tests of the fast-weight memory against an independent per-head float64 implementation.

The reference below is written the textbook way: one head at a time, the gradient from
``torch.func.grad``, the JVP from ``torch.func.jvp``, the probe evaluated at a materialised
W - q g, and W - W0 formed explicitly. The implementation under test shares none of that code.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch.func import grad, jvp

from t2mem import memory
from t2mem.memory import FastState

B, H, N, D, HID = 3, 4, 5, 6, 7


# ---------------------------------------------------------------------------------------------
# Independent reference (per head, float64, torch.func)


def _f(p, x):
    w1, b1, w2, b2 = p
    return F.gelu(x @ w1 + b1) @ w2 + b2


def _head_loss(p, k, v, heads):
    n, d = k.shape
    return ((_f(p, k) - v) ** 2).sum() / (heads * n * d)


def _tree_sq(p):
    return sum((t * t).sum() for t in p)


def _tree_dot(p, r):
    return sum((a * b).sum() for a, b in zip(p, r))


def reference_head_write(p, p0, k, v, rho, heads, adaptive=True):
    """One head's write, everything materialised. Returns (new_params, dict of scalars)."""
    n, d = k.shape
    loss = _head_loss(p, k, v, heads)
    g = grad(_head_loss)(p, k, v, heads)
    gsq = _tree_sq(g)
    _, jg = jvp(lambda *pp: _f(pp, k), tuple(p), tuple(g))
    c = 2.0 * (jg * jg).sum() / (heads * n * d)
    q = torch.clamp(gsq / torch.clamp(c, min=1e-30), 1e-12, 1e3)
    shifted = tuple(t - q * gt for t, gt in zip(p, g))
    b = (_head_loss(shifted, k, v, heads) - loss + gsq * q) / (q * q)
    ell = gsq / torch.clamp(2 * b, min=1e-30) if b > 0 else q
    ell = torch.clamp(ell, max=1e3)
    eta = 0.5 * F.softplus(rho) * ell
    delta = tuple(t - t0 for t, t0 in zip(p, p0))
    u = tuple(-gt for gt in g)
    dsq = _tree_sq(delta)
    a = _tree_dot(u, delta) / torch.clamp(torch.sqrt(gsq) * torch.sqrt(dsq), min=1e-12)
    err = _f(p, k) - v
    r = torch.clamp(err.pow(2).mean().sqrt() / torch.clamp(v.pow(2).mean().sqrt(), min=1e-8), 0, 1)
    if gsq <= 1e-24:
        nn_ = torch.zeros((), dtype=k.dtype)
    elif dsq <= 1e-24:
        nn_ = torch.ones((), dtype=k.dtype)
    else:
        nn_ = 1 - torch.clamp(a, 0, 1)
    z = nn_ * (1 + r) / 2
    beta = 0.1 + 0.9 * (3 * z**2 - 2 * z**3) if adaptive else torch.ones((), dtype=k.dtype)
    new = tuple(t - beta * eta * gt for t, gt in zip(p, g))
    return new, dict(loss=loss, grad_sq=gsq, curvature=c, q=q, b=b, ell=ell, eta=eta, beta=beta, g=g, jg=jg)


def reference_write(state, init, k, v, rho, adaptive=True):
    """Loop over episodes and heads with the reference. Returns (FastState, stats dict [B,H])."""
    bsz, heads = k.shape[0], k.shape[1]
    out = [torch.empty_like(t) for t in state]
    stats = {}
    for bi in range(bsz):
        for hi in range(heads):
            p = tuple(t[bi, hi] for t in state)
            p0 = tuple(t[0, hi] for t in init)
            new, st = reference_head_write(p, p0, k[bi, hi], v[bi, hi], rho, heads, adaptive)
            for o, t in zip(out, new):
                o[bi, hi] = t
            for name, val in st.items():
                if name in ("g", "jg"):
                    continue
                stats.setdefault(name, torch.zeros(bsz, heads, dtype=k.dtype))[bi, hi] = val
    return FastState(*out), stats


# ---------------------------------------------------------------------------------------------
# Fixtures


def make_case(seed=0, dtype=torch.float64, drift=0.05, batch=B):
    gen = torch.Generator().manual_seed(seed)
    init = memory.init_state(H, D, HID, std=0.3, generator=gen, dtype=dtype)
    state = memory.expand_state(init, batch)
    state = state.map(lambda t: t + drift * torch.randn(t.shape, generator=gen, dtype=dtype))
    k = torch.randn(batch, H, N, D, generator=gen, dtype=dtype)
    v = torch.randn(batch, H, N, D, generator=gen, dtype=dtype)
    rho = torch.tensor(math.log(math.e - 1.0) + 0.3, dtype=dtype)
    return state, init, k, v, rho


def materialised_grad(k, bw):
    """g from the factored pieces (test-only; the implementation never forms it)."""
    return FastState(w1=k.transpose(-1, -2) @ bw.dz, b1=bw.gb1, w2=bw.a.transpose(-1, -2) @ bw.dy, b2=bw.gb2)


def _grams(k, bw):
    return k @ k.transpose(-1, -2), bw.a @ bw.a.transpose(-1, -2)


def assert_state_close(a: FastState, b: FastState, tol):
    for name, x, y in zip(FastState._fields, a, b):
        torch.testing.assert_close(x, y, rtol=tol, atol=tol, msg=f"field {name}")


# ---------------------------------------------------------------------------------------------
# Agreement with the reference


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("adaptive", [True, False])
def test_write_matches_reference(seed, adaptive):
    state, init, k, v, rho = make_case(seed)
    new, stats = memory.write(state, init, k, v, rho, adaptive=adaptive)
    ref_new, ref = reference_write(state, init, k, v, rho, adaptive=adaptive)
    assert_state_close(new, ref_new, 1e-9)
    for name in ("loss", "grad_sq", "curvature", "q", "b", "ell", "eta", "beta"):
        torch.testing.assert_close(getattr(stats, name), ref[name], rtol=1e-9, atol=1e-12, msg=name)
    # The drifted states exercise the interior of beta, not only its clamps.
    if adaptive:
        assert ((stats.beta > 0.1 + 1e-6) & (stats.beta < 1 - 1e-6)).any()


def test_gradient_and_jvp_match_reference():
    state, init, k, v, rho = make_case(3)
    _, bw = memory.loss_backward(state, k, v)
    g = materialised_grad(k, bw)
    dy_t, _ = memory.jvp_params(state, *_grams(k, bw), bw)
    for bi in range(B):
        for hi in range(H):
            p = tuple(t[bi, hi] for t in state)
            g_ref = grad(_head_loss)(p, k[bi, hi], v[bi, hi], H)
            for x, y in zip((t[bi, hi] for t in g), g_ref):
                torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-14)
            _, jg_ref = jvp(lambda *pp, kk=k[bi, hi]: _f(pp, kk), p, tuple(g_ref))
            torch.testing.assert_close(dy_t[bi, hi], jg_ref, rtol=1e-9, atol=1e-14)
    torch.testing.assert_close(memory.grad_sq_norm(*_grams(k, bw), bw), memory.sq_norm(g), rtol=1e-10, atol=0)


def test_jvp_matches_finite_differences():
    state, init, k, v, rho = make_case(4)
    _, bw = memory.loss_backward(state, k, v)
    g = materialised_grad(k, bw)
    dy_t, _ = memory.jvp_params(state, *_grams(k, bw), bw)
    eps = 1e-6
    plus = memory.read(FastState(*(w + eps * gg for w, gg in zip(state, g))), k)
    minus = memory.read(FastState(*(w - eps * gg for w, gg in zip(state, g))), k)
    fd = (plus - minus) / (2 * eps)
    torch.testing.assert_close(dy_t, fd, rtol=1e-6, atol=1e-9)


def test_probe_loss_matches_materialised_step():
    state, init, k, v, rho = make_case(5)
    _, bw = memory.loss_backward(state, k, v)
    g = materialised_grad(k, bw)
    _, dz_t = memory.jvp_params(state, *_grams(k, bw), bw)
    q = torch.rand(B, H, dtype=torch.float64) * 3
    got = memory.probe_loss(state, v, bw, dz_t, q)
    qq = q[..., None, None]
    shifted = FastState(
        w1=state.w1 - qq * g.w1, b1=state.b1 - q[..., None] * g.b1,
        w2=state.w2 - qq * g.w2, b2=state.b2 - q[..., None] * g.b2,
    )  # fmt: skip
    want, _ = memory.loss_backward(shifted, k, v)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-14)


def test_read_is_the_mlp():
    state, _, k, _, _ = make_case(6)
    want = F.gelu(k @ state.w1 + state.b1[:, :, None]) @ state.w2 + state.b2[:, :, None]
    torch.testing.assert_close(memory.read(state, k), want, rtol=1e-12, atol=1e-14)
    assert memory.read(state, k).shape == (B, H, N, D)


def test_fp32_agrees_with_fp64():
    state, init, k, v, rho = make_case(7)
    new64, st64 = memory.write(state, init, k, v, rho)
    to32 = lambda s: s.map(lambda t: t.float())  # noqa: E731
    new32, st32 = memory.write(to32(state), to32(init), k.float(), v.float(), rho.float())
    assert all(t.dtype == torch.float32 for t in new32)
    assert_state_close(to32(new64), new32, 1e-4)
    torch.testing.assert_close(st32.beta.double(), st64.beta, rtol=1e-3, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# Edge cases


def test_first_write_from_init_has_novelty_one():
    _, init, k, v, rho = make_case(8)
    state = memory.expand_state(init, B)
    new, stats = memory.write(state, init, k, v, rho)
    assert torch.equal(stats.novelty, torch.ones(B, H, dtype=torch.float64))
    assert torch.equal(stats.align, torch.zeros(B, H, dtype=torch.float64))
    z = (1 + stats.residual) / 2
    torch.testing.assert_close(stats.beta, 0.1 + 0.9 * (3 * z**2 - 2 * z**3), rtol=1e-12, atol=0)
    ref_new, ref = reference_write(state, init, k, v, rho)
    assert_state_close(new, ref_new, 1e-9)


def test_zero_gradient_leaves_state_unchanged():
    # V = f_W(K) exactly: the loss and its gradient are zero.
    state, init, k, _, rho = make_case(9)
    v = memory.read(state, k)
    new, stats = memory.write(state, init, k, v, rho)
    assert torch.all(stats.grad_sq == 0)
    assert torch.all(stats.novelty == 0)
    for a, b in zip(new, state):
        assert torch.equal(a, b)


def test_masked_rows_unchanged():
    state, init, k, v, rho = make_case(10)
    mask = torch.tensor([True, False, True])
    new, stats = memory.write(state, init, k, v, rho, mask=mask)
    full, _ = memory.write(state, init, k, v, rho)
    for a, b, c in zip(new, state, full):
        assert torch.equal(a[1], b[1])
        assert torch.equal(a[0], c[0]) and torch.equal(a[2], c[2])
        assert not torch.equal(a[0], b[0])
    assert torch.all(stats.step[1] == 0) and torch.all(stats.step[0] > 0)


def test_mask_shape_is_checked():
    state, init, k, v, rho = make_case(10)
    with pytest.raises(ValueError, match=r"mask: expected a bool tensor of shape \(3,\)"):
        memory.write(state, init, k, v, rho, mask=torch.ones(2, dtype=torch.bool))


def test_non_adaptive_has_beta_one_and_same_eta():
    state, init, k, v, rho = make_case(11)
    _, st_a = memory.write(state, init, k, v, rho, adaptive=True)
    _, st_n = memory.write(state, init, k, v, rho, adaptive=False)
    assert torch.all(st_n.beta == 1)
    torch.testing.assert_close(st_n.eta, st_a.eta, rtol=0, atol=0)
    assert not torch.allclose(st_a.beta, st_n.beta)


@pytest.mark.parametrize("adaptive", [True, False])
def test_write_lowers_loss_on_written_bindings(adaptive):
    state, init, k, v, rho = make_case(12)
    new, stats = memory.write(state, init, k, v, rho, adaptive=adaptive)
    after, _ = memory.loss_backward(new, k, v)
    assert torch.all(after < stats.loss)


def test_sizes_at_reference():
    assert memory.state_numel(16, 64, 256) == 529_408
    nbytes = memory.state_nbytes(16, 64, 256, 18)
    assert nbytes == 9_529_344 * 4
    assert round(nbytes / 2**20, 2) == 36.35
    w0 = memory.init_state(16, 64, 256)
    assert w0.nbytes == 529_408 * 4
    assert all(t.dtype == torch.float32 for t in w0)
    assert torch.all(w0.b1 == 0) and torch.all(w0.b2 == 0)
    assert abs(w0.w1.std().item() - 0.02) < 1e-3


def test_expand_state_gives_independent_copies():
    init = memory.init_state(2, 3, 4)
    st = memory.expand_state(init, 2)
    st.w1[0].add_(1.0)
    assert torch.equal(st.w1[1], init.w1[0])
    assert torch.equal(init.w1[0] + 1.0, st.w1[0])


# ---------------------------------------------------------------------------------------------
# Training path


def _frozen_scalars(state, init, k1, v1, k2, v2, rho):
    """beta * ell of both writes at the base point (constants for the frozen function)."""
    with torch.no_grad():
        s1, st1 = memory.write(state, init, k1, v1, rho)
        _, st2 = memory.write(s1, init, k2, v2, rho)
    return st1.beta * st1.ell, st2.beta * st2.ell


def _chain_frozen(init, k1, v1, k2, v2, q, rho, c1, c2):
    """read -> write -> write -> read with beta and ell held at constants c1, c2."""
    state = init.map(lambda t: t.expand(B, *t.shape[1:]))
    r0 = memory.read(state, q)
    mult = 0.5 * F.softplus(rho)
    _, bw = memory.loss_backward(state, k1, v1)
    state = memory.apply_update(state, k1, bw, c1 * mult)
    _, bw = memory.loss_backward(state, k2, v2)
    state = memory.apply_update(state, k2, bw, c2 * mult)
    return r0, memory.read(state, q)


def _chain(init, k1, v1, k2, v2, q, rho):
    state = init.map(lambda t: t.expand(B, *t.shape[1:]))
    r0 = memory.read(state, q)
    state, _ = memory.write(state, init, k1, v1, rho)
    state, _ = memory.write(state, init, k2, v2, rho)
    return r0, memory.read(state, q)


def _small_inputs(seed):
    gen = torch.Generator().manual_seed(seed)
    dt = torch.float64
    init = memory.init_state(2, 3, 4, std=0.4, generator=gen, dtype=dt)
    ks = [torch.randn(B, 2, 2, 3, generator=gen, dtype=dt, requires_grad=True) for _ in range(5)]
    rho = torch.tensor(0.4, dtype=dt, requires_grad=True)
    init = init.map(lambda t: t.clone().requires_grad_(True))
    return init, ks, rho


def test_gradcheck_read_write_write_read():
    init, (k1, v1, k2, v2, q), rho = _small_inputs(13)
    c1, c2 = _frozen_scalars(
        init.map(lambda t: t.detach().expand(B, *t.shape[1:])), init, k1, v1, k2, v2, rho
    )

    def fn(k1, v1, k2, v2, rho, w1, b1, w2, b2):
        return _chain_frozen(FastState(w1, b1, w2, b2), k1, v1, k2, v2, q.detach(), rho, c1, c2)

    inputs = (k1, v1, k2, v2, rho, *init)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)
    # Second order through g: gradgradcheck of the same chain.
    assert torch.autograd.gradgradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_write_gradients_equal_frozen_curvature_gradients():
    """Autograd through ``write`` treats beta and ell as constants, as the paper prescribes."""
    init, (k1, v1, k2, v2, q), rho = _small_inputs(14)
    c1, c2 = _frozen_scalars(
        init.map(lambda t: t.detach().expand(B, *t.shape[1:])), init, k1, v1, k2, v2, rho
    )
    inputs = (k1, v1, k2, v2, q, rho, *init)
    w = torch.randn(B, 2, 2, 3, dtype=torch.float64)
    out = (_chain(init, k1, v1, k2, v2, q, rho)[1] * w).sum()
    got = torch.autograd.grad(out, inputs)
    out_f = (_chain_frozen(init, k1, v1, k2, v2, q, rho, c1, c2)[1] * w).sum()
    want = torch.autograd.grad(out_f, inputs)
    for i, (a, b) in enumerate(zip(got, want)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13, msg=f"input {i}")
        assert a.abs().sum() > 0, f"input {i} receives no gradient"


def test_beta_and_ell_carry_no_gradient():
    init, (k1, v1, _, _, _), rho = _small_inputs(15)
    state = init.map(lambda t: t.expand(B, *t.shape[1:]))
    new, stats = memory.write(state, init, k1, v1, rho)
    for name in WRITE_STAT_NAMES:
        assert not getattr(stats, name).requires_grad, name
    assert all(t.requires_grad for t in new)


WRITE_STAT_NAMES = memory.WriteStats._fields


# ---------------------------------------------------------------------------------------------
# Serving forms: in place, fused over layers


@pytest.mark.parametrize("masked", [False, True])
def test_in_place_write_equals_functional_write(masked):
    state, init, k, v, rho = make_case(16)
    mask = torch.tensor([True, False, True]) if masked else None
    want, st_want = memory.write(state, init, k, v, rho, mask=mask)
    buf = state.map(torch.clone)
    ptrs = [t.data_ptr() for t in buf]
    got, st_got = memory.write(buf, init, k, v, rho, mask=mask, out=buf)
    assert [t.data_ptr() for t in got] == ptrs
    assert_state_close(got, want, 1e-12)
    torch.testing.assert_close(st_got.step, st_want.step, rtol=0, atol=0)
    if masked:
        for a, b in zip(got, state):
            assert torch.equal(a[1], b[1])


def test_in_place_write_into_separate_buffer_leaves_input():
    state, init, k, v, rho = make_case(17)
    before = state.map(torch.clone)
    out = state.map(torch.empty_like)
    got, _ = memory.write(state, init, k, v, rho, out=out)
    want, _ = memory.write(state, init, k, v, rho)
    assert_state_close(got, want, 1e-12)
    for a, b in zip(state, before):
        assert torch.equal(a, b)


def test_layers_fuse_into_leading_dims():
    """A [L,B] stack of layers with per-layer rho equals L separate writes."""
    layers = 2
    cases = [make_case(20 + i) for i in range(layers)]
    state = FastState(*(torch.stack([c[0][f] for c in cases]) for f in range(4)))  # [L,B,H,...]
    init = FastState(*(torch.stack([c[1][f] for c in cases]) for f in range(4)))  # [L,1,H,...]
    k = torch.stack([c[2] for c in cases])  # [L,B,H,N,d]
    v = torch.stack([c[3] for c in cases])  # [L,B,H,N,d]
    rho = torch.stack([c[4] for c in cases])[:, None, None]  # [L,1,1]
    fused, st = memory.write(state, init, k, v, rho)
    for layer, (s, i0, kk, vv, r) in enumerate(cases):
        one, st1 = memory.write(s, i0, kk, vv, r)
        assert_state_close(FastState(*(t[layer] for t in fused)), one, 1e-12)
        torch.testing.assert_close(st.beta[layer], st1.beta, rtol=1e-12, atol=0)


@pytest.mark.parametrize("chunk_rows", [1, 2])
def test_displacement_in_blocks_equals_one_block(monkeypatch, chunk_rows):
    state, init, k, v, rho = make_case(18)
    want, st_want = memory.write(state, init, k, v, rho)
    row_bytes = state.w1[0].nbytes
    monkeypatch.setattr(memory, "_DISP_CHUNK_BYTES", chunk_rows * row_bytes)
    got, st_got = memory.write(state, init, k, v, rho)
    torch.testing.assert_close(st_got.align, st_want.align, rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(st_got.beta, st_want.beta, rtol=1e-13, atol=1e-15)
    assert_state_close(got, want, 1e-13)
