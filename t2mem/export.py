"""``t2mem-export --merge-lora IN --out OUT``: a serving checkpoint with the VLM's LoRA merged.

Loads the checkpoint IN (any readable version), folds every LoRA adapter into its base weight
(``t2mem.lora.merge``: W + (alpha / r) B A, in FP32) and writes OUT in the current format with
``vlm_lora`` rank 0, the same weights dtype, norm stats and tokenizer. The merged model computes
the same function up to rounding (FP32: a few ulps; see ``export_test``) without the adapters'
extra matmuls.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from t2mem import checkpoint, lora


def merge_checkpoint(src: str | Path, out: str | Path) -> tuple[Path, int]:
    """Merge ``src``'s LoRA into a new checkpoint at ``out``. Returns (out, merged parameters)."""
    _, wd = checkpoint.read_config(src)
    policy = checkpoint.load(src, dtype=checkpoint.WEIGHT_DTYPES[wd])
    n = lora.count(policy)
    lora.merge(policy)
    return checkpoint.save(policy, out, weights_dtype=checkpoint.WEIGHT_DTYPES[wd]), n


def main(argv: list[str] | None = None) -> int:
    """``t2mem-export``: write a serving checkpoint (LoRA merged into the VLM)."""
    parser = argparse.ArgumentParser(prog="t2mem-export", description=main.__doc__)
    parser.add_argument("--merge-lora", required=True, metavar="IN", help="checkpoint with LoRA adapters")
    parser.add_argument("--out", required=True, help="checkpoint directory to create")
    parser.add_argument("--force", action="store_true", help="overwrite an existing checkpoint")
    args = parser.parse_args(argv)
    src, out = Path(args.merge_lora), Path(args.out)
    if src.resolve() == out.resolve():
        parser.error("--out must differ from the input checkpoint")
    if (out / checkpoint.WEIGHTS_FILE).exists() and not args.force:
        parser.error(f"{out} already holds a checkpoint (use --force to overwrite)")
    try:
        _, n = merge_checkpoint(src, out)
    except checkpoint.CheckpointError as err:
        print(f"t2mem-export: {err}", file=sys.stderr)
        return 2
    what = f"{n:,} LoRA parameters merged" if n else "no LoRA adapters (copied as is)"
    print(f"wrote {out}: {what}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
