"""Made once, kept out of the test run: a small recording by t2mem's recorder (``recorded/``) and
what LeRobot 0.6.1's own ``LeRobotDataset`` reads from it (``lerobot-0.6.1.json``), which
``tests/server/test_recording_golden.py`` holds t2mem's reader and today's writer to.
Not a test (pytest collects ``test_*.py`` only): it needs LeRobot, which the project does not
depend on.

    .venv/bin/python tests/server/recording_golden/make_golden.py --lerobot-python PYTHON

PYTHON: an interpreter with ``lerobot==0.6.1`` (it needs Python >= 3.12 and torch < 2.12), e.g. a
venv made apart from the project's::

    /root/.pyenv/versions/3.12.1/bin/python -m venv ~/.cache/lerobot-0.6.1
    ~/.cache/lerobot-0.6.1/bin/pip install "lerobot[dataset]==0.6.1" "torch<2.12"

The same interpreter runs this file with ``--read DIR OUT`` for the LeRobot side.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import shutil
import subprocess
from pathlib import Path
from types import ModuleType

HERE = Path(__file__).resolve().parent
REPO_ID = "t2mem/recorded-golden"


def _module(name: str, path: Path) -> ModuleType:
    """A file loaded as a module of its own (the tests are no package)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def record(root: Path) -> None:
    """Two episodes through the recorder's hook, as ``test_recording.py``'s robot sends them, from
    a client with a token (the episode rows name its fingerprint). The clock is fixed, so the
    files are the same each time."""
    from prometheus_client import CollectorRegistry

    from t2mem_server.auth import Authenticator, TokenSource
    from t2mem_server.recording import RecordConfig, Recorder, principal_name

    t = _module("recording_golden_robot", HERE.parent / "test_recording.py")
    shutil.rmtree(root, ignore_errors=True)
    clock = iter(range(1_800_000_000, 1_800_001_000))
    rec = Recorder(
        RecordConfig(root), t.SPEC, t.SOURCE, registry=CollectorRegistry(), clock=lambda: float(next(clock)),
        principal=principal_name(Authenticator(TokenSource.from_value(t.TOKEN, "--token"))),
    )  # fmt: skip
    rec.start()
    for i, disable in enumerate((False, True)):
        r = t.Robot(rec, f"golden-{i}", seed=i)
        r.reset(disable_writes=disable)
        r.observe()
        r.act(noise_seed=(1 << 64) - 1 - i)
        r.set_writes(True)
        r.observe(image_mask={"wrist": False})
        r.act(noise_seed=i)
        r.end()
    rec.close()


def read_with_lerobot(root: Path, out: Path) -> None:
    """LeRobot 0.6.1's view: every item of ``LeRobotDataset(REPO_ID, root=root)``; images as the
    SHA-256 of their uint8 pixels (HWC), tensors as lists."""
    import lerobot
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=root, video_backend="pyav")
    items = []
    for i in range(len(ds)):
        item = {}
        for key, value in ds[i].items():
            if key in ds.meta.image_keys:
                pixels = (value * 255).round().to(torch.uint8).permute(1, 2, 0).contiguous().numpy()
                item[key] = hashlib.sha256(pixels.tobytes()).hexdigest()
            elif isinstance(value, torch.Tensor):
                item[key] = value.tolist()
            else:
                item[key] = value
        items.append(item)
    doc = {
        "lerobot": lerobot.__version__,
        "len": len(ds),
        "num_episodes": ds.num_episodes,
        "features": sorted(ds.features),
        "episode_ids": list(ds.meta.episodes["t2mem/episode_id"]),
        "principals": list(ds.meta.episodes["t2mem/principal"]),
        "items": items,
    }
    out.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lerobot-python", help="an interpreter with lerobot==0.6.1")
    p.add_argument("--read", nargs=2, type=Path, metavar=("DIR", "OUT"), help="(the LeRobot side)")
    args = p.parse_args()
    if args.read is not None:
        read_with_lerobot(*args.read)
        return
    record(HERE / "recorded")
    subprocess.run(
        [args.lerobot_python, __file__, "--read", str(HERE / "recorded"), str(HERE / "lerobot-0.6.1.json")],
        check=True,
    )


if __name__ == "__main__":
    main()
