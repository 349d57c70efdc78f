"""Probe (issue 11): can the grasp head's glimpse path learn a cube's yaw, and from where?

Trains only ``GraspRegressor``'s glimpse networks (``patch_net`` and ``glimpse``) to predict the
yaw code of every present cube of a store, with the same augmentation and loss as training:
glimpses cut around each cube's true image position plus Gaussian jitter (``--jitter`` px),
validated at the true positions or, with ``--checkpoint``, at that trained model's keypoints
(what the loop uses). Prints the mean validation yaw error (degrees modulo 90) per epoch.

    .venv/bin/python notebooks/yaw_glimpse_probe.py --store data/learn.zarr --samples 2500 \\
        --epochs 3 --jitter 1.5 --checkpoint runs/checkpoints/<grasp run>/last.ckpt

The validation samples are the store's first 200; the rest of ``--samples`` train.
"""

import argparse
import time

import numpy as np
import torch
import zarr

from clfnet.data.augment import AugmentConfig, prepare_images
from clfnet.data.config import DatasetConfig
from clfnet.models.config import ModelConfig
from clfnet.models.geometry import GraspGeometry
from clfnet.models.grasp import GraspRegressor, yaw_code, yaw_error_deg, yaw_from_code, yaw_of

VALIDATION = 200


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", default="data/learn.zarr")
    p.add_argument("--samples", type=int, default=2500)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--jitter", type=float, default=1.5, help="px, per axis, of the training glimpses")
    p.add_argument(
        "--checkpoint",
        help="validate at this grasp model's keypoints (else the true positions): a path, a training "
        "config or models:/NAME/VERSION (or @ALIAS) in $MLFLOW_TRACKING_URI's registry (default runs/mlflow.db)",
    )
    p.add_argument("--size", type=int, default=256, help="network input side")
    p.add_argument("--batch-size", type=int, default=32)
    args = p.parse_args()
    torch.manual_seed(0)
    g = zarr.open_group(args.store, mode="r")
    n = args.samples
    dataset = DatasetConfig.from_dict(g.attrs["config"])
    config = ModelConfig(init="none", pool="spatial_softmax", trunk_size=args.size // 2, refine=False)
    model = GraspRegressor(config, "stereo", "images", False, GraspGeometry.from_sim(dataset.sim))
    cubes = torch.from_numpy(g["cubes"][:n])
    present = torch.from_numpy(g["present"][:n])
    images = torch.from_numpy(np.stack([g["left"][:n], g["right"][:n]], 1))
    true = model.image_points(cubes[..., :3]).float()  # (n, views, 3, 2) in the input's [-1, 1]
    code_true = yaw_code(yaw_of(cubes[..., 3:])).float()
    augment = AugmentConfig(size=args.size, rotation_deg=0.0, scale=(1.0, 1.0))
    centres_val = true[:VALIDATION]
    if args.checkpoint:
        from clfnet.control.controllers import LearnedController

        trained = LearnedController.from_spec(args.checkpoint).module.eval().model
        with torch.no_grad():
            x = prepare_images(images[:VALIDATION], augment, train=False)
            centres_val = trained.encoder.keypoints_of(trained.features(x), 3)
        error = ((centres_val - true[:VALIDATION]) * args.size / 2).norm(dim=-1)
        print(
            f"validation keypoints: median error {error[present[:VALIDATION, None].expand_as(error)].median():.2f} px"
        )
    params = [*model.patch_net.parameters(), *model.glimpse.parameters()]
    optimiser = torch.optim.Adam(params, 1e-3)
    start = time.time()
    for epoch in range(args.epochs):
        model.train()
        for batch in (torch.randperm(n - VALIDATION) + VALIDATION).split(args.batch_size):
            x = prepare_images(images[batch], augment, train=True)
            centres = true[batch] + torch.randn_like(true[batch]) * (2 * args.jitter / args.size)
            code = model.glimpse(model.glimpses(x, centres))[..., 1:]
            w = present[batch].float()
            loss = ((((code - code_true[batch]) ** 2).sum(-1) * w).sum(-1) / w.sum(-1).clamp(min=1)).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        model.eval()
        with torch.no_grad():
            x = prepare_images(images[:VALIDATION], augment, train=False)
            code = model.glimpse(model.glimpses(x, centres_val))[..., 1:]
            error = yaw_error_deg(yaw_from_code(code), yaw_of(cubes[:VALIDATION, :, 3:]).float())
        print(
            f"epoch {epoch}: validation yaw error {error[present[:VALIDATION]].mean():.1f} deg "
            f"({time.time() - start:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
