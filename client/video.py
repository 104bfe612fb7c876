"""An episode as an animated GIF: every camera of each observation side by side.

Demonstration-prefix frames get a blue border (as in the paper's figures), executed steps none.
Small images are enlarged by an integer factor (nearest neighbour) to at least ``min_px`` tall.
Needs Pillow (the ``sim`` extra), imported on first use.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

DEMO_BORDER_RGB = (40, 90, 230)
BORDER_PX = 3


def tile(obs: Mapping[str, Any], demo: bool = False, scale: int = 1) -> np.ndarray:
    """The cameras of ``obs`` left to right ("front" first, then by name): uint8 [sH, sW*n, 3]."""
    images = obs["images"]
    if not images:
        raise ValueError("obs.images: expected at least one camera image (render=True), got none")
    names = sorted(images, key=lambda n: (n != "front", n))
    frame = np.concatenate([np.asarray(images[n], dtype=np.uint8) for n in names], axis=1)
    if scale > 1:
        frame = frame.repeat(scale, axis=0).repeat(scale, axis=1)
    if demo:
        frame = frame.copy()
        b = BORDER_PX * scale
        frame[:b], frame[-b:], frame[:, :b], frame[:, -b:] = (DEMO_BORDER_RGB,) * 4
    return frame


def write_gif(
    path: str | Path,
    frames: Sequence[Mapping[str, Any]],
    fps: float = 20.0,
    demo_frames: int = 0,
    min_px: int = 128,
) -> Path:
    """Write ``frames`` (observations; the first ``demo_frames`` are the prefix) to ``path``."""
    from PIL import Image

    if not frames:
        raise ValueError("frames: expected at least one observation, got none")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scale = max(1, -(-min_px // tile(frames[0]).shape[0]))  # ceil(min_px / H)
    images = [Image.fromarray(tile(obs, demo=i < demo_frames, scale=scale)) for i, obs in enumerate(frames)]
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0, optimize=False
    )
    return path
