"""Resumable training state: a checkpoint, the optimizer moments and the counters, no pickle.

    OUT/training/
      latest.json                 {"update": N, "dir": "update-000N"}   (replaced atomically last)
      update-000N/
        config.json, model.safetensors, norm_stats.json     the policy (t2mem.checkpoint)
        optimizer.safetensors     "{optimizer}/{parameter}/{exp_avg|exp_avg_sq|step}"
        state.json                {"update": N, "recipe": {...}, "optimizers": {name: updates},
                                   "data": {...}}

Every random draw of the trainer is a function of (seed, update), so these are all a run needs to
continue bit-exactly. Older update directories are removed once a newer one is complete.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from t2mem import checkpoint
from t2mem.policy import T2MemPolicy

TRAINING_DIR = "training"
LATEST = "latest.json"
OPTIMIZER_FILE = "optimizer.safetensors"
STATE_FILE = "state.json"
KEEP = 2


@dataclass
class Resumed:
    update: int
    optimizer_updates: dict[str, int]
    recipe: dict[str, Any]
    data: dict[str, Any]


def _write_json(path: Path, doc: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)


def optimizer_tensors(
    name: str, optimizer: torch.optim.Optimizer, names: dict[int, str]
) -> dict[str, torch.Tensor]:
    """Flatten one optimizer's per-parameter state; ``names`` maps id(param) -> parameter name."""
    out = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            for key, value in optimizer.state.get(p, {}).items():
                t = value if isinstance(value, torch.Tensor) else torch.tensor(value)
                out[f"{name}/{names[id(p)]}/{key}"] = t.detach().to("cpu").contiguous()
    return out


def save(
    root: Path,
    update: int,
    policy: T2MemPolicy,
    optimizers: dict[str, torch.optim.Optimizer],
    optimizer_updates: dict[str, int],
    recipe: dict[str, Any],
    data: dict[str, Any],
) -> Path:
    """Write the state after ``update`` updates under ``root/training``; returns its directory."""
    base = Path(root) / TRAINING_DIR
    step_dir = base / f"update-{update:06d}"
    if step_dir.exists():
        shutil.rmtree(step_dir)
    checkpoint.save(policy, step_dir)
    names = {id(p): n for n, p in policy.named_parameters()}
    tensors: dict[str, torch.Tensor] = {}
    for key, opt in optimizers.items():
        tensors.update(optimizer_tensors(key, opt, names))
    save_file(tensors, str(step_dir / OPTIMIZER_FILE))
    _write_json(
        step_dir / STATE_FILE,
        {"update": update, "recipe": recipe, "optimizers": optimizer_updates, "data": data},
    )
    _write_json(base / LATEST, {"update": update, "dir": step_dir.name})
    for old in sorted(base.glob("update-*"))[:-KEEP]:
        shutil.rmtree(old)
    return step_dir


def latest(root: Path) -> Path | None:
    """The directory of the newest complete state under ``root/training``, if any."""
    pointer = Path(root) / TRAINING_DIR / LATEST
    if not pointer.is_file():
        return None
    return pointer.parent / json.loads(pointer.read_text())["dir"]


def load_into(step_dir: Path, policy: T2MemPolicy) -> Resumed:
    """Copy the saved weights into ``policy`` (in place) and return the counters."""
    saved = checkpoint.load(step_dir, device=policy.device)
    with torch.no_grad():
        own = dict(policy.named_parameters())
        for n, p in saved.named_parameters():
            own[n].copy_(p)
    doc = json.loads((step_dir / STATE_FILE).read_text())
    return Resumed(
        doc["update"], {k: int(v) for k, v in doc["optimizers"].items()}, doc["recipe"], doc["data"]
    )


def read_optimizers(step_dir: Path) -> dict[str, torch.Tensor]:
    """Every optimizer's saved state in ``step_dir``, read into memory at once: a resumed run creates
    each phase's optimizer when the phase starts, by when its own saves may have removed
    ``step_dir`` (only the newest ``KEEP`` are kept)."""
    return load_file(str(step_dir / OPTIMIZER_FILE), device="cpu")


def load_optimizer(
    saved: dict[str, torch.Tensor], name: str, optimizer: torch.optim.Optimizer, names: dict[int, str]
) -> None:
    """Restore one optimizer's per-parameter state from ``read_optimizers``' tensors (absent: left
    fresh); its tensors leave ``saved``."""
    prefix = f"{name}/"
    keys = [k for k in saved if k.startswith(prefix)]
    for group in optimizer.param_groups:
        for p in group["params"]:
            pname = names[id(p)]
            fields = {k.rsplit("/", 1)[1]: k for k in keys if k.startswith(f"{prefix}{pname}/")}
            if fields:
                optimizer.state[p] = {
                    key: saved[k].to(p.device if key != "step" else "cpu") for key, k in fields.items()
                }
    for k in keys:
        del saved[k]
