"""Fast-weight memory: one layer's fast state and its read and adaptive write.

Each memory head is a two-layer MLP whose weights are the fast state:

    f(x) = gelu_exact(x @ w1 + b1) @ w2 + b2,      x: [..., d] -> [..., d]

Shapes (B episodes, H heads, N interface tokens, d head width, h hidden width):

    w1 [B,H,d,h]   b1 [B,H,h]   w2 [B,H,h,d]   b2 [B,H,d]        (FP32 in serving)

``read`` applies f to queries. ``write`` performs one self-supervised step on the per-head
associative loss with the curvature-calibrated step size and the adaptive scale beta of the
paper's Appendix A. Everything is closed form and batched over (episodes x heads): the
gradient and the Jacobian-vector product are derived by hand and never materialised as
state-sized tensors (the gradient of w1 is K^T dz, a rank-N outer product, so every quantity
that needs it is evaluated through N x N Gram matrices instead). The only state-sized work in
a write is the forward through w2, the probe and JVP products with w2, the displacement
W - W0, and the update itself.

Differentiability (training): gradients flow through the state recurrence, through the
gradient g (a write is twice differentiable), through k, v, the init and rho. The curvature
quantities (q, b, ell) and beta are computed on detached tensors and carry no gradient.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F

# Guards of Appendix A.
Q_MIN, Q_MAX = 1e-12, 1e3
ELL_CAP = 1e3
TINY_DENOM = 1e-30
ALIGN_EPS = 1e-12
RMS_EPS = 1e-8
NORM_SQ_ZERO = 1e-24
BETA_MIN = 0.1

_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)


class FastState(NamedTuple):
    """One layer's fast weights for a batch of episodes (or W0 with a leading 1)."""

    w1: torch.Tensor  # [B,H,d,h]
    b1: torch.Tensor  # [B,H,h]
    w2: torch.Tensor  # [B,H,h,d]
    b2: torch.Tensor  # [B,H,d]

    @property
    def batch(self) -> int:
        return self.w1.shape[0]

    @property
    def heads(self) -> int:
        return self.w1.shape[1]

    @property
    def nbytes(self) -> int:
        """Bytes held by this state (all episodes)."""
        return sum(t.numel() * t.element_size() for t in self)

    def map(self, fn) -> FastState:
        """Apply ``fn`` to every field: ``state.map(lambda t: t.clone())``."""
        return FastState(*(fn(t) for t in self))


class WriteStats(NamedTuple):
    """Per-head diagnostics of one write, all ``[B,H]`` and detached.

    ``loss`` is the head's contribution L_h = ||f_h(K_h) - V_h||^2 / (H N d) before the write
    (their sum over heads is the layer loss); ``eta`` the curvature-calibrated step
    0.5 softplus(rho) ell; ``beta`` the adaptive scale; ``step`` = beta * eta * mask, the
    coefficient actually applied to -g.
    """

    loss: torch.Tensor
    grad_sq: torch.Tensor  # G = ||g_h||^2
    curvature: torch.Tensor  # C = 2 ||J_f g_h||^2 / (H N d)
    q: torch.Tensor
    b: torch.Tensor
    ell: torch.Tensor
    eta: torch.Tensor
    align: torch.Tensor  # a
    residual: torch.Tensor  # r
    novelty: torch.Tensor  # n
    beta: torch.Tensor
    step: torch.Tensor


# ---------------------------------------------------------------------------------------------
# Sizes


def state_numel(heads: int, head_dim: int, hidden: int) -> int:
    """Scalars in one episode's fast state of one layer: H (2 d h + h + d)."""
    return heads * (2 * head_dim * hidden + hidden + head_dim)


def state_nbytes(heads: int, head_dim: int, hidden: int, layers: int, itemsize: int = 4) -> int:
    """Bytes of one episode's fast state over all memory layers (FP32 by default).

    Reference (H=16, d=64, h=256, 18 layers): 9,529,344 scalars = 38,117,376 B = 36.35 MiB.
    """
    return layers * state_numel(heads, head_dim, hidden) * itemsize


def init_state(
    heads: int,
    head_dim: int,
    hidden: int,
    *,
    std: float = 0.02,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> FastState:
    """A fresh W0 with a leading batch dim of 1: matrices ~ N(0, std^2), zero biases."""
    w1 = torch.randn(1, heads, head_dim, hidden, generator=generator, dtype=dtype, device=device)
    w2 = torch.randn(1, heads, hidden, head_dim, generator=generator, dtype=dtype, device=device)
    return FastState(
        w1=w1.mul_(std),
        b1=torch.zeros(1, heads, hidden, dtype=dtype, device=device),
        w2=w2.mul_(std),
        b2=torch.zeros(1, heads, head_dim, dtype=dtype, device=device),
    )


def expand_state(init: FastState, batch: int) -> FastState:
    """Independent copies of W0 (fields [1,H,...]) for ``batch`` episodes: a reset."""
    return init.map(lambda t: t.expand(batch, *t.shape[1:]).clone())


# ---------------------------------------------------------------------------------------------
# Pointwise pieces


def gelu_vjp(grad: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """grad * gelu'(z) for exact GELU, gelu'(z) = Phi(z) + z phi(z), in one fused kernel.

    Elementwise on any shape; twice differentiable (autograd knows its derivative), so it
    serves both the closed-form gradient (training differentiates through it) and the JVP.
    """
    return torch.ops.aten.gelu_backward(grad, z)


def _bias_rows(b: torch.Tensor) -> torch.Tensor:
    """[*,H,k] -> [*,H,1,k] for adding a per-head bias to every token row."""
    return b.unsqueeze(-2)


def _dot_hw(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """<x, y> over the last two dims: [*,H,N,k] x2 -> [*,H] (a product and a sum: on CPU this
    is ~5x faster than the same contraction as a batched matrix-vector product)."""
    return (x * y).sum(dim=(-2, -1))


def _sq_hw(x: torch.Tensor) -> torch.Tensor:
    """Squared Frobenius norm over the last two dims: [*,H,N,k] -> [*,H]."""
    return torch.linalg.vector_norm(x, dim=(-2, -1)).square()


def _gram(x: torch.Tensor) -> torch.Tensor:
    """Token Gram matrix x x^T: [*,H,N,k] -> [*,H,N,N]. Cost: N^2 k per head."""
    return torch.matmul(x, x.transpose(-1, -2))


def _loss_scale(k: torch.Tensor) -> float:
    """1 / (H N d) for bindings k [*,H,N,d]."""
    return 1.0 / (k.shape[-3] * k.shape[-2] * k.shape[-1])


# ---------------------------------------------------------------------------------------------
# Read


def forward(state: FastState, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """f_W(x) and its hidden pre/post activations.

    Args: x [*,H,N,d] (dtype of the state); state fields [*,H,...] (leading dims broadcast).
    Returns: y [*,H,N,d], z [*,H,N,h] (pre-activation), a [*,H,N,h] (= gelu(z)).
    Cost: 2 H N d h multiply-adds per episode; reads the state once.
    """
    z = affine(x, state.w1, state.b1)  # [*,H,N,h]
    a = F.gelu(z)  # [*,H,N,h]
    y = affine(a, state.w2, state.b2)  # [*,H,N,d]
    return y, z, a


def affine(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """x @ w + b per head: x [*,H,N,i], w [*,H,i,o], b [*,H,o] -> [*,H,N,o]. Differentiable.

    One fused ``baddbmm`` when x and w share their (contiguous) leading dims, the serving and
    training case; broadcasting otherwise (e.g. W0 with a leading 1 against a batch).
    """
    if x.shape[:-2] == w.shape[:-2] and x.is_contiguous() and w.is_contiguous():
        n, i, o = x.shape[-2], x.shape[-1], w.shape[-1]
        out = torch.baddbmm(b.reshape(-1, 1, o), x.reshape(-1, n, i), w.reshape(-1, i, o))
        return out.view(*x.shape[:-1], o)
    return torch.matmul(x, w) + _bias_rows(b)


def read(state: FastState, q: torch.Tensor) -> torch.Tensor:
    """Memory readout R = f_W(Q).

    Args: state fields [B,H,...] (or [1,H,...], broadcast); q [B,H,N,d].
    Returns: r [B,H,N,d], same dtype as q. Differentiable in state and q.
    Cost: 2 H N d h multiply-adds per episode; reads the state once.
    """
    return forward(state, q)[0]


# ---------------------------------------------------------------------------------------------
# Write: the pieces


class Backward(NamedTuple):
    """Closed-form pieces of g = dL/dW for one write, kept in token space.

    The gradient itself is g_w1 = K^T dz, g_b1 = sum_n dz, g_w2 = a^T dy, g_b2 = sum_n dy:
    rank-N outer products that are never formed.
    """

    z: torch.Tensor  # [*,H,N,h] pre-activation at K
    a: torch.Tensor  # [*,H,N,h] gelu(z)
    err: torch.Tensor  # [*,H,N,d] f_W(K) - V
    dy: torch.Tensor  # [*,H,N,d] dL/dy
    dz: torch.Tensor  # [*,H,N,h] dL/dz
    gb1: torch.Tensor  # [*,H,h]
    gb2: torch.Tensor  # [*,H,d]


def loss_backward(state: FastState, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, Backward]:
    """Per-head loss L_h = ||f_h(K_h) - V_h||^2 / (H N d) and the closed-form gradient pieces.

    Args: k, v [*,H,N,d]. Returns: loss [*,H] and ``Backward``. Differentiable (twice).
    Cost: 3 H N d h multiply-adds per episode (K @ w1, a @ w2, dy @ w2^T).
    """
    scale = _loss_scale(k)
    y, z, a = forward(state, k)
    err = y - v  # [*,H,N,d]; V = read(K) gives an exact zero
    loss = _sq_hw(err) * scale  # [*,H]
    dy = err * (2.0 * scale)  # [*,H,N,d]
    dz = gelu_vjp(torch.matmul(dy, state.w2.transpose(-1, -2)), z)  # [*,H,N,h]
    return loss, Backward(z=z, a=a, err=err, dy=dy, dz=dz, gb1=dz.sum(-2), gb2=dy.sum(-2))


def grad_sq_norm(gram_k: torch.Tensor, gram_a: torch.Tensor, bw: Backward) -> torch.Tensor:
    """G = ||g||^2 per head from N x N Gram matrices (no state-sized tensor).

    ||K^T dz||_F^2 = <K K^T, dz dz^T>,  ||a^T dy||_F^2 = <a a^T, dy dy^T>.
    Args: gram_k = K K^T, gram_a = a a^T, both [*,H,N,N]. Returns [*,H].
    Cost: N^2 (h + d) multiply-adds per head.
    """
    return (
        _dot_hw(gram_k, _gram(bw.dz))
        + _dot_hw(gram_a, _gram(bw.dy))
        + bw.gb1.square().sum(-1)
        + bw.gb2.square().sum(-1)
    )


def jvp_params(
    state: FastState, gram_k: torch.Tensor, gram_a: torch.Tensor, bw: Backward
) -> tuple[torch.Tensor, torch.Tensor]:
    """J_f g: the change of f_W(K) along the parameter direction g, and the hidden tangent.

    dz_t = K g_w1 + g_b1 = (K K^T) dz + g_b1                                   [*,H,N,h]
    dy_t = (gelu'(z) dz_t) @ w2 + a g_w2 + g_b2 = (gelu'(z) dz_t) @ w2 + (a a^T) dy + g_b2
    Returns (dy_t [*,H,N,d], dz_t [*,H,N,h]). Cost: H N d h (+ Gram terms) per episode.
    """
    dz_t = torch.matmul(gram_k, bw.dz) + _bias_rows(bw.gb1)  # [*,H,N,h]
    dy_t = torch.matmul(gelu_vjp(dz_t, bw.z), state.w2)  # [*,H,N,d]
    dy_t = dy_t + (torch.matmul(gram_a, bw.dy) + _bias_rows(bw.gb2))
    return dy_t, dz_t


def probe_loss(
    state: FastState,
    v: torch.Tensor,
    bw: Backward,
    dz_t: torch.Tensor,
    step: torch.Tensor,
) -> torch.Tensor:
    """L_h(W - q g) per head without forming W - q g.

    The pre-activation is linear in (w1, b1): z' = z - q dz_t. The output is
    y' = gelu(z') (w2 - q g_w2) + b2 - q g_b2 = gelu(z') w2 + b2 - q (gelu(z') a^T dy + g_b2).
    Args: v [*,H,N,d], step q [*,H]. Returns [*,H]. Cost: H N d h per episode.
    """
    qs = step[..., None, None]  # [*,H,1,1]
    a_p = F.gelu(torch.addcmul(bw.z, qs, dz_t, value=-1.0))  # [*,H,N,h]
    cross = torch.matmul(torch.matmul(a_p, bw.a.transpose(-1, -2)), bw.dy)  # [*,H,N,d]
    err = torch.matmul(a_p, state.w2) + (_bias_rows(state.b2) - v)  # [*,H,N,d]
    err = err - qs * (cross + _bias_rows(bw.gb2))
    return _sq_hw(err) * _loss_scale(v)


def curvature_step(
    loss: torch.Tensor,
    grad_sq: torch.Tensor,
    curvature: torch.Tensor,
    probe: Callable[[torch.Tensor], torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss-Newton ratio q, line-probe curvature b and the step ell (Appendix A). All [*,H].

    q   = clip(G / max(C, 1e-30), 1e-12, 1e3)
    b   = (L_h(W - q g) - L_h(W) + G q) / q^2
    ell = min(1e3, G / max(2b, 1e-30) if b > 0 else q)
    ``probe(q)`` evaluates L_h(W - q g).
    """
    q = (grad_sq / curvature.clamp_min(TINY_DENOM)).clamp(Q_MIN, Q_MAX)
    b = (probe(q) - loss + grad_sq * q) / (q * q)
    ell = torch.where(b > 0, grad_sq / (2.0 * b).clamp_min(TINY_DENOM), q).clamp_max(ELL_CAP)
    return q, b, ell


def adaptive_scale(
    grad_sq: torch.Tensor,
    grad_dot_disp: torch.Tensor,
    disp_sq: torch.Tensor,
    residual: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Alignment a, novelty n and beta in [0.1, 1] (Appendix A). All [*,H].

    u = -g, Delta = W - W0:  a = <u, Delta> / max(||u|| ||Delta||, 1e-12)
    n = 1 - clip(a, 0, 1), except n = 0 if ||u||^2 <= 1e-24, else n = 1 if ||Delta||^2 <= 1e-24
    z = n (1 + r) / 2,  beta = 0.1 + 0.9 (3 z^2 - 2 z^3)
    """
    at_init = disp_sq <= NORM_SQ_ZERO  # Delta = 0 (a reset): <u, Delta> = 0 exactly
    align = -grad_dot_disp / (grad_sq.sqrt() * disp_sq.sqrt()).clamp_min(ALIGN_EPS)
    align = torch.where(at_init, torch.zeros_like(align), align)
    novelty = 1.0 - align.clamp(0.0, 1.0)
    novelty = torch.where(at_init, torch.ones_like(novelty), novelty)
    novelty = torch.where(grad_sq <= NORM_SQ_ZERO, torch.zeros_like(novelty), novelty)
    zz = novelty * (1.0 + residual) * 0.5
    beta = BETA_MIN + (1.0 - BETA_MIN) * (zz * zz * (3.0 - 2.0 * zz))
    return align, novelty, beta


def residual_ratio(err_sq: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """r = clip(RMS(f(K) - V) / max(RMS(V), 1e-8), 0, 1) per head.

    Args: err_sq = ||f(K) - V||^2 per head [*,H]; v [*,H,N,d]. Returns [*,H].
    """
    count = v.shape[-2] * v.shape[-1]
    rms_err = (err_sq / count).sqrt()
    rms_v = (_sq_hw(v) / count).sqrt()
    return (rms_err / rms_v.clamp_min(RMS_EPS)).clamp(0.0, 1.0)


def displacement_terms(
    state: FastState, init: FastState, k: torch.Tensor, v: torch.Tensor, bw: Backward
) -> tuple[torch.Tensor, torch.Tensor]:
    """<g, Delta> and ||Delta||^2 per head for Delta = W - W0.

    <g, Delta> = <g, W> - <g, W0>, both in token space: <g_w1, X> = <K^T dz, X> = <dz, K X> and
    <g_w2, X> = <dy, a X>, where K W1 = z - b1 and a W2 = y - b2 are the forward's own products,
    so only K W0_1 and a W0_2 are new, one matrix product per head shared by all episodes. The
    difference loses about eps |W| / |Delta| relative accuracy, which is harmless: the first
    write (Delta = 0) takes n = 1 from ||Delta||^2, which is formed exactly, and after it
    |Delta| is a sizeable fraction of |W|. Returns ([*,H], [*,H]).
    Cost: 2 H N d h multiply-adds per head (not per episode) plus one read of W and W0.
    """
    y = bw.err + v  # [*,H,N,d] f_W(K)
    dot_w = (
        _dot_hw(bw.dz, bw.z - _bias_rows(state.b1))
        + _dot_hw(bw.dy, y - _bias_rows(state.b2))
        + (bw.gb1 * state.b1).sum(-1)
        + (bw.gb2 * state.b2).sum(-1)
    )
    dot_w0 = (
        _dot_hw(bw.dz, _shared_matmul(k, init.w1))
        + _dot_hw(bw.dy, _shared_matmul(bw.a, init.w2))
        + (bw.gb1 * init.b1).sum(-1)
        + (bw.gb2 * init.b2).sum(-1)
    )
    sq = (
        _sq_dist(state.w1, init.w1)
        + _sq_dist(state.w2, init.w2)
        + (state.b1 - init.b1).square().sum(-1)
        + (state.b2 - init.b2).square().sum(-1)
    )
    return dot_w - dot_w0, sq


def _shared_matmul(x: torch.Tensor, w0: torch.Tensor) -> torch.Tensor:
    """x @ w0 for x [*,H,N,i] and a W0 field w0 [1..,H,i,o] shared by every row of *.

    Folds all rows into the token dim: one [H, R N, i] @ [H, i, o] product per head instead of
    R products of N rows each (and no broadcast copy of w0). Returns [*,H,N,o] (a view).
    """
    lead = x.shape[:-3]
    if any(n != 1 for n in w0.shape[:-3]) or not lead:
        return torch.matmul(x, w0)
    heads, n, i = x.shape[-3:]
    folded = x.movedim(-3, 0).reshape(heads, -1, i)  # [H, R*N, i]
    out = torch.bmm(folded, w0.reshape(heads, i, w0.shape[-1]))  # [H, R*N, o]
    return out.view(heads, *lead, n, w0.shape[-1]).movedim(0, -3)  # [*,H,N,o]


_DISP_CHUNK_BYTES = 2 * 2**20  # keep each W - W0 temporary within a core's L2


def _sq_dist(w: torch.Tensor, w0: torch.Tensor) -> torch.Tensor:
    """||w - w0||^2 over the last two dims, exactly: [*,H,i,o] -> [*,H].

    The difference is formed in blocks of rows of * (``_DISP_CHUNK_BYTES``), so the temporary
    stays cache-resident and is never a fresh state-sized allocation.
    """
    lead = w.shape[:-3]
    rows = math.prod(lead)
    row_bytes = w.nbytes // max(rows, 1)
    chunk = max(1, _DISP_CHUNK_BYTES // max(row_bytes, 1))
    if rows <= chunk:
        return _sq_hw(w - w0)
    flat = w.reshape(rows, *w.shape[-3:])  # [R,H,i,o]
    shared = all(n == 1 for n in w0.shape[:-3])
    w0f = w0.reshape(1, *w0.shape[-3:]) if shared else w0.expand_as(w).reshape(rows, *w.shape[-3:])
    parts = [
        _sq_hw(flat[r : r + chunk] - (w0f if shared else w0f[r : r + chunk])) for r in range(0, rows, chunk)
    ]
    return torch.cat(parts).reshape(*lead, w.shape[-3])


def sq_norm(state: FastState) -> torch.Tensor:
    """||X||^2 per head over all four fields. Returns [*,H]."""
    return _sq_hw(state.w1) + _sq_hw(state.w2) + state.b1.square().sum(-1) + state.b2.square().sum(-1)


def apply_update(
    state: FastState, k: torch.Tensor, bw: Backward, step: torch.Tensor, out: FastState | None = None
) -> FastState:
    """W - step * g with g in factored form: w1 - (step K)^T dz, w2 - a^T (step dy).

    Args: step [*,H]; rows with step 0 and finite k, dz, dy come back bit-exactly unchanged.
        out: optional preallocated state (may be ``state`` itself) written in place; not
        differentiable. Without it the result is a new, differentiable state.
    Cost: 2 H N d h multiply-adds per episode plus one read-modify-write pass over the state.
    """
    s = step[..., None, None]  # [*,H,1,1]
    skt = (k * s).transpose(-1, -2)  # [*,H,d,N]
    sdy = bw.dy * s  # [*,H,N,d]
    at = bw.a.transpose(-1, -2)  # [*,H,h,N]
    sgb1 = step[..., None] * bw.gb1  # [*,H,h]
    sgb2 = step[..., None] * bw.gb2  # [*,H,d]
    if out is None:
        return FastState(
            w1=state.w1 - torch.matmul(skt, bw.dz),  # [*,H,d,h]
            b1=state.b1 - sgb1,
            w2=state.w2 - torch.matmul(at, sdy),  # [*,H,h,d]
            b2=state.b2 - sgb2,
        )
    for dst, src in zip(out, state):
        if dst.data_ptr() != src.data_ptr():
            dst.copy_(src)
    _sub_matmul_(out.w1, skt, bw.dz)
    _sub_matmul_(out.w2, at, sdy)
    out.b1.sub_(sgb1)
    out.b2.sub_(sgb2)
    return out


def _sub_matmul_(dst: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> None:
    """dst -= left @ right in place, batched over all leading dims (no result temporary)."""
    rows, cols = dst.shape[-2:]
    inner = left.shape[-1]
    lead = dst.shape[:-2]
    if dst.is_contiguous():
        flat = dst.view(-1, rows, cols)
        lhs = left.expand(*lead, rows, inner).reshape(-1, rows, inner)
        rhs = right.expand(*lead, inner, cols).reshape(-1, inner, cols)
        flat.baddbmm_(lhs, rhs, alpha=-1.0)
    else:
        dst.sub_(torch.matmul(left, right))


# ---------------------------------------------------------------------------------------------
# Write


def write(
    state: FastState,
    init: FastState,
    k: torch.Tensor,
    v: torch.Tensor,
    rho: torch.Tensor,
    *,
    adaptive: bool = True,
    mask: torch.Tensor | None = None,
    out: FastState | None = None,
) -> tuple[FastState, WriteStats]:
    """One adaptive self-supervised write (Appendix A), batched over episodes and heads.

    Args:
        state: W_t, fields [*,H,...] (leading dims: episodes, or layers x episodes).
        init: W0, broadcastable to ``state`` (e.g. [1,H,...]).
        k, v: bindings [*,H,N,d].
        rho: the step-multiplier parameter (scalar, or broadcastable to [*,H]);
            eta = 0.5 softplus(rho) ell.
        adaptive: False is the paper's beta = 1 control (same eta).
        mask: optional bool, shape of the leading dims (e.g. [B]); False rows come back
            bit-exactly unchanged and their ``stats.step`` is 0.
        out: optional preallocated state (may be ``state``) to write in place: the serving
            path, no allocation of state-sized results, not differentiable.
    Returns:
        (W_{t+1}, WriteStats). W_{t+1} = W_t - mask * beta * eta * g.
    Precision: follows the inputs (FP32 in serving; FP64 in tests).
    Cost per episode: about 8 H N d h multiply-adds, a read of W0, and one pass over the
    state for the update; no state-sized gradient is formed.
    """
    lead = state.w1.shape[:-3]
    keep = None if mask is None else _check_mask(mask, lead, k.device)
    if keep is not None:
        # Masked rows contribute exact zeros whatever their bindings hold.
        k = torch.where(keep[..., None, None, None], k, torch.zeros((), dtype=k.dtype, device=k.device))
        v = torch.where(keep[..., None, None, None], v, torch.zeros((), dtype=v.dtype, device=v.device))
    loss, bw = loss_backward(state, k, v)
    with torch.no_grad():
        bw_c = Backward(*(t.detach() for t in bw))
        st_c = state.map(torch.Tensor.detach)
        k_c, v_c, loss_c = k.detach(), v.detach(), loss.detach()
        gram_k, gram_a = _gram(k_c), _gram(bw_c.a)  # [*,H,N,N] x2
        grad_sq = grad_sq_norm(gram_k, gram_a, bw_c)
        dy_t, dz_t = jvp_params(st_c, gram_k, gram_a, bw_c)
        curvature = _sq_hw(dy_t) * (2.0 * _loss_scale(k))
        q, b, ell = curvature_step(
            loss_c, grad_sq, curvature, lambda qq: probe_loss(st_c, v_c, bw_c, dz_t, qq)
        )
        residual = residual_ratio(loss_c / _loss_scale(k), v_c)
        if adaptive:
            dot, disp_sq = displacement_terms(st_c, init.map(torch.Tensor.detach), k_c, v_c, bw_c)
            align, novelty, beta = adaptive_scale(grad_sq, dot, disp_sq, residual)
        else:
            align, novelty, beta = torch.zeros_like(loss_c), torch.ones_like(loss_c), torch.ones_like(loss_c)
        coef = beta * ell  # [*,H], the detached part of the step
        if keep is not None:
            coef = torch.where(keep[..., None], coef, torch.zeros_like(coef))
    multiplier = 0.5 * F.softplus(rho)
    step = coef * multiplier  # [*,H]; its gradient goes to rho only
    if out is not None:
        with torch.no_grad():
            new_state = apply_update(st_c, k_c, bw_c, step.detach(), out=out)
    else:
        new_state = apply_update(state, k, bw, step)
        if keep is not None:
            new_state = FastState(*(torch.where(_bcast(keep, n), n, o) for n, o in zip(new_state, state)))
    stats = WriteStats(
        loss=loss_c,
        grad_sq=grad_sq,
        curvature=curvature,
        q=q,
        b=b,
        ell=ell,
        eta=multiplier.detach() * ell,
        align=align,
        residual=residual,
        novelty=novelty,
        beta=beta,
        step=step.detach(),
    )
    return new_state, stats


def _check_mask(mask: torch.Tensor, lead: torch.Size, device: torch.device) -> torch.Tensor:
    """Validate a write mask against the state's leading dims; returns it as bool on ``device``."""
    if mask.dtype != torch.bool or mask.shape != lead:
        raise ValueError(
            f"mask: expected a bool tensor of shape {tuple(lead)}, got {mask.dtype} {tuple(mask.shape)}"
        )
    return mask.to(device)


def _bcast(keep: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Leading-dims bool mask -> broadcastable against a state field ``like``."""
    return keep.reshape(*keep.shape, *([1] * (like.dim() - keep.dim())))
