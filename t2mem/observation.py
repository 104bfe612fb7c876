"""Observations: the client's dicts -> batched model tensors.

Input per episode (what the client and the MuJoCo tasks produce)::

    {"images": {camera_name: uint8 [H,W,3]}, "state": float32 [proprio_dim], "prompt": str}

Cameras are those of the config; a camera absent from ``images`` is masked out of the prefix
(its tokens are padding). Images of another size are resized to ``image_size`` with their aspect
ratio kept and black padding (bilinear, antialiased). The state is normalized with the policy's
norm stats and zero-padded to ``state_pad_dim``; the prompt is tokenized and padded to
``max_prompt_tokens``, so every batch of a config has the same shapes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from t2mem.config import PolicyConfig
from t2mem.normalize import NormStats
from t2mem.tokenizer import Tokenizer, encode_batch


class ObservationError(ValueError):
    """An observation that does not match the config (names the field and what was expected)."""


@dataclass
class Observation:
    """A batch of B observations as model inputs."""

    images: torch.Tensor  # [B,C,S,S,3] uint8
    image_mask: torch.Tensor  # [B,C] bool
    tokens: torch.Tensor  # [B,T] int64
    token_mask: torch.Tensor  # [B,T] bool
    state: torch.Tensor  # [B,state_pad_dim] float32, normalized

    @property
    def batch(self) -> int:
        return self.tokens.shape[0]

    def to(self, device: torch.device | str) -> Observation:
        return Observation(*(t.to(device) for t in self._fields()))

    def rows(self, index: slice | torch.Tensor | Sequence[int]) -> Observation:
        """A sub-batch (``obs.rows([0, 2])``, ``obs.rows(slice(1, 2))``)."""
        if not isinstance(index, slice):
            index = torch.as_tensor(index, dtype=torch.int64, device=self.tokens.device)
        return Observation(*(t[index] for t in self._fields()))

    @staticmethod
    def cat(items: Sequence[Observation]) -> Observation:
        return Observation(*(torch.cat(ts, 0) for ts in zip(*(o._fields() for o in items))))

    def _fields(self) -> tuple[torch.Tensor, ...]:
        return (self.images, self.image_mask, self.tokens, self.token_mask, self.state)


def resize_with_pad(image: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 [H,W,3] -> uint8 [size,size,3]: keep the aspect ratio, pad with black, centered."""
    h, w = image.shape[:2]
    if (h, w) == (size, size):
        return image
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    x = image.permute(2, 0, 1).unsqueeze(0).float()  # [1,3,H,W]
    x = F.interpolate(x, size=(nh, nw), mode="bilinear", antialias=True, align_corners=False)
    out = torch.zeros(3, size, size)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[:, top : top + nh, left : left + nw] = x[0]
    return out.round_().clamp_(0, 255).to(torch.uint8).permute(1, 2, 0)


def _image(value: Any, where: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(value)) if not isinstance(value, torch.Tensor) else value
    if t.dtype != torch.uint8 or t.dim() != 3 or t.shape[-1] != 3:
        raise ObservationError(f"{where}: expected uint8 [H,W,3], got {t.dtype} {list(t.shape)}")
    return t


def prepare(
    observations: Sequence[Mapping[str, Any]] | Mapping[str, Any],
    cfg: PolicyConfig,
    tokenizer: Tokenizer,
    norm: NormStats,
    device: torch.device | str | None = None,
) -> Observation:
    """Stack, validate, resize, tokenize and normalize B observation dicts (or one dict)."""
    if isinstance(observations, Mapping):
        observations = [observations]
    if len(observations) == 0:
        raise ObservationError("observations: expected at least one")
    size, cams = cfg.vision.image_size, cfg.cameras
    b = len(observations)
    images = torch.zeros(b, len(cams), size, size, 3, dtype=torch.uint8)
    image_mask = torch.zeros(b, len(cams), dtype=torch.bool)
    states = torch.zeros(b, cfg.proprio_dim, dtype=torch.float32)
    prompts = []
    for i, obs in enumerate(observations):
        imgs = obs.get("images")
        if not isinstance(imgs, Mapping):
            raise ObservationError(f"observations[{i}].images: expected a mapping camera -> uint8 [H,W,3]")
        unknown = sorted(set(imgs) - set(cams))
        if unknown:
            raise ObservationError(
                f"observations[{i}].images: unknown camera(s) {unknown}; expected {list(cams)}"
            )
        for c, name in enumerate(cams):
            if name in imgs:
                images[i, c] = resize_with_pad(_image(imgs[name], f"observations[{i}].images.{name}"), size)
                image_mask[i, c] = True
        state = torch.as_tensor(np.asarray(obs.get("state"), dtype=np.float32))
        if state.shape != (cfg.proprio_dim,):
            raise ObservationError(
                f"observations[{i}].state: expected float [{cfg.proprio_dim}], got shape {list(state.shape)}"
            )
        states[i] = state
        prompt = obs.get("prompt", "")
        if not isinstance(prompt, str):
            raise ObservationError(f"observations[{i}].prompt: expected str, got {type(prompt).__name__}")
        prompts.append(prompt)
    tokens, token_mask = encode_batch(tokenizer, prompts, cfg.max_prompt_tokens)
    padded = torch.zeros(b, cfg.state_pad_dim, dtype=torch.float32)
    padded[:, : cfg.proprio_dim] = norm.normalize_state(states)
    out = Observation(images, image_mask, tokens, token_mask, padded)
    return out.to(device) if device is not None else out
