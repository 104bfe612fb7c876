"""Flow matching on action chunks (pi0 conventions).

    x_tau = tau * eps + (1 - tau) * A          tau = 1 is noise, tau = 0 is data
    target u = eps - A                        (= d x_tau / d tau)
    training tau ~ Beta(1.5, 1) * 0.999 + 0.001
    inference: Euler from tau = 1 to 0 in ``steps`` equal steps, x <- x - v / steps

Actions are [B,H,A] with A the padded action dim; the loss mask selects valid future steps and
supervised channels, and each chunk's loss is normalized by its number of valid elements.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


def _upcast(x: torch.Tensor) -> torch.Tensor:
    return x.to(torch.promote_types(x.dtype, torch.float32))


def sample_time(
    batch: int,
    alpha: float = 1.5,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """tau [B] FP32 ~ Beta(alpha, 1) * 0.999 + 0.001.

    Beta(alpha, 1) has CDF x^alpha, so it is sampled exactly by inverse CDF, u^(1/alpha)
    (generator-friendly, unlike torch.distributions.Beta).
    """
    u = torch.rand(batch, generator=generator, device=device)
    return u.pow(1.0 / alpha) * 0.999 + 0.001


def noisy_actions(actions: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """x_tau = tau eps + (1 - tau) A. actions, noise [B,H,A]; tau [B]."""
    t = tau.to(actions.dtype)[:, None, None]  # [B,1,1]
    return t * noise + (1.0 - t) * actions


def velocity_target(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """u = eps - A, [B,H,A]."""
    return noise - actions


def masked_chunk_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-chunk mean of (pred - target)^2 over valid elements.

    Args: pred, target [B,H,A]; mask [B,H,A] bool/float (1 = supervised).
    Returns [B] FP32 (FP64 for FP64 inputs); a chunk without valid elements gives 0
    (its count is clamped to 1).
    """
    m = mask.to(torch.promote_types(pred.dtype, torch.float32))
    err = (_upcast(pred) - _upcast(target)).pow(2) * m  # [B,H,A]
    return err.sum(dim=(1, 2)) / m.sum(dim=(1, 2)).clamp_min(1.0)


def time_embedding(
    tau: torch.Tensor,
    width: int,
    min_period: float,
    max_period: float,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Sine-cosine embedding of flow time: tau [B] -> [B,width] FP32.

    Periods are geometric from min_period to max_period over width/2 frequencies;
    output = [sin(2 pi tau / p), cos(2 pi tau / p)]. The periods and angles are computed in
    ``dtype`` (float64 as openpi does: at min_period 4e-3 the fastest angle is 1571 tau, where
    float32 rounding of the angle reaches 1e-4) and the result is cast to FP32.
    """
    if width % 2:
        raise ValueError(f"time embedding width must be even, got {width}")
    frac = torch.linspace(0.0, 1.0, width // 2, device=tau.device, dtype=dtype)
    period = min_period * (max_period / min_period) ** frac  # [width/2]
    ang = tau.to(dtype)[:, None] * (2.0 * math.pi / period)  # [B,width/2]
    return torch.cat([ang.sin(), ang.cos()], dim=-1).to(torch.float32)


EULER_TAUS = ("exact", "float32_sum")


def euler_taus(steps: int, mode: str = "exact") -> list[float]:
    """The flow times of the ``steps`` Euler steps, from tau = 1 down.

    "exact": tau_k = 1 - k / steps, computed from k (no accumulated rounding). "float32_sum":
    tau_0 = 1, tau_(k+1) = tau_k + float32(-1 / steps) summed in float32, as openpi's sampler
    does (0.70000005 where exact is 0.7; the flow-time embedding's fastest frequency turns that
    into a 1e-4 rad change of its angle).
    """
    if mode == "exact":
        return [1.0 - k / steps for k in range(steps)]
    if mode != "float32_sum":
        raise ValueError(f"euler tau: expected one of {list(EULER_TAUS)}, got {mode!r}")
    dt = torch.tensor(-1.0 / steps, dtype=torch.float32)
    tau = torch.tensor(1.0, dtype=torch.float32)
    out = []
    for _ in range(steps):
        out.append(float(tau))
        tau = tau + dt
    return out


def euler_sample(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    noise: torch.Tensor,
    steps: int,
    taus: str = "exact",
) -> torch.Tensor:
    """Integrate dx/dtau = v(x, tau) from tau = 1 (x = noise) to tau = 0 with ``steps`` Euler steps.

    ``velocity(x [B,H,A], tau [B]) -> [B,H,A]``. Returns x at tau = 0 (the actions), [B,H,A].
    The step is x <- x - v / steps; the flow times are ``euler_taus(steps, taus)``.
    """
    x = noise
    b = noise.shape[0]
    dt = -1.0 / steps
    for t in euler_taus(steps, taus):
        tau = torch.full((b,), t, device=noise.device, dtype=torch.float32)
        x = x + dt * velocity(x, tau)
    return x
