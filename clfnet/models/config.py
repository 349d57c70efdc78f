"""The network's config: the one place for the defaults of ``model.*`` (a ``clfnet fit`` config's
``model:`` section), and the checks that need only it.

The defaults are the head that servos (issue 25); the thesis's head is the reproduction, in the
recipes that start from ``configs/thesis.yaml``.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADS = ("thesis", "grasp")
POOLS = ("avg", "spatial_softmax")
#: The side of the patch cut around each cube's keypoint (``model.glimpse_pixels``'s default), in
#: input pixels: about five widths of a far cube (4.7 px) at the 256-pixel input.
GLIMPSE_PIXELS = 24


@dataclass
class ModelConfig:
    head: str = "grasp"  # grasp (cube poses -> exact cLf) | thesis (SPEC §6's FC head, the reproduction)
    pool: str = (
        "spatial_softmax"  # spatial_softmax (keypoints, for locating small cubes) | avg (the thesis's)
    )
    trunk_size: int | None = None  # grasp head: the ResNet sees the input downsampled to this side
    refine: bool = True  # grasp head with keypoints: each glimpse's soft-argmax moves its keypoint
    # grasp head with keypoints: each view's 4th keypoint (refined by a glimpse of its own) is
    # trained onto where the calibrated camera sees the tool (forward kinematics), so that the loop
    # can correct a camera's calibration from the arm it sees (issue 35; LearnedController.recalibrated)
    tool_keypoint: bool = False
    # grasp head with a tool keypoint, on a store with rig draws (data.randomize camera_*): the
    # keypoints' targets are where each sample's *rendered* cameras see the cubes and the tool, and
    # the position is trained as the calibrated cameras see the cubes, so that the loop's
    # `--calibration tool` supplies the rig's error (issue 35; clfnet.models.grasp_loss.seen_targets)
    seen_cameras: bool = False
    # tool keypoint: in training its glimpse is cut around the tool's true image position plus this
    # much Gaussian jitter (input pixels, per axis), so that its locator learns to undo an error of
    # that size: the cubes' 1.5 px is their keypoints' error, the tool's keypoint is off by 3-4 px
    tool_jitter: float = 1.5
    # grasp head with keypoints: each cube glimpse's features are pooled to this many cells a side
    # (1: one average over the patch; 3: a 3x3 grid, so the yaw MLP sees where in the patch the
    # edges turn; issue 37: most of the recipe's estimate misses are the yaw's)
    glimpse_grid: int = 1
    # grasp head with keypoints: the side of each glimpse (input pixels, a multiple of 4: two
    # stride-2 convs make its feature map a quarter of it). The patch covers glimpse_pixels / the
    # input's side of the image: a larger input (data.augment_config.size) needs a larger glimpse
    # for the same field, at its finer pixels (issue 37: a cube is 5-7 pixels wide at 256)
    glimpse_pixels: int = GLIMPSE_PIXELS
    init: str = "auto"  # imagenet | none | auto (ImageNet weights where they are on disk, else random)
    weights_path: str | None = None

    def check(self, perception: str = "images") -> None:
        """Refuse a combination no network is built for (one line, naming the keys)."""
        if self.head not in HEADS:
            raise ValueError(f"model.head must be one of {', '.join(HEADS)}, got {self.head!r}")
        if self.pool not in POOLS:
            raise ValueError(f"model.pool must be one of {', '.join(POOLS)}, got {self.pool!r}")
        if self.head == "thesis" and (self.trunk_size is not None or self.refine):
            raise ValueError(
                "model.trunk_size and model.refine are for the grasp head's glimpses; the thesis head has "
                "none (set model.refine=false: the default is the grasp head's)"
            )
        if self.tool_keypoint and not (
            self.head == "grasp" and perception == "images" and self.pool == "spatial_softmax"
        ):
            raise ValueError(
                "model.tool_keypoint is a keypoint of the grasp head: it needs model.head grasp, "
                "model.pool spatial_softmax and images"
            )
        if not (isinstance(self.tool_jitter, int | float) and self.tool_jitter >= 0):
            raise ValueError(f"model.tool_jitter is in input pixels, 0 or more, got {self.tool_jitter!r}")
        if self.seen_cameras and not self.tool_keypoint:
            raise ValueError(
                "model.seen_cameras trains the head for the loop's correction from the tool: it needs "
                "model.tool_keypoint=true"
            )
        pixels = self.glimpse_pixels
        if not (isinstance(pixels, int) and pixels >= 8 and pixels % 4 == 0):
            raise ValueError(f"model.glimpse_pixels is a patch side, a multiple of 4 from 8, got {pixels!r}")
        side = pixels // 4  # the side of a glimpse's last feature map
        if not (isinstance(self.glimpse_grid, int) and 1 <= self.glimpse_grid <= side):
            raise ValueError(
                f"model.glimpse_grid is a number of cells a side, 1 to {side} (a {pixels}-pixel "
                f"glimpse's feature map is {side}x{side}), got {self.glimpse_grid!r}"
            )
        if (self.glimpse_grid > 1 or pixels != GLIMPSE_PIXELS) and not (
            self.head == "grasp" and perception == "images" and self.pool == "spatial_softmax"
        ):
            raise ValueError(
                "model.glimpse_grid and model.glimpse_pixels shape the grasp head's cube glimpses: "
                "they need model.head grasp, model.pool spatial_softmax and images"
            )
        if self.refine and not (perception == "images" and self.pool == "spatial_softmax"):
            raise ValueError(
                "model.refine moves keypoints: it needs model.pool spatial_softmax and images "
                "(set model.refine=false for another pool or the true state)"
            )
