"""A checkpoint with some training groups' parameters from another: ``python -m t2mem_evaluation.graft``.

    python -m t2mem_evaluation.graft --ckpt BASE --donor DONOR --group memory --group gates --out DIR

Which part of a change between two checkpoints of one run moves a behaviour? ``DIR`` is ``BASE``
with the parameters of the named training groups (``t2mem.train.groups``: ``memory``, ``gates``,
``policy``, ``proprio``, ``lora``, ``vlm``) replaced by ``DONOR``'s; everything else, the norm
stats and the training records (``training*.json``, so ``t2mem-eval`` still knows what was
trained on) are ``BASE``'s. ``graft.json`` in ``DIR`` records the two checkpoints, the groups and
how many parameters came from the donor. Both must have the same config.

The model card's press diagnostic uses it: a policy after one alternating cycle with the memory
side (``memory`` + ``gates``) of the checkpoint before the cycle.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from t2mem import checkpoint
from t2mem.train.groups import GROUPS, group_of

GRAFT_FILE = "graft.json"


def graft(base: Path, donor: Path, groups: Sequence[str], out: Path) -> dict[str, Any]:
    """Write ``base`` with ``groups``' parameters from ``donor`` to ``out``; returns the record."""
    unknown = sorted(set(groups) - set(GROUPS))
    if not groups or unknown:
        raise ValueError(f"--group: expected one or more of {list(GROUPS)}, got {list(groups)}")
    if out.resolve() in (base.resolve(), donor.resolve()):
        raise ValueError(f"--out: expected a new directory, not one of the checkpoints ({out})")
    policy, other = checkpoint.load(base), checkpoint.load(donor)
    if policy.cfg != other.cfg:
        raise ValueError(
            f"--donor {donor}: another config than --ckpt {base}'s ({other.cfg.name} vs {policy.cfg.name})"
        )
    taken = {n: p for n, p in other.named_parameters() if group_of(n) in groups}
    with torch.no_grad():
        for n, p in policy.named_parameters():
            if n in taken:
                p.copy_(taken[n])
    checkpoint.save(policy, out)
    for record in sorted(base.glob("training*.json")):
        shutil.copyfile(record, out / record.name)
    info = {
        "ckpt": str(base),
        "donor": str(donor),
        "groups": list(groups),
        "parameters_from_donor": len(taken),
    }
    (out / GRAFT_FILE).write_text(json.dumps(info, indent=2) + "\n")
    return info


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m t2mem_evaluation.graft", description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", type=Path, required=True, help="the checkpoint to start from")
    p.add_argument(
        "--donor", type=Path, required=True, help="the checkpoint the groups' parameters come from"
    )
    p.add_argument(
        "--group", action="append", required=True, choices=GROUPS, help="a training group (repeat)"
    )
    p.add_argument("--out", type=Path, required=True, help="the new checkpoint's directory")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        info = graft(args.ckpt, args.donor, args.group, args.out)
    except (ValueError, checkpoint.CheckpointError) as err:
        print(f"graft: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {args.out}: {info['parameters_from_donor']} parameters of {info['groups']} from {args.donor}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
