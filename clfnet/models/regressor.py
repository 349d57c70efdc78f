"""The thesis's Siamese cLf regressor (SPEC §6, ``head: thesis``): features + joint descriptors -> (V, dV).

``ClfRegressor(config, "stereo", ...)`` runs one shared-weight ResNet18 over the left and right images
in a single batched call; ``mode="mono"`` over the left image only (``clfnet.models.encoder``,
``pool`` avg or spatial_softmax). The 72-number descriptor enters as it is (its entries are
rotation matrix elements and positions in metres, already of order one). The head ``FC 2048 -
ReLU - FC 1024 - ReLU - FC 7`` runs on all descriptor rows of a sample (the 7 Siamese rows)
with the sample's image features computed once and shared by its rows.

``perception="true_state"`` is the ablation of issue 11: the head gets the true cube poses
(``encoder.state_features``) instead of image features, so what it fails to learn is not a
failure of perception.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from clfnet.kinematics import DESCRIPTOR_SIZE
from clfnet.models.config import ModelConfig
from clfnet.models.encoder import PERCEPTIONS, STATE_FEATURES, ImageEncoder, state_features
from clfnet.sim.scene import views_of

HEAD = (2048, 1024)
OUTPUTS = 7  # V and its six derivatives


def check_perception(mode: str, perception: str) -> None:
    views_of(mode)
    if perception not in PERCEPTIONS:
        raise ValueError(f"data.perception must be one of {', '.join(PERCEPTIONS)}, got {perception!r}")


class Perceiving(nn.Module):
    """What both heads share: the scene's features from the images (``encoder``) or, for
    ``perception="true_state"``, from the true cube poses. ``feature_width`` counts the
    descriptor that joins them."""

    def _perceive(self, config: ModelConfig, mode: str, perception: str, channels_last: bool) -> int:
        check_perception(mode, perception)
        config.check(perception)
        self.mode, self.views, self.perception = mode, len(views_of(mode)), perception
        self.encoder = None
        self.init_used = "none (true state)"
        if perception == "true_state":
            return STATE_FEATURES + DESCRIPTOR_SIZE
        self.encoder = ImageEncoder(self.views, config, channels_last)
        self.init_used = self.encoder.init_used
        return self.views * self.encoder.features_per_view + DESCRIPTOR_SIZE

    def features(self, images, cubes=None, present=None) -> torch.Tensor:
        """``(B, F)``: the image features, or the true state."""
        if self.perception == "true_state":
            if cubes is None or present is None:
                raise ValueError("a true_state model needs the cube poses and presence")
            return state_features(cubes, present)
        return self.encoder(images)


class ClfRegressor(Perceiving):
    """images ``(B, V, 3, H, W)`` + descriptors ``(B, R, 72)`` -> outputs ``(B, R, 7)``.

    With ``perception="true_state"`` pass ``cubes (B, 3, 7)`` and ``present (B, 3)``; images are ignored.
    """

    def __init__(self, config: ModelConfig, mode: str, perception: str, channels_last: bool):
        super().__init__()
        width = self._perceive(config, mode, perception, channels_last)
        self.head = nn.Sequential(
            nn.Linear(width, HEAD[0]),
            nn.ReLU(),
            nn.Linear(HEAD[0], HEAD[1]),
            nn.ReLU(),
            nn.Linear(HEAD[1], OUTPUTS),
        )

    def forward(self, images, descriptors: torch.Tensor, cubes=None, present=None) -> torch.Tensor:
        feats = self.features(images, cubes, present)
        rows = descriptors.shape[1]
        x = torch.cat([feats[:, None, :].expand(-1, rows, -1), descriptors.to(feats.dtype)], dim=-1)
        return self.head(x)
