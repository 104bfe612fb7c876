"""Observation presets of the openpi front-end: an openpi robot loop's request dict as t2mem's
observation ``{"images": {camera: uint8 [H,W,3]}, "state": float32 [proprio_dim], "prompt": str}``.

    libero   observation/image, observation/wrist_image, observation/state, prompt
    droid    observation/exterior_image_1_left, observation/wrist_image_left,
             observation/joint_position + observation/gripper_position (concatenated), prompt
    aloha    images.{cam_high, cam_left_wrist, cam_right_wrist, cam_low} (a nested map), state, prompt
    native   t2mem's own observation dict (images, state, prompt)

The checkpoint's cameras take the preset's camera slots in order. The slots follow openpi's own
input transforms for pi0 / pi0.5 (base, left wrist, right wrist): LIBERO and DROID send two
images and their third slot is a black image of the first one's size (openpi pads the right
wrist with zeros); ALOHA's are cam_high, cam_left_wrist, cam_right_wrist, then cam_low. So a
three-camera pi0.5 checkpoint served with ``libero`` sees image, wrist image, black; the bundled
two-camera one sees image and wrist image; with ``aloha`` it reads cam_high and cam_left_wrist
(the other keys are accepted and unused). A checkpoint with more cameras than the preset has
slots is refused when the server starts. Images may be
channel-last or channel-first (``[3,H,W]``, as ALOHA sends them), uint8 or float in [0, 1]; any
size (the engine resizes with padding). The state may be any integer or floating dtype (openpi
clients send float64): it is cast to float32. A state of the wrong length is refused naming the
preset and the checkpoint's shapes. Everything else (dtypes, finiteness, the prompt's tokens) is
the call table's one validation of the mapped observation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from t2mem_protos.errors import invalid

Key = tuple[str, ...]  # a path into the request: ("observation/image",) or ("images", "cam_high")
PROMPT = "prompt"


def key_name(key: Key) -> str:
    return ".".join(key)


def _slot_name(key: Key | None) -> str:
    return "(black image)" if key is None else key_name(key)


@dataclass(frozen=True)
class Preset:
    """The request keys of one openpi robot stack: camera slots in order (``cameras``, then
    ``black_slots`` black images), state parts concatenated."""

    name: str
    cameras: tuple[Key, ...]
    state: tuple[Key, ...]
    black_slots: int = 0

    @property
    def slots(self) -> tuple[Key | None, ...]:
        """Camera slots: a request key, or None for a black image."""
        return (*self.cameras, *([None] * self.black_slots))


PRESETS: dict[str, Preset] = {
    "libero": Preset(
        "libero",
        (("observation/image",), ("observation/wrist_image",)),
        (("observation/state",),),
        black_slots=1,
    ),
    "droid": Preset(
        "droid",
        (("observation/exterior_image_1_left",), ("observation/wrist_image_left",)),
        (("observation/joint_position",), ("observation/gripper_position",)),
        black_slots=1,
    ),
    "aloha": Preset(
        "aloha",
        tuple(("images", c) for c in ("cam_high", "cam_left_wrist", "cam_right_wrist", "cam_low")),
        (("state",),),
    ),
}
PRESET_NAMES: tuple[str, ...] = (*PRESETS, "native")


class PresetError(ValueError):
    """A preset that cannot serve the checkpoint (raised at start-up)."""


@dataclass(frozen=True)
class CheckpointShapes:
    """What the mapping needs to know of the served model (from its Metadata)."""

    model_name: str
    cameras: tuple[str, ...]
    image_size: int
    proprio_dim: int

    def describe(self) -> str:
        cams = ", ".join(self.cameras)
        return (
            f"checkpoint {self.model_name!r}: {len(self.cameras)} cameras [{cams}] at "
            f"{self.image_size}x{self.image_size}, state [{self.proprio_dim}]"
        )


def _image(value: object, where: str) -> Any:
    """``value`` as channel-last; float images in [0, 1] as uint8 (other dtypes left to the table's
    check). ``[3,H,W]`` -> ``[H,W,3]`` is a view; the float conversion costs one pass."""
    if not isinstance(value, np.ndarray):
        raise invalid(where, "an image array [H,W,3] or [3,H,W]", type(value).__name__)
    img = value
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[2] != 3:
        img = img.transpose(1, 2, 0)  # [3,H,W] -> [H,W,3]
    if img.dtype.kind == "f":
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(img)


def _state_part(value: object, where: str) -> np.ndarray:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (np.ndarray, np.number, int, float)):
        raise invalid(where, "a numeric array (any integer or floating dtype)", type(value).__name__)
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise invalid(where, "a numeric array (any integer or floating dtype)", f"dtype {arr.dtype}")
    return arr.reshape(-1)


class ObservationMap:
    """One preset bound to one checkpoint: ``observation(request)`` maps a request dict."""

    def __init__(self, preset_name: str, shapes: CheckpointShapes) -> None:
        if preset_name not in PRESET_NAMES:
            raise PresetError(f"--openpi-preset: expected one of {list(PRESET_NAMES)}, got {preset_name!r}")
        self.name = preset_name
        self.shapes = shapes
        self.preset = PRESETS.get(preset_name)
        if self.preset is not None and len(self.preset.slots) < len(shapes.cameras):
            keys = ", ".join(_slot_name(k) for k in self.preset.slots)
            raise PresetError(
                f"--openpi-preset {preset_name}: has {len(self.preset.slots)} camera slots ({keys}); "
                f"{shapes.describe()}: expected a preset with at least {len(shapes.cameras)} cameras"
            )

    @property
    def camera_keys(self) -> dict[str, str]:
        """Checkpoint camera -> the request key it is read from."""
        if self.preset is None:
            return {c: f"images.{c}" for c in self.shapes.cameras}
        return {c: _slot_name(k) for c, k in zip(self.shapes.cameras, self.preset.slots)}

    def describe(self) -> str:
        """``libero: observation/image -> front, ...; observation/state -> state`` (start-up line)."""
        if self.preset is None:
            return "native: t2mem's observation dict (images, state, prompt)"
        cams = ", ".join(f"{key} -> {cam}" for cam, key in self.camera_keys.items())
        state = " + ".join(key_name(k) for k in self.preset.state)
        unused = [key_name(k) for k in self.preset.slots[len(self.shapes.cameras) :] if k is not None]
        tail = f"; unused: {', '.join(unused)}" if unused else ""
        return f"{self.name}: {cams}; {state} -> state; prompt{tail}"

    def known_keys(self) -> frozenset[str]:
        """Top-level request keys of the preset's observation."""
        if self.preset is None:
            return frozenset({"images", "state", PROMPT})
        return frozenset({k[0] for k in (*self.preset.cameras, *self.preset.state)} | {PROMPT})

    def observation(self, request: Mapping[str, Any]) -> dict[str, Any]:
        """t2mem's observation from the request's observation keys (control keys already removed).

        ``invalid_argument`` for an unknown key, a missing camera or state part, a non-numeric
        state or one whose length is not the checkpoint's. Cost: views, except float images and the
        state's cast (O(size) each).
        """
        unknown = sorted(set(request) - self.known_keys())
        if unknown:
            raise invalid(
                str(unknown[0])[:60],
                f"a key of openpi preset {self.name} ({sorted(self.known_keys())}) or a control key",
                f"unknown key(s) {[str(k)[:40] for k in unknown[:5]]}",
            )
        if self.preset is None:
            return self._native(request)
        preset, shapes = self.preset, self.shapes
        images = {}
        slots = preset.slots[: len(shapes.cameras)]
        for camera, key in zip(shapes.cameras, slots):
            if key is not None:
                images[camera] = _image(self._lookup(request, key, "a camera image"), key_name(key))
        for key in preset.cameras[len(slots) :]:  # accepted and unused (an unknown key is refused)
            self._lookup(request, key, None)
        first = images[shapes.cameras[0]]
        for camera, key in zip(shapes.cameras, slots):
            if key is None:
                images[camera] = np.zeros_like(first)  # openpi's padding camera: black, the first's size
        images = {c: images[c] for c in shapes.cameras}  # the checkpoint's order
        parts = [_state_part(self._lookup(request, k, "a state array"), key_name(k)) for k in preset.state]
        state = np.concatenate(parts) if len(parts) > 1 else parts[0]
        if state.shape[0] != shapes.proprio_dim:
            names = " + ".join(key_name(k) for k in preset.state)
            raise invalid(
                names,
                f"{shapes.proprio_dim} values for openpi preset {self.name} ({shapes.describe()})",
                f"{state.shape[0]} values",
            )
        return {"images": images, "state": state.astype(np.float32), "prompt": request.get(PROMPT, "")}

    def _lookup(self, request: Mapping[str, Any], key: Key, what: str | None) -> Any:
        """The value at ``key``; a missing one is refused (``what`` given) or None."""
        value: Any = request
        for depth, part in enumerate(key):
            if not isinstance(value, Mapping):
                raise invalid(key_name(key[:depth]), "a map", type(value).__name__)
            if depth == len(key) - 1 and len(key) > 1:
                extra = sorted(set(value) - self._children(key[:depth]))
                if extra:
                    raise invalid(
                        key_name(key[:depth]),
                        f"only the keys {sorted(self._children(key[:depth]))} (openpi preset {self.name})",
                        f"unknown {[str(k)[:40] for k in extra[:5]]}",
                    )
            if part not in value:
                if what is None:
                    return None
                raise invalid(
                    key_name(key), f"{what} (openpi preset {self.name}; {self.shapes.describe()})", "nothing"
                )
            value = value[part]
        return value

    def _children(self, prefix: Key) -> set[str]:
        assert self.preset is not None
        n = len(prefix)
        keys = (*self.preset.cameras, *self.preset.state)
        return {k[n] for k in keys if len(k) > n and k[:n] == prefix}

    def _native(self, request: Mapping[str, Any]) -> dict[str, Any]:
        """t2mem's own dict; only a numeric state is cast to float32 (the table checks the rest)."""
        out = dict(request)
        state = out.get("state")
        if isinstance(state, np.ndarray) and state.dtype.kind in "iuf" and state.dtype != np.float32:
            out["state"] = state.astype(np.float32)
        return out


def shapes_from_metadata(fields: Mapping[str, Any]) -> CheckpointShapes:
    """``CheckpointShapes`` of the Metadata reply's fields (``CallTable.metadata_fields``)."""
    cameras = tuple(fields["cameras"])
    size = cameras[0].height if cameras else 0
    return CheckpointShapes(
        str(fields["model_name"]), tuple(c.name for c in cameras), int(size), int(fields["proprio_dim"])
    )
