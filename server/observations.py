"""The model's rules for an observation, applied once, when a request is parsed.

The protocol's field rules (``t2mem_protos.calls.parse_request``) hand every observation field to
``ObservationRules.check``: the wire checks (cameras, shapes, dtypes, a finite state:
``t2mem_protos.wire.check_observation``) against the served model's cameras and proprio size,
then the prompt, tokenized once (as the model's config formats it: with the discretized state
where the config puts it in the prompt) and held to the model's token budget. The result,
``CheckedObservation``, carries the token ids the policy then uses as they are.

``resize`` brings a checked observation's shown cameras to the model's input size (resize with
padding, as the model's input preparation does): the call runner does it on a decode thread for
large requests (DROID's 1280x720 cameras cost tens of ms each), so it neither blocks the event
loop nor waits in line on the engine's thread; the engine then copies pixels already at its size.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from t2mem import observation as model_inputs
from t2mem_protos import wire
from t2mem_protos.errors import invalid


@dataclass(frozen=True)
class CheckedObservation:
    """An observation that passed the request validation, with its prompt's token ids."""

    images: dict[str, np.ndarray]  # camera -> uint8 [H,W,3]
    state: np.ndarray  # float32 [proprio_dim], finite
    prompt: str
    token_ids: list[int]
    image_mask: dict[str, bool] | None = None  # camera -> shown (False: a padding camera)

    def __getitem__(self, key: str) -> Any:  # the observation-dict view the policy reads
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key, default)


@dataclass(frozen=True)
class ObservationRules:
    """The served model's observation: its cameras and proprio size, its prompt's tokens (the
    policy's ``prompt_tokens`` of a checked observation) and their budget."""

    spec: wire.ObservationSpec
    prompt_tokens: Callable[[Mapping[str, Any]], list[int]]
    max_prompt_tokens: int
    image_size: int | None = None  # the model's square input (None: ``resize`` leaves images as sent)

    @classmethod
    def for_policy(cls, policy: Any) -> ObservationRules:
        """The rules of a ``T2MemPolicy`` (its config's cameras, proprio_dim, max_prompt_tokens,
        image size)."""
        cfg = policy.cfg
        spec = wire.ObservationSpec(tuple(cfg.cameras), cfg.proprio_dim)
        return cls(spec, policy.prompt_tokens, cfg.max_prompt_tokens, cfg.vision.image_size)

    def resize(self, obs: CheckedObservation) -> CheckedObservation:
        """``obs`` with each shown camera at ``image_size`` (uint8 [S,S,3], aspect kept, black
        padding: ``t2mem.observation.resize_with_pad``, the engine's own resize, so the model sees
        the same pixels). Masked cameras and images already at the size are kept as they are.
        Cost: O(H*W) per resized camera (float32 interpolation); nothing else is copied."""
        size = self.image_size
        shown = obs.image_mask or {}
        todo = [c for c, img in obs.images.items() if img.shape[:2] != (size, size) and shown.get(c, True)]
        if size is None or not todo:
            return obs
        images = dict(obs.images)
        for camera in todo:
            pixels = torch.from_numpy(np.array(obs.images[camera]))  # a writable copy of the frame's bytes
            images[camera] = model_inputs.resize_with_pad(pixels, size).numpy()
        return dataclasses.replace(obs, images=images)

    def check_resized(self, observation: object, field: str = "observation") -> CheckedObservation:
        """``check`` then ``resize``: a large request's validation on a decode thread."""
        return self.resize(self.check(observation, field))

    def check(self, observation: object, field: str = "observation") -> CheckedObservation:
        """Validate one observation and tokenize its prompt (at most ``max_prompt_tokens`` tokens),
        or ``invalid_argument`` naming the field. Cost: each image's dtype and shape (not its
        pixels), one ``isfinite`` over the state, one tokenization."""
        obs = wire.check_observation(observation, self.spec, field)
        token_ids = self.prompt_tokens(obs)
        if len(token_ids) > self.max_prompt_tokens:
            got = f"{len(token_ids)} tokens"
            raise invalid(f"{field}.prompt", f"at most {self.max_prompt_tokens} tokens", got)
        return CheckedObservation(
            obs["images"], obs["state"], obs["prompt"], token_ids, obs.get("image_mask")
        )
