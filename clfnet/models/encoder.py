"""Image features for both heads: one shared-weight ResNet18 over every view, two poolings.

``pool="avg"`` is the thesis's (SPEC §6): ResNet18 to ``layer4`` (stride 32), global average, 512
numbers per view, layer-normalised. ``pool="spatial_softmax"`` locates things instead of
describing them: K learned keypoints, each the softmax-weighted mean image position of one
score map (Levine et al. 2016; robomimic's ResNet18 + SpatialSoftmax encoder). A cube is
4-8 pixels wide in a 160x120 image and one image row is about 2 cm of table depth, so the
score maps are made at stride 4, from ``layer1`` with ``layer2`` and ``layer3`` upsampled onto
it (a small feature pyramid); ``layer4`` (a 4x4 map at 128 px) is not used. Per keypoint the
encoder returns its expected ``(x, y)`` in [-1, 1] of the network input and its peak score
(how sure it is that the thing it tracks is in view), so 3 K numbers per view.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

from clfnet.models.config import POOLS, ModelConfig

AVG_FEATURES = 512
KEYPOINTS = 32  # per view


def imagenet_weights_file() -> Path:
    """Where torchvision keeps the ResNet18 ImageNet weights (TORCH_HOME's hub/checkpoints)."""
    weights = torchvision.models.ResNet18_Weights.IMAGENET1K_V1
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(weights.url)


def build_backbone(init: str, weights_path: str | None) -> tuple[nn.Module, str]:
    """ResNet18 without its classifier, and a record of the initialisation actually used.

    ``init``: ``"imagenet"`` (``weights_path``, else torchvision's cache, else a download),
    ``"none"`` (random), or ``"auto"`` (``weights_path`` or the cache when present, else random;
    never downloads).
    """
    if init not in ("imagenet", "none", "auto"):
        raise ValueError(f"backbone init must be 'imagenet', 'none' or 'auto', got {init!r}")
    net = torchvision.models.resnet18(weights=None)
    used = "random"
    if init != "none":
        path = Path(weights_path) if weights_path else imagenet_weights_file()
        if weights_path and not path.is_file():
            raise ValueError(f"backbone weights file {weights_path} does not exist")
        if path.is_file():
            net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
            used = f"imagenet:{path}"
        elif init == "imagenet":
            weights = torchvision.models.ResNet18_Weights.IMAGENET1K_V1
            try:
                net.load_state_dict(weights.get_state_dict(progress=False))
            except Exception as err:
                raise ValueError(
                    f"ImageNet weights unavailable (not in {path}, download failed: {err})"
                ) from None
            used = f"imagenet:{path}"
    net.fc = nn.Identity()
    return net, used


class SpatialSoftmax(nn.Module):
    """``(N, C, h, w)`` score features -> ``(N, 3 K)``: expected x, y in [-1, 1] and peak per keypoint."""

    def __init__(self, channels: int, keypoints: int = KEYPOINTS):
        super().__init__()
        self.keypoints = keypoints
        self.scores = nn.Conv2d(channels, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))  # learned sharpness of the softmax
        self.peak_norm = nn.LayerNorm(keypoints)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        n, _, h, w = features.shape
        scores = (self.scores(features) / self.log_temperature.exp()).flatten(2).float()  # (N, K, h w)
        attention = scores.softmax(-1)
        # Pixel centres in the [-1, 1] convention of grid_sample(align_corners=False).
        xs = (torch.arange(w, device=scores.device) + 0.5) * (2 / w) - 1
        ys = (torch.arange(h, device=scores.device) + 0.5) * (2 / h) - 1
        grid_x, grid_y = xs.repeat(h), ys.repeat_interleave(w)
        x, y = (attention * grid_x).sum(-1), (attention * grid_y).sum(-1)
        peak = self.peak_norm(scores.amax(-1) - scores.mean(-1))
        return torch.cat([x, y, peak], -1)


class ImageEncoder(nn.Module):
    """images ``(B, V, 3, H, W)`` -> ``(B, V * features_per_view)``, every view in one backbone call.

    The attribute names (``backbone``, ``feature_norm``) are those of the checkpoints written
    before the pooling option existed, so they still load.
    """

    def __init__(self, views: int, config: ModelConfig, channels_last: bool):
        """``config.pool``, ``init`` and ``weights_path`` build the trunk; ``config.trunk_size``: the
        side the ResNet sees; larger inputs are downsampled to it first (the full-size input stays
        for whoever crops from it: the grasp head's glimpses)."""
        super().__init__()
        self.trunk_size = config.trunk_size
        if config.pool not in POOLS:
            raise ValueError(f"model.pool must be one of {', '.join(POOLS)}, got {config.pool!r}")
        self.views, self.pool = views, config.pool
        pool = config.pool
        self.backbone, self.init_used = build_backbone(config.init, config.weights_path)
        self.channels_last = channels_last  # NHWC convolutions: faster on CPUs and tensor cores
        if pool == "avg":
            self.feature_norm = nn.LayerNorm(AVG_FEATURES)
            self.features_per_view = AVG_FEATURES
        else:
            self.backbone.layer4 = nn.Identity()  # stride 32 is too coarse to locate a cube
            self.lateral1 = nn.Conv2d(64, 64, 1)
            self.lateral2 = nn.Conv2d(128, 64, 1)
            self.lateral3 = nn.Conv2d(256, 64, 1)
            self.keypoints = SpatialSoftmax(64)
            self.features_per_view = 3 * KEYPOINTS
        if channels_last:
            self.to(memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, v = images.shape[:2]
        if v != self.views:
            raise ValueError(f"this encoder takes {self.views} view(s) per sample, got {v}")
        x = images.flatten(0, 1)
        if self.trunk_size is not None and x.shape[-1] != self.trunk_size:
            x = F.interpolate(
                x,
                size=(self.trunk_size, self.trunk_size),
                mode="bilinear",
                antialias=True,
                align_corners=False,
            )
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.pool == "avg":
            return self.feature_norm(self.backbone(x)).reshape(b, v * AVG_FEATURES)
        net = self.backbone
        c1 = net.layer1(net.maxpool(net.relu(net.bn1(net.conv1(x)))))
        c2 = net.layer2(c1)
        c3 = net.layer3(c2)
        size = c1.shape[-2:]
        fused = (
            self.lateral1(c1)
            + F.interpolate(self.lateral2(c2), size=size, mode="bilinear", align_corners=False)
            + F.interpolate(self.lateral3(c3), size=size, mode="bilinear", align_corners=False)
        )
        return self.keypoints(F.relu(fused)).reshape(b, v * self.features_per_view)

    def keypoints_of(self, features: torch.Tensor, count: int) -> torch.Tensor:
        """The first ``count`` keypoints' ``(x, y)`` per view from :meth:`forward`'s output: ``(B, V, count, 2)``."""
        k = KEYPOINTS
        per_view = features.reshape(features.shape[0], self.views, 3, k)
        return per_view[:, :, :2, :count].transpose(-1, -2)


#: What the heads see of the scene: the rendered views, or (the ablation) the true cube poses.
PERCEPTIONS = ("images", "true_state")
STATE_FEATURES = 3 * 7 + 3  # three cube poses and their presence flags


def state_features(cubes: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """The true-state input ``(B, 24)``: each cube's pose (world, m and xyzw; zeros when absent,
    not its parking place 10 m below the floor) and its presence flag, from ``(B, 3, 7)``, ``(B, 3)``."""
    poses = torch.where(present[..., None], cubes, torch.zeros_like(cubes))
    return torch.cat([poses.flatten(1), present.to(cubes.dtype)], -1).float()
