"""Probe (issue 36): does the grasp head's own attention say which cubes the pair can triangulate?

Triangulation's depth error is mostly the cubes that one view sees only in part (docs/results.md,
"Where the pair's depth is lost"), and the head predicts nothing per view. Each keypoint is a
soft-argmax, so its attention map has a spread: the standard deviation of the pixel positions under
it, in the map's [-1, 1] units. This reads that spread for every present validation cube, for the
trunk's keypoint (``encoder``) and the glimpse's refinement (``locator``), takes the worse of the
two views, and prints how well it picks the cubes whose worse view sees under half of them and what
triangulation's error along the line of sight is on the cubes it would keep. No training; one pass.

    .venv/bin/python notebooks/keypoint_spread.py --config configs/learn-grasp-tool.yaml \\
        [--checkpoint runs/checkpoints/<grasp run>/last.ckpt] [--out runs/depth/spread.csv]
"""

import argparse

import numpy as np
import pandas as pd
import torch

from clfnet.data.datamodule import ClfDataModule
from clfnet.lit.checkpoints import LAST, load_module, resolve_checkpoint, run_checkpoint_dir
from clfnet.lit.config import load_config
from clfnet.models.encoder import SpatialSoftmax
from clfnet.viewbins import HIDDEN, along_and_across, rig_centre

KEPT = (0.5, 0.8, 0.9)  # the most concentrated shares of the cubes to keep


def attention_spread(softmax: SpatialSoftmax, features: torch.Tensor) -> torch.Tensor:
    """``(N, C, h, w)`` features -> ``(N, K)``: the spread of each keypoint's attention, as the
    module's own forward weighs the pixels."""
    n, _, h, w = features.shape
    scores = (softmax.scores(features) / softmax.log_temperature.exp()).flatten(2).float()
    attention = scores.softmax(-1)
    xs = (torch.arange(w, device=scores.device) + 0.5) * (2 / w) - 1
    ys = (torch.arange(h, device=scores.device) + 0.5) * (2 / h) - 1
    grid_x, grid_y = xs.repeat(h), ys.repeat_interleave(w)
    x, y = (attention * grid_x).sum(-1, keepdim=True), (attention * grid_y).sum(-1, keepdim=True)
    return (attention * ((grid_x - x) ** 2 + (grid_y - y) ** 2)).sum(-1).sqrt()


def spreads(module, batch) -> tuple[dict[str, torch.Tensor], object]:
    """One forward pass; per source, each view's spread of each cube's keypoint ``(B, V, 3)``."""
    model, seen = module.model, {}
    sources = {"encoder": model.encoder.keypoints, "locator": model.locator[-1]}
    hooks = [
        m.register_forward_hook(
            lambda mod, inp, out, name=name: seen.__setitem__(name, attention_spread(mod, inp[0]))
        )
        for name, m in sources.items()
    ]
    try:
        _, pred = module(
            batch["images"], batch["joints"], batch["cubes"], batch["present"], mask=batch["present"]
        )
    finally:
        for h in hooks:
            h.remove()
    b, v = batch["images"].shape[:2]
    own = torch.arange(3)
    out = {"encoder": seen["encoder"].reshape(b, v, -1)[..., :3]}
    out["locator"] = seen["locator"].reshape(b, v, 3, -1)[:, :, own, own]  # cube j's map in glimpse j
    return out, pred


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", required=True, help="the grasp head's training config (its validation split)")
    p.add_argument("--checkpoint", help="the weights (default: the last checkpoint of the config's run)")
    p.add_argument("--out", help="also write every cube's spreads and errors to this CSV file")
    args = p.parse_args()
    config = load_config(args.config, {})
    checkpoint = resolve_checkpoint(args.checkpoint) if args.checkpoint else run_checkpoint_dir(config) / LAST
    module = load_module(str(checkpoint)).eval()
    if not (
        module.hparams.get("refine")
        and isinstance(getattr(module.model.encoder, "keypoints", None), SpatialSoftmax)
    ):
        raise SystemExit(f"{checkpoint}: needs a stereo grasp head with soft-argmax keypoints and refine")
    datamodule = ClfDataModule(config.data)
    datamodule.setup()
    centre = torch.as_tensor(rig_centre(datamodule.dataset_config), dtype=torch.float64)
    rows = []
    with torch.no_grad():
        for batch in datamodule.val_dataloader():
            batch = datamodule.on_after_batch_transfer(batch, 0)
            spread, pred = spreads(module, batch)
            true = batch["cubes"][..., :3].double()
            triangulated = module.model.triangulate(pred.refined)
            along, _ = along_and_across(triangulated - true, true - centre)
            height = 1000 * (triangulated[..., 2] - true[..., 2])
            worse = batch["visibility"].reshape(-1, 3, 2).min(-1).values.numpy()
            for b, c in zip(*np.nonzero(batch["present"].numpy()), strict=True):
                row = {"sample": int(batch["index"][b]), "cube": int(c), "seen_worse": float(worse[b, c])}
                row |= {
                    "triangulated_along_mm": 1000 * abs(float(along[b, c])),
                    "height_mm": float(height[b, c]),
                }
                row |= {name: float(s[b, :, c].max()) for name, s in spread.items()}  # the worse view
                rows.append(row)
    cubes = pd.DataFrame(rows)
    hidden = cubes.seen_worse < HIDDEN
    print(
        f"{checkpoint}: {len(cubes)} present validation cubes, {hidden.sum()} seen under half by the worse view"
    )
    print(f"all: triangulated along the line of sight, mean {cubes.triangulated_along_mm.mean():.1f} mm")
    print("| spread of | Spearman with seen | cubes kept | mean / median along, mm | mostly hidden kept |")
    print("|---|---|---|---|---|")
    for name in ("encoder", "locator"):
        rho = cubes[name].corr(cubes.seen_worse, method="spearman")
        for share in KEPT:
            kept = cubes[name] <= cubes[name].quantile(share)
            along = cubes.triangulated_along_mm[kept]
            print(
                f"| {name} | {rho:+.2f} | the {100 * share:.0f}% most concentrated | {along.mean():.1f} / "
                f"{along.median():.1f} | {(hidden & kept).sum()} of {hidden.sum()} |"
            )
    if args.out:
        cubes.to_csv(args.out, index=False)


if __name__ == "__main__":
    main()
