"""The trained weights of a checkpoint written with ``trainer.ema_decay``, as a checkpoint of
their own, so that one training answers what its moving average is worth in the loop: its
``last.ckpt`` holds the average as ``state_dict`` and the last step's weights as
``current_model_state`` (Lightning's ``WeightAveraging``), and the plain recipe with the same seed
trains exactly those last-step weights.

    python notebooks/trained_weights.py runs/checkpoints/RUN/last.ckpt runs/checkpoints/RUN/trained.ckpt

prints both weights' hashes (the cells' names in ``clfnet robustness``); drive the new file with
``--checkpoint runs/checkpoints/RUN/trained.ckpt`` beside the config's average. Written beside
``last.ckpt``, it keeps the run's ``run.json`` (the lineage the evaluation records).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch

from clfnet.lit.checkpoints import read_checkpoint, weights_sha256


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a last.ckpt of a run with trainer.ema_decay")
    parser.add_argument("out", help="where the trained weights' checkpoint goes (not overwritten)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        ckpt = read_checkpoint(args.checkpoint)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if "current_model_state" not in ckpt:
        print(
            f"error: {args.checkpoint} holds no moving average (trained without trainer.ema_decay)",
            file=sys.stderr,
        )
        return 2
    if out.exists():
        print(f"error: {out} exists; name another file", file=sys.stderr)
        return 2
    averaged = ckpt["state_dict"]
    ckpt["state_dict"] = ckpt.pop("current_model_state")
    ckpt.pop("averaging_state", None)
    partial = out.with_name(f".{out.name}.partial")
    torch.save(ckpt, partial)
    os.replace(partial, out)
    print(
        f"average {weights_sha256(averaged)[:8]}  trained {weights_sha256(ckpt['state_dict'])[:8]} -> {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
