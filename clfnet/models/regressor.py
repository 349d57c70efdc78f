"""The Siamese cLf regressor of SPEC §6: ResNet18 image features + joint descriptors -> (V, dV).

``ClfRegressor(mode="stereo")`` runs one shared-weight ResNet18 over the left and right images
in a single batched call; ``mode="mono"`` over the left image only. Each image's 512 features
are layer-normalised (the thesis's "normalised and concatenated"; LayerNorm works at batch 1,
unlike BatchNorm); the 72-number descriptor enters as it is (its entries are rotation matrix
elements and positions in metres, already of order one). The head ``FC 2048 - ReLU - FC 1024 -
ReLU - FC 7`` runs on all descriptor rows of a sample (the 7 Siamese rows) with the sample's
image features computed once and shared by its rows.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn as nn
import torchvision

from clfnet.kinematics import DESCRIPTOR_SIZE

FEATURES = 512
HEAD = (2048, 1024)
OUTPUTS = 7  # V and its six derivatives
VIEWS = {"stereo": 2, "mono": 1}


def imagenet_weights_file() -> Path:
    """Where torchvision keeps the ResNet18 ImageNet weights (TORCH_HOME's hub/checkpoints)."""
    weights = torchvision.models.ResNet18_Weights.IMAGENET1K_V1
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(weights.url)


def build_backbone(init: str = "auto", weights_path: str | None = None) -> tuple[nn.Module, str]:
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


class ClfRegressor(nn.Module):
    """images ``(B, V, 3, H, W)`` + descriptors ``(B, R, 72)`` -> outputs ``(B, R, 7)``."""

    def __init__(
        self,
        mode: str = "stereo",
        init: str = "auto",
        weights_path: str | None = None,
        channels_last: bool = False,
    ):
        super().__init__()
        if mode not in VIEWS:
            raise ValueError(f"mode must be 'stereo' or 'mono', got {mode!r}")
        self.mode, self.views = mode, VIEWS[mode]
        self.backbone, self.init_used = build_backbone(init, weights_path)
        self.channels_last = channels_last  # NHWC convolutions: faster on CPUs and tensor cores
        if channels_last:
            self.backbone.to(memory_format=torch.channels_last)
        self.feature_norm = nn.LayerNorm(FEATURES)
        width = self.views * FEATURES + DESCRIPTOR_SIZE  # 1096 stereo, 584 mono
        self.head = nn.Sequential(
            nn.Linear(width, HEAD[0]),
            nn.ReLU(),
            nn.Linear(HEAD[0], HEAD[1]),
            nn.ReLU(),
            nn.Linear(HEAD[1], OUTPUTS),
        )

    def image_features(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, V, 3, H, W)`` -> ``(B, V * 512)``: every view of every sample in one backbone call."""
        b, v = images.shape[:2]
        if v != self.views:
            raise ValueError(f"a {self.mode} regressor takes {self.views} view(s) per sample, got {v}")
        x = images.flatten(0, 1)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        feats = self.backbone(x)
        return self.feature_norm(feats).reshape(b, v * FEATURES)

    def forward(self, images: torch.Tensor, descriptors: torch.Tensor) -> torch.Tensor:
        feats = self.image_features(images)
        rows = descriptors.shape[1]
        x = torch.cat([feats[:, None, :].expand(-1, rows, -1), descriptors.to(feats.dtype)], dim=-1)
        return self.head(x)
