"""Observation presets of the openpi front-end: an openpi robot loop's request dict as t2mem's
observation ``{"images": {camera: uint8 [H,W,3]}, "state": float32 [proprio_dim], "prompt": str}``.

    libero   observation/image, observation/wrist_image, observation/state, prompt
    droid    observation/exterior_image_1_left, observation/wrist_image_left,
             observation/joint_position + observation/gripper_position (concatenated), prompt
    aloha    images.{cam_high, cam_left_wrist, cam_right_wrist, cam_low} (a nested map), state, prompt
    native   t2mem's own observation dict (images, state, prompt)

The checkpoint's cameras take the preset's camera slots in order. The slots and what fills them
are those of openpi's input transforms for pi0 / pi0.5 (``LiberoInputs``, ``DroidInputs``,
``AlohaInputs``: base, left wrist, right wrist):

* LIBERO and DROID send two images; their third slot is openpi's padding camera: a zero image
  of the first one's size sent with its image mask False (``image_mask``), so the model masks
  its tokens out of the prefix, as openpi's pi0 / pi0.5 do (not a black image taken as seen).
* ALOHA's slots are cam_high, cam_left_wrist, cam_right_wrist, then cam_low (openpi's pi0.5
  reads the first three; a fourth checkpoint camera reads cam_low). cam_high is required; a
  wrist camera left out of the request is a padding camera (zero image, mask False), as
  ``AlohaInputs`` does. ALOHA images are channel-first ``[3,H,W]`` (openpi always transposes
  them); others may be ``[H,W,3]`` or, when their first dim is 3, ``[3,H,W]``.
* Float images are taken as [0, 1] and become uint8 as openpi's ``(255 * x).astype(uint8)``
  (truncation), clipped to [0, 1] first. Any size: the engine resizes with padding to the
  model's image size, as openpi's ``ResizeImages`` does.
* The state: LIBERO's as sent; DROID's joint positions then the gripper position (a scalar
  gripper is one value); ALOHA's 14 values in openpi's "pi" space (``adapt_to_pi``: joints 1,
  2, 8, 9 flipped, the two grippers from Aloha's linear position to pi0's normalized angle),
  for a checkpoint whose state has 14 values (other sizes: the state as sent).
* The actions (``ObservationMap.actions``): LIBERO's first 7, DROID's first 8; ALOHA's first 14,
  back from pi space to Aloha's as ``AlohaOutputs`` with the absolute joint targets of
  openpi's ALOHA data config (``AbsoluteActions``: the joints are deltas added to the state's,
  the grippers absolute), for a 14-value state and action.

So a three-camera pi0.5 checkpoint served with ``libero`` sees image, wrist image and a masked
third camera; the bundled two-camera one sees image and wrist image; with ``aloha`` it reads
cam_high and cam_left_wrist (the other keys are accepted and unused). A checkpoint with more
cameras than the preset has slots is refused when the server starts. The state may be any
integer or floating dtype (openpi clients send float64): it is cast to float32 after the
preset's conversion (in float64). A state of the wrong length is refused naming the preset and
the checkpoint's shapes. Everything else (dtypes, finiteness, the prompt's tokens) is the call
table's one validation of the mapped observation.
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


PADDING = "(padding camera, masked)"


def _slot_name(key: Key | None) -> str:
    return PADDING if key is None else key_name(key)


@dataclass(frozen=True)
class Preset:
    """The request keys of one openpi robot stack: camera slots in order (``cameras``, then
    ``padding_slots`` padding cameras), state parts concatenated; ``optional_cameras`` may be
    left out of a request (then padding cameras too); ``channel_first`` images are always
    ``[3,H,W]``; ``action_dims`` is how many action values openpi's output transform returns."""

    name: str
    cameras: tuple[Key, ...]
    state: tuple[Key, ...]
    padding_slots: int = 0
    optional_cameras: frozenset[Key] = frozenset()
    channel_first: bool = False
    action_dims: int = 0

    @property
    def slots(self) -> tuple[Key | None, ...]:
        """Camera slots: a request key, or None for a padding camera."""
        return (*self.cameras, *([None] * self.padding_slots))


PRESETS: dict[str, Preset] = {
    "libero": Preset(
        "libero",
        (("observation/image",), ("observation/wrist_image",)),
        (("observation/state",),),
        padding_slots=1,
        action_dims=7,
    ),
    "droid": Preset(
        "droid",
        (("observation/exterior_image_1_left",), ("observation/wrist_image_left",)),
        (("observation/joint_position",), ("observation/gripper_position",)),
        padding_slots=1,
        action_dims=8,
    ),
    "aloha": Preset(
        "aloha",
        tuple(("images", c) for c in ("cam_high", "cam_left_wrist", "cam_right_wrist", "cam_low")),
        (("state",),),
        optional_cameras=frozenset(("images", c) for c in ("cam_left_wrist", "cam_right_wrist", "cam_low")),
        channel_first=True,
        action_dims=14,
    ),
}
ALOHA_DIMS = 14  # [left arm 6 joints, left gripper, right arm 6 joints, right gripper]
ALOHA_FLIP = np.array([1, -1, -1, 1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1], dtype=np.float64)
ALOHA_GRIPPERS = [6, 13]
ALOHA_DELTA_JOINTS = np.array([True] * 6 + [False] + [True] * 6 + [False])


def _rescale(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(x - lo) / (hi - lo): [lo, hi] -> [0, 1]."""
    return (x - lo) / (hi - lo)


def aloha_state_to_pi(state: np.ndarray) -> np.ndarray:
    """ALOHA's 14-value state in pi0's space (openpi's ``adapt_to_pi``), float64: joints 1, 2, 8,
    9 flipped; each gripper from Aloha's normalized linear opening (0.01844 .. 0.05800 m) through
    the Interbotix horn geometry (arm 0.036 m, horn 0.022 m) to an angle, normalized over pi0's
    range 0.5476 .. 1.6296 rad."""
    out = ALOHA_FLIP * np.asarray(state, dtype=np.float64)
    linear = out[ALOHA_GRIPPERS] * (0.05800 - 0.01844) + 0.01844
    arm, horn = 0.036, 0.022
    angle = np.arcsin(np.clip((horn**2 + linear**2 - arm**2) / (2 * horn * linear), -1.0, 1.0))
    out[ALOHA_GRIPPERS] = _rescale(angle, 0.5476, 1.6296)
    return out


def aloha_actions_from_pi(actions: np.ndarray, pi_state: np.ndarray) -> np.ndarray:
    """pi0-space actions [H,14] -> ALOHA's, float64: the joints are deltas added to the (pi-space)
    state's (openpi's ALOHA data config), then flipped back; each gripper shifted by 0.5476 rad
    and normalized over Aloha's joint range -0.6213 .. 1.4910."""
    out = np.array(actions, dtype=np.float64)
    out[:, ALOHA_DELTA_JOINTS] += pi_state[ALOHA_DELTA_JOINTS]
    out = ALOHA_FLIP * out
    out[:, ALOHA_GRIPPERS] = _rescale(out[:, ALOHA_GRIPPERS] + 0.5476, -0.6213, 1.4910)
    return out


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


def _image(value: object, where: str, channel_first: bool = False) -> Any:
    """``value`` as channel-last, as openpi's input transforms parse images: ``[3,H,W]`` ->
    ``[H,W,3]`` when the first dim is 3 (always, for ``channel_first``: ALOHA's); float images
    in [0, 1] as uint8 by truncation of 255 x (NaN and infinities refused; other dtypes left to
    the table's check). The transpose is a view; the float conversion costs two passes."""
    if not isinstance(value, np.ndarray):
        raise invalid(where, "an image array [H,W,3] or [3,H,W]", type(value).__name__)
    img = value
    if channel_first and (img.ndim != 3 or img.shape[0] != 3):
        raise invalid(where, "a channel-first image [3,H,W] (ALOHA's)", f"shape {list(img.shape)}")
    if img.ndim == 3 and img.shape[0] == 3:
        img = img.transpose(1, 2, 0)  # [3,H,W] -> [H,W,3]
    if img.dtype.kind == "f":
        finite = np.isfinite(img)
        if not finite.all():
            at = np.unravel_index(int(np.argmin(finite)), img.shape)
            raise invalid(
                where, "a float image of finite values (openpi's [0, 1])", f"{img[at]} at {list(at)}"
            )
        img = (255.0 * np.clip(img, 0.0, 1.0)).astype(np.uint8)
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
        images, padding = self._images(request)
        out = {"images": images, "state": self._state(request), "prompt": request.get(PROMPT, "")}
        if padding:
            out["image_mask"] = {c: c not in padding for c in self.shapes.cameras}
        return out

    def _images(self, request: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], list[str]]:
        """The checkpoint's cameras in its order, and those the preset pads: openpi's padding
        camera is a zero image of the first camera's size, masked out."""
        preset, shapes = self.preset, self.shapes
        images = {}
        slots = preset.slots[: len(shapes.cameras)]
        for camera, key in zip(shapes.cameras, slots):
            if key is None:
                continue
            what = None if key in preset.optional_cameras else "a camera image"
            value = self._lookup(request, key, what)
            if value is not None:
                images[camera] = _image(value, key_name(key), preset.channel_first)
        for key in preset.cameras[len(slots) :]:  # accepted and unused (an unknown key is refused)
            self._lookup(request, key, None)
        first = images[shapes.cameras[0]]
        padding = [c for c in shapes.cameras if c not in images]
        for camera in padding:
            images[camera] = np.zeros_like(first)
        return {c: images[c] for c in shapes.cameras}, padding

    def _state(self, request: Mapping[str, Any]) -> np.ndarray:
        """The state [proprio_dim] float32 from the preset's state parts (ALOHA's in pi space)."""
        preset, shapes = self.preset, self.shapes
        parts = [_state_part(self._lookup(request, k, "a state array"), key_name(k)) for k in preset.state]
        state = np.concatenate(parts) if len(parts) > 1 else parts[0]
        if state.shape[0] != shapes.proprio_dim:
            names = " + ".join(key_name(k) for k in preset.state)
            raise invalid(
                names,
                f"{shapes.proprio_dim} values for openpi preset {self.name} ({shapes.describe()})",
                f"{state.shape[0]} values",
            )
        if self.name == "aloha" and state.shape[0] == ALOHA_DIMS:
            state = aloha_state_to_pi(state)
        return state.astype(np.float32)

    def actions(self, actions: np.ndarray, observation: Mapping[str, Any]) -> np.ndarray:
        """The reply's actions [H,A] float32 as openpi's output transform returns them: the first
        ``action_dims`` values, and ALOHA's back in Aloha's space (``aloha_actions_from_pi``, with
        the mapped ``observation``'s pi-space state) when state and actions have 14 values."""
        if self.preset is None:
            return actions
        out = actions[..., : self.preset.action_dims]
        state = np.asarray(observation["state"], dtype=np.float64)
        if self.name == "aloha" and out.shape[-1] == ALOHA_DIMS and state.shape[0] == ALOHA_DIMS:
            out = aloha_actions_from_pi(out, state)
        return np.ascontiguousarray(out, dtype=np.float32)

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
