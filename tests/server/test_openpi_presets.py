"""The openpi observation presets (t2mem_server.openpi_presets): openpi's example requests (the keys of
its LIBERO, DROID and ALOHA clients) mapped to t2mem's observation, and the refusals; and the
mapping held to what openpi's own input and output transforms made of fixed requests
(``t2mem/testdata/preset_golden.safetensors``, made once by ``t2mem/testdata/make_preset_golden.py``
with openpi's ``LiberoInputs``, ``DroidInputs``, ``AlohaInputs``, ``ResizeImages`` and outputs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import t2mem
from t2mem.observation import resize_with_pad
from t2mem_protos.errors import InvalidArgument
from t2mem_server.openpi_presets import PADDING, CheckpointShapes, ObservationMap, PresetError

SHAPES = CheckpointShapes("tiny", ("front", "wrist"), 64, 5)
RNG = np.random.default_rng(0)


def _img(*shape: int) -> np.ndarray:
    return RNG.integers(0, 256, shape, dtype=np.uint8)


def test_libero_keys_map_to_the_checkpoint_cameras_in_order() -> None:
    image, wrist = _img(224, 224, 3), _img(224, 224, 3)
    state = RNG.random(5)  # float64, as LIBERO's loop sends it
    obs = ObservationMap("libero", SHAPES).observation(
        {
            "observation/image": image,
            "observation/wrist_image": wrist,
            "observation/state": state,
            "prompt": "p",
        }
    )
    assert set(obs) == {"images", "state", "prompt"}
    np.testing.assert_array_equal(obs["images"]["front"], image)
    np.testing.assert_array_equal(obs["images"]["wrist"], wrist)
    assert obs["state"].dtype == np.float32
    np.testing.assert_array_equal(obs["state"], state.astype(np.float32))
    assert obs["prompt"] == "p"


def test_droid_state_is_joints_then_gripper() -> None:
    shapes = CheckpointShapes("droid-model", ("front", "wrist"), 224, 8)
    joints, gripper = RNG.random(7), np.float64(0.25)  # a scalar gripper, as DROID's loop may send
    obs = ObservationMap("droid", shapes).observation(
        {
            "observation/exterior_image_1_left": _img(180, 320, 3),
            "observation/wrist_image_left": _img(180, 320, 3),
            "observation/joint_position": joints,
            "observation/gripper_position": gripper,
            "prompt": "pick",
        }
    )
    np.testing.assert_array_equal(obs["state"], np.r_[joints, 0.25].astype(np.float32))
    assert obs["images"]["front"].shape == (180, 320, 3)  # resized by the engine, not here


def test_aloha_channel_first_images_are_made_channel_last() -> None:
    shapes = CheckpointShapes("aloha-model", ("high", "left", "right", "low"), 224, 14)
    cams = {c: _img(3, 48, 64) for c in ("cam_high", "cam_left_wrist", "cam_right_wrist", "cam_low")}
    obs = ObservationMap("aloha", shapes).observation({"images": cams, "state": np.ones(14), "prompt": "x"})
    for ours, theirs in zip(("high", "left", "right", "low"), cams):
        np.testing.assert_array_equal(obs["images"][ours], cams[theirs].transpose(1, 2, 0))
        assert obs["images"][ours].flags.c_contiguous


def test_aloha_on_a_two_camera_checkpoint_reads_openpis_first_two_slots() -> None:
    mapping = ObservationMap("aloha", SHAPES)
    assert mapping.camera_keys == {"front": "images.cam_high", "wrist": "images.cam_left_wrist"}
    high, left = _img(3, 8, 8), _img(3, 8, 8)
    obs = mapping.observation(
        {"images": {"cam_high": high, "cam_left_wrist": left, "cam_low": _img(3, 8, 8)}, "state": np.zeros(5)}
    )
    np.testing.assert_array_equal(obs["images"]["wrist"], left.transpose(1, 2, 0))
    assert list(obs["images"]) == ["front", "wrist"] and obs["prompt"] == ""
    assert "unused: images.cam_right_wrist, images.cam_low" in mapping.describe()


def test_libero_on_a_three_camera_pi05_checkpoint_masks_the_padding_right_wrist() -> None:
    shapes = CheckpointShapes("reference", ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"), 224, 8)
    mapping = ObservationMap("libero", shapes)
    assert mapping.camera_keys["right_wrist_0_rgb"] == PADDING
    image = _img(96, 128, 3)
    obs = mapping.observation(
        {
            "observation/image": image,
            "observation/wrist_image": _img(96, 128, 3),
            "observation/state": np.ones(8),
        }
    )
    assert list(obs["images"]) == list(shapes.cameras)
    black = obs["images"]["right_wrist_0_rgb"]
    assert black.shape == image.shape and black.dtype == np.uint8 and not black.any()
    # openpi's image mask: the padding camera is sent but not seen
    assert obs["image_mask"] == {"base_0_rgb": True, "left_wrist_0_rgb": True, "right_wrist_0_rgb": False}


def test_float_images_in_unit_range_become_uint8() -> None:
    image = np.linspace(0, 1, 4 * 4 * 3, dtype=np.float32).reshape(4, 4, 3)
    obs = ObservationMap("libero", SHAPES).observation(
        {"observation/image": image, "observation/wrist_image": image, "observation/state": np.zeros(5)}
    )
    assert obs["images"]["front"].dtype == np.uint8
    np.testing.assert_array_equal(obs["images"]["front"], (image * 255).astype(np.uint8))  # openpi truncates


def test_a_state_of_the_wrong_length_names_the_preset_and_the_checkpoint() -> None:
    mapping = ObservationMap("libero", SHAPES)
    with pytest.raises(InvalidArgument) as info:
        mapping.observation(
            {"observation/image": _img(8, 8, 3), "observation/wrist_image": _img(8, 8, 3),
             "observation/state": np.zeros(8)}
        )  # fmt: skip
    assert info.value.message == (
        "observation/state: expected 5 values for openpi preset libero (checkpoint 'tiny': 2 cameras "
        "[front, wrist] at 64x64, state [5]), got 8 values"
    )


def test_a_missing_camera_names_the_key_and_the_checkpoint() -> None:
    with pytest.raises(InvalidArgument, match=r"^observation/wrist_image: expected a camera image \(openpi "
                       r"preset libero; checkpoint 'tiny': 2 cameras \[front, wrist\]"):  # fmt: skip
        ObservationMap("libero", SHAPES).observation(
            {"observation/image": _img(8, 8, 3), "observation/state": np.zeros(5)}
        )


def test_a_preset_with_fewer_cameras_than_the_checkpoint_is_refused_at_start() -> None:
    four = CheckpointShapes("big", ("a", "b", "c", "d"), 224, 8)
    with pytest.raises(PresetError) as info:
        ObservationMap("droid", four)
    assert str(info.value) == (
        "--openpi-preset droid: has 3 camera slots (observation/exterior_image_1_left, "
        f"observation/wrist_image_left, {PADDING}); checkpoint 'big': 4 cameras [a, b, c, d] at "
        "224x224, state [8]: expected a preset with at least 4 cameras"
    )
    with pytest.raises(PresetError, match="expected one of"):
        ObservationMap("bridge", SHAPES)


@pytest.mark.parametrize(
    ("request_", "message"),
    [
        ({"observation/imag": 1}, r"^observation/imag: expected a key of openpi preset libero"),
        ({"observation/image": [1, 2]}, r"^observation/image: expected an image array"),
        (
            {"observation/image": _img(8, 8, 3), "observation/wrist_image": _img(8, 8, 3),
             "observation/state": np.array(["a", "b"])},
            r"^observation/state: expected a numeric array",
        ),
        (
            {"observation/image": _img(8, 8, 3), "observation/wrist_image": _img(8, 8, 3),
             "observation/state": True},
            r"^observation/state: expected a numeric array",
        ),
    ],
)  # fmt: skip
def test_bad_libero_requests_are_refused(request_: dict, message: str) -> None:
    with pytest.raises(InvalidArgument, match=message):
        ObservationMap("libero", SHAPES).observation(request_)


def test_aloha_unknown_camera_is_refused() -> None:
    with pytest.raises(InvalidArgument, match=r"^images: expected only the keys \['cam_high'"):
        ObservationMap("aloha", SHAPES).observation(
            {"images": {"cam_high": _img(3, 8, 8), "cam_low": _img(3, 8, 8), "cam_top": _img(3, 8, 8)},
             "state": np.zeros(5)}
        )  # fmt: skip


def test_native_passes_t2mems_dict_with_the_state_cast() -> None:
    obs = {"images": {"front": _img(8, 8, 3)}, "state": np.arange(5.0), "prompt": "p"}
    out = ObservationMap("native", SHAPES).observation(obs)
    assert out["images"] is obs["images"] and out["state"].dtype == np.float32
    with pytest.raises(InvalidArgument, match=r"^observation/image: expected a key of openpi preset native"):
        ObservationMap("native", SHAPES).observation({"observation/image": _img(8, 8, 3)})


GOLDEN = Path(t2mem.__file__).resolve().parent / "testdata" / "preset_golden.safetensors"
PI05_CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


def golden_request(golden: dict[str, torch.Tensor], preset: str) -> dict:
    out: dict = {"prompt": "p"}
    head = f"{preset}.request."
    for key, value in golden.items():
        if key.startswith(head):
            *parents, leaf = key[len(head) :].split(".")
            node = out
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = value.numpy()
    return out


@pytest.mark.parametrize("preset", ["libero", "droid", "aloha"])
def test_presets_do_what_openpis_transforms_do(preset: str) -> None:
    """Cameras, channel order, float images, padding cameras (masked), the state (ALOHA's in pi0's
    space), the resize, and the actions openpi's output transforms return (ALOHA's absolute and back
    in Aloha's space), on a three-camera pi0.5 checkpoint."""
    golden = load_file(str(GOLDEN))
    state = golden[f"{preset}.state"].numpy()
    mapping = ObservationMap(preset, CheckpointShapes("pi05", PI05_CAMERAS, 16, state.shape[0]))
    obs = mapping.observation(golden_request(golden, preset))
    shown = obs.get("image_mask", {})
    for camera in PI05_CAMERAS:
        np.testing.assert_array_equal(obs["images"][camera], golden[f"{preset}.image.{camera}"].numpy())
        assert shown.get(camera, True) == bool(golden[f"{preset}.image_mask.{camera}"]), camera
        resized = resize_with_pad(torch.from_numpy(obs["images"][camera]), 16).numpy().astype(int)
        theirs = golden[f"{preset}.resized.{camera}"].numpy().astype(int)
        assert resized.shape == theirs.shape and np.abs(resized - theirs).max() <= 1, (
            camera
        )  # see resize_with_pad
    np.testing.assert_allclose(obs["state"], state, rtol=0, atol=1e-6)
    actions = mapping.actions(golden[f"{preset}.model_actions"].numpy(), obs)
    np.testing.assert_allclose(actions, golden[f"{preset}.actions"].numpy(), rtol=0, atol=1e-5)


def test_aloha_images_must_be_channel_first() -> None:
    with pytest.raises(InvalidArgument, match=r"^images.cam_high: expected a channel-first image \[3,H,W\]"):
        ObservationMap("aloha", SHAPES).observation(
            {"images": {"cam_high": _img(8, 8, 3)}, "state": np.zeros(5)}
        )


def test_aloha_without_a_wrist_camera_masks_it() -> None:
    obs = ObservationMap("aloha", SHAPES).observation(
        {"images": {"cam_high": _img(3, 8, 8)}, "state": np.zeros(5)}
    )
    assert obs["image_mask"] == {"front": True, "wrist": False} and not obs["images"]["wrist"].any()
    with pytest.raises(InvalidArgument, match=r"^images.cam_high: expected a camera image"):
        ObservationMap("aloha", SHAPES).observation(
            {"images": {"cam_left_wrist": _img(3, 8, 8)}, "state": np.zeros(5)}
        )
