"""Observations: the client's dicts -> batched model tensors.

Input per episode (what the client and the MuJoCo tasks produce)::

    {"images": {camera_name: uint8 [H,W,3]}, "state": float32 [proprio_dim], "prompt": str,
     "image_mask": {camera_name: bool}}                                  (image_mask optional)

Cameras are those of the config; a camera absent from ``images``, or whose ``image_mask`` is
False (openpi's padding camera: an image is sent and marked absent), is masked out of the prefix
(its tokens are padding and take no positions). Images of another size are resized to
``image_size`` with their aspect ratio kept and black padding (bilinear, antialiased). The state
is normalized with the policy's norm stats and zero-padded to ``state_pad_dim``; the prompt is
tokenized (with the discretized normalized state when the config has ``state_in_prompt``,
``t2mem.tokenizer.prompt_tokens``) and padded to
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
from t2mem.tokenizer import Tokenizer, prompt_tokens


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
        elif index.indices(self.batch) == (0, self.batch, 1):
            return self  # every row: the batch itself (its tensors are not copied by a slice either)
        return Observation(*(t[index] for t in self._fields()))

    @staticmethod
    def cat(items: Sequence[Observation]) -> Observation:
        if len(items) == 1:
            return items[0]  # nothing to concatenate (a lone robot's batch)
        return Observation(*(torch.cat(ts, 0) for ts in zip(*(o._fields() for o in items))))

    def _fields(self) -> tuple[torch.Tensor, ...]:
        return (self.images, self.image_mask, self.tokens, self.token_mask, self.state)


def resize_with_pad(image: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 [H,W,3] -> uint8 [size,size,3]: keep the aspect ratio, pad with black, centered.

    The sizes are openpi's (``resize_with_pad``, after tf.image.resize_with_pad): ratio =
    max(H, W) / size, the image resized to int(H / ratio) x int(W / ratio), the padding split
    with its odd pixel at the bottom / right. The interpolation is bilinear with antialiasing
    (a triangle filter widened when downsampling, as jax.image.resize's "linear"), rounded to
    uint8; measured against openpi's on 20 x 28, 18 x 30 and 20 x 24 images, a pixel differs by
    at most 1 (``tests/server/test_openpi_presets.py``)."""
    h, w = image.shape[:2]
    if (h, w) == (size, size):
        return image
    ratio = max(w / size, h / size)
    nh, nw = max(1, int(h / ratio)), max(1, int(w / ratio))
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
    for i, obs in enumerate(observations):
        _check(obs, cfg, f"observations[{i}]")
    token_ids = [observation_tokens(obs, cfg, tokenizer, norm) for obs in observations]
    return _stack(
        observations, token_tensor(token_ids, cfg.max_prompt_tokens, tokenizer.pad_id), cfg, norm, device
    )


def prepare_checked(
    observations: Sequence[Mapping[str, Any]],
    token_ids: Sequence[Sequence[int]],
    pad_id: int,
    cfg: PolicyConfig,
    norm: NormStats,
    device: torch.device | str | None = None,
) -> Observation:
    """``prepare`` for observations a caller has already validated against ``cfg`` (the server's
    request validation: every camera, uint8 [H,W,3] images, a finite float32 state) and whose
    prompts it has already tokenized (``token_ids``, at most ``max_prompt_tokens`` each)."""
    return _stack(observations, token_tensor(token_ids, cfg.max_prompt_tokens, pad_id), cfg, norm, device)


def observation_tokens(
    obs: Mapping[str, Any], cfg: PolicyConfig, tokenizer: Tokenizer, norm: NormStats
) -> list[int]:
    """The prompt's token ids of one (valid) observation, as the config formats prompts."""
    state = norm.normalize_state_f64(obs["state"]) if cfg.state_in_prompt else None
    return prompt_tokens(tokenizer, obs.get("prompt", ""), state)


def token_tensor(
    token_ids: Sequence[Sequence[int]], length: int, pad_id: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Token ids [B,length] int64 (right padding with ``pad_id``) and their mask [B,length] bool."""
    ids = torch.full((len(token_ids), length), pad_id, dtype=torch.int64)
    mask = torch.zeros((len(token_ids), length), dtype=torch.bool)
    for i, t in enumerate(token_ids):
        t = list(t)[:length]
        ids[i, : len(t)] = torch.tensor(t, dtype=torch.int64)
        mask[i, : len(t)] = True
    return ids, mask


def _check(obs: Mapping[str, Any], cfg: PolicyConfig, where: str) -> None:
    imgs = obs.get("images")
    if not isinstance(imgs, Mapping):
        raise ObservationError(f"{where}.images: expected a mapping camera -> uint8 [H,W,3]")
    unknown = sorted(set(imgs) - set(cfg.cameras))
    if unknown:
        raise ObservationError(f"{where}.images: unknown camera(s) {unknown}; expected {list(cfg.cameras)}")
    for name in cfg.cameras:
        if name in imgs:
            _image(imgs[name], f"{where}.images.{name}")
    state = np.asarray(obs.get("state"), dtype=np.float32)
    if state.shape != (cfg.proprio_dim,):
        raise ObservationError(
            f"{where}.state: expected float [{cfg.proprio_dim}], got shape {list(state.shape)}"
        )
    prompt = obs.get("prompt", "")
    if not isinstance(prompt, str):
        raise ObservationError(f"{where}.prompt: expected str, got {type(prompt).__name__}")
    check_image_mask(obs.get("image_mask"), cfg.cameras, f"{where}.image_mask")


def check_image_mask(mask: Any, cameras: Sequence[str], where: str) -> None:
    """An observation's optional ``image_mask``: None, or a mapping of the config's cameras to
    booleans. Raises ``ObservationError`` naming the camera otherwise."""
    if mask is None:
        return
    if not isinstance(mask, Mapping):
        raise ObservationError(f"{where}: expected a mapping camera -> bool, got {type(mask).__name__}")
    unknown = sorted(str(k) for k in set(mask) - set(cameras))
    if unknown:
        raise ObservationError(f"{where}: unknown camera(s) {unknown}; expected {list(cameras)}")
    for name, value in mask.items():
        if not isinstance(value, (bool, np.bool_)):
            raise ObservationError(f"{where}.{name}: expected a bool, got {type(value).__name__}")


def _stack(
    observations: Sequence[Mapping[str, Any]],
    tokens: tuple[torch.Tensor, torch.Tensor],
    cfg: PolicyConfig,
    norm: NormStats,
    device: torch.device | str | None,
) -> Observation:
    """Batch tensors of valid observations: images resized into place, a missing camera masked."""
    size, cams = cfg.vision.image_size, cfg.cameras
    b = len(observations)
    images = torch.zeros(b, len(cams), size, size, 3, dtype=torch.uint8)
    pixels = images.numpy()  # [B,C,S,S,3] a view: received arrays are copied in by numpy
    image_mask = torch.zeros(b, len(cams), dtype=torch.bool)
    states = torch.zeros(b, cfg.proprio_dim, dtype=torch.float32)
    for i, obs in enumerate(observations):
        imgs = obs["images"]
        shown = obs.get("image_mask") or {}
        for c, name in enumerate(cams):
            if name not in imgs or not shown.get(name, True):
                continue  # masked: zero pixels, tokens padding
            img = imgs[name]
            img = img.numpy() if isinstance(img, torch.Tensor) else np.asarray(img)
            if img.shape[:2] == (size, size):
                pixels[i, c] = img
            else:
                images[i, c] = resize_with_pad(torch.from_numpy(np.array(img, dtype=np.uint8)), size)
            image_mask[i, c] = True
        states.numpy()[i] = np.asarray(obs["state"], dtype=np.float32)
    token_ids, token_mask = tokens
    padded = torch.zeros(b, cfg.state_pad_dim, dtype=torch.float32)
    padded[:, : cfg.proprio_dim] = norm.normalize_state(states)
    out = Observation(images, image_mask, token_ids, token_mask, padded)
    return out.to(device) if device is not None else out
