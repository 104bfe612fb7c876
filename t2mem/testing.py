"""Helpers for tests and demos: random observations and a policy with no inert parameters.

At initialization several parameters are zero on purpose (adaLN-Zero modulations, adapter
up-projections, Gemma norm scales) and the fusion gate is small (tanh(alpha) = 0.01). Then
whole paths contribute nothing (e.g. the action expert's residual branches are gated by 0),
and a test through them could pass vacuously. ``perturb`` gives every parameter a random,
non-degenerate value so that each path carries signal.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from t2mem import flow
from t2mem.config import PolicyConfig
from t2mem.memory import FastState
from t2mem.observation import Observation
from t2mem.policy import T2MemPolicy


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` intra-op threads, then restore the previous setting.

    The tiny model's matrices gain nothing from a second thread, and on a shared machine a
    second OpenMP thread that is descheduled stalls every op at its barrier (measured here:
    the suite 7x slower with 2 threads than with 1 under load), so the tests use one.
    """
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def random_observation(
    cfg: PolicyConfig, rng: np.random.Generator, prompt: str | None = None
) -> dict[str, Any]:
    """One observation dict as the client produces it (random images and state)."""
    s = cfg.vision.image_size
    return {
        "images": {c: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for c in cfg.cameras},
        "state": rng.normal(size=cfg.proprio_dim).astype(np.float32),
        "prompt": prompt if prompt is not None else f"pick the cube {int(rng.integers(0, 100))}",
    }


def perturb(policy: T2MemPolicy, seed: int = 0, scale: float = 0.2) -> T2MemPolicy:
    """Add N(0, scale^2 / fan_in)-sized noise to the zero-initialized parameters and open the
    fusion gates (tanh(alpha) ~ 0.5), in place. Returns the policy."""
    g = torch.Generator(device=policy.device).manual_seed(seed)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            if "modulation" in name or ".up." in name or leaf == "scale":
                fan_in = p.shape[-1] if p.dim() > 1 else 1
                p.add_(
                    torch.randn(p.shape, generator=g, device=p.device, dtype=p.dtype) * scale / fan_in**0.5
                )
            elif leaf == "alpha":
                p.fill_(0.55)
    return policy


def tiny_policy(seed: int = 0, **overrides: Any) -> T2MemPolicy:
    """The tiny config, initialized and perturbed, in eval mode."""
    from t2mem.config import get_config

    return perturb(T2MemPolicy(get_config("tiny", **overrides), seed=seed), seed).eval()


@torch.no_grad()
def sample_uncached(
    policy: T2MemPolicy, obs: Observation, states: Sequence[FastState], noise: torch.Tensor
) -> torch.Tensor:
    """Reference Euler sampling that reruns ``policy.joint_forward`` (prefix, interface, reads)
    at every step, for holding the cached path (``act``) to. noise [B,H,A] -> actions [B,H,A]."""
    return flow.euler_sample(
        lambda x, tau: policy.joint_forward(obs, states, x, tau).velocity, noise, policy.cfg.num_steps
    )
