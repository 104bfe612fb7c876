"""Make golden figures of openpi's input and output transforms for the openpi front-end's presets.

Run once, by hand, in the reference environment of ``make_pi05_golden.py`` (openpi's source on
PYTHONPATH, jax installed); never part of the test run. For LIBERO, DROID and ALOHA it feeds one
fixed request through openpi's ``LiberoInputs`` / ``DroidInputs`` (model type pi0.5) /
``AlohaInputs`` (``adapt_to_pi``), then its ``ResizeImages`` to 16 x 16, and one fixed model
output through the matching outputs (``LiberoOutputs``, ``DroidOutputs``; for ALOHA
``AbsoluteActions`` of its data config's delta-joint mask, then ``AlohaOutputs``), and writes
``preset_golden.safetensors``: ``<preset>.request.<key>``, ``<preset>.image.<camera>``,
``<preset>.image_mask.<camera>``, ``<preset>.resized.<camera>``, ``<preset>.state``,
``<preset>.model_actions``, ``<preset>.actions``. Modules openpi imports only for training
(augmax), its FAST tokenizer and downloads are stood in for by empty modules where missing.

    PYTHONPATH=SRC/src:SRC/packages/openpi-client/src:. \\
        ~/.cache/openpi-ref/bin/python t2mem/testdata/make_preset_golden.py
"""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import torch

OUT = Path(__file__).resolve().parent / "preset_golden.safetensors"
SIZE = 16
HORIZON = 4


def stand_in(names: tuple[str, ...]) -> None:
    import importlib

    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            sys.modules[name] = types.ModuleType(name)


def requests(rng: np.random.Generator) -> dict[str, dict]:
    def img(*shape: int) -> np.ndarray:
        return rng.integers(0, 256, shape, dtype=np.uint8)

    return {
        "libero": {
            "observation/image": img(20, 28, 3),
            "observation/wrist_image": rng.random((3, 20, 28)).astype(np.float32),  # float [0, 1], CHW
            "observation/state": rng.normal(size=8),
            "prompt": "put the bowl on the plate",
        },
        "droid": {
            "observation/exterior_image_1_left": img(18, 30, 3),
            "observation/wrist_image_left": img(18, 30, 3),
            "observation/joint_position": rng.normal(size=7),
            "observation/gripper_position": np.float64(rng.random()),
            "prompt": "open the drawer",
        },
        "aloha": {
            "images": {
                "cam_high": img(3, 20, 24),
                "cam_left_wrist": rng.random((3, 20, 24)).astype(np.float32),
                "cam_low": img(3, 20, 24),
            },
            "state": np.r_[rng.normal(size=6), rng.random(), rng.normal(size=6), rng.random()],
            "prompt": "fold the towel",
        },
    }


def flat(prefix: str, value: object, out: dict[str, torch.Tensor]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            flat(f"{prefix}.{k}", v, out)
    elif isinstance(value, str):
        return
    else:
        out[prefix] = torch.from_numpy(np.array(value, order="C"))  # a copy: no two names share memory


def main() -> int:
    stand_in(("orbax", "orbax.checkpoint", "openpi.models.utils.fsq_tokenizer", "openpi.shared.download"))
    stand_in(("augmax",))
    from openpi import transforms
    from openpi.models import model as _model
    from openpi.policies import aloha_policy, droid_policy, libero_policy
    from safetensors.torch import save_file

    rng = np.random.default_rng(0)
    reqs = requests(rng)
    inputs = {
        "libero": libero_policy.LiberoInputs(model_type=_model.ModelType.PI05),
        "droid": droid_policy.DroidInputs(model_type=_model.ModelType.PI05),
        "aloha": aloha_policy.AlohaInputs(adapt_to_pi=True),
    }
    outputs = {
        "libero": [libero_policy.LiberoOutputs()],
        "droid": [droid_policy.DroidOutputs()],
        "aloha": [
            transforms.AbsoluteActions(transforms.make_bool_mask(6, -1, 6, -1)),
            aloha_policy.AlohaOutputs(adapt_to_pi=True),
        ],
    }
    resize = transforms.ResizeImages(SIZE, SIZE)
    tensors: dict[str, torch.Tensor] = {}
    for name, req in reqs.items():
        flat(f"{name}.request", req, tensors)
        got = inputs[name]({k: (dict(v) if isinstance(v, dict) else v) for k, v in req.items()})
        flat(f"{name}.image", got["image"], tensors)
        flat(f"{name}.image_mask", got["image_mask"], tensors)
        flat(f"{name}.resized", resize({"image": dict(got["image"])})["image"], tensors)
        state = np.asarray(got["state"], dtype=np.float64)
        tensors[f"{name}.state"] = torch.from_numpy(state.copy())
        model_actions = rng.normal(size=(HORIZON, 32)).astype(np.float32)
        tensors[f"{name}.model_actions"] = torch.from_numpy(model_actions)
        data = {"state": state.copy(), "actions": model_actions.astype(np.float64)}
        for t in outputs[name]:
            data = t(data)
        tensors[f"{name}.actions"] = torch.from_numpy(np.asarray(data["actions"], dtype=np.float64).copy())
    save_file(tensors, str(OUT))
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} KiB, {len(tensors)} tensors)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
