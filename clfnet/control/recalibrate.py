"""A camera's calibration corrected in the loop from the arm it sees (issue 35, section 2).

The grasp head casts each cube's keypoint as a ray from the camera the scene config describes.
A camera that is pitched or turned by a degree from that calibration moves every ray by about
3 cm on the table, and the loop follows the wrong place (docs/results.md, the robustness suite).
But the arm is in every image, and forward kinematics says exactly where its tool is: a head
trained with ``model.tool_keypoint`` also finds the tool in each view, and the rotation that takes
the seen tool's ray to the ray towards the tool's true position is the camera's error, as far as
one point can tell (two of its three angles: a turn about the tool's own ray is invisible).

:class:`Recalibration` keeps, per view and episode, the running mean of that rotation over the
steps where the calibrated camera sees the tool inside the image (the error is a property of
the camera, not of the step: the mean averages the keypoint's noise out), and the controller
casts the cubes' rays again through the corrected cameras (``GraspRegressor.recast``). This is
the principle of image-based visual servoing, which tolerates calibration error because it
servoes on the target relative to the tool in the image: near the end of a reach, where the
last centimetres are decided, the tool and the cube are seen through nearly the same error.

:class:`HandEye` (``--calibration hand-eye``) is a lab's hand-eye calibration instead: before each
episode the arm is held at :data:`POSES` fixed poses (:func:`calibration_poses`: the tool spread
over the workspace and over heights the reach passes through), the head finds the tool in every
view at each, and each camera's rotation is solved once, over all of them, as the rotation that
best turns the seen rays onto the true ones (Kabsch's least squares: all three angles, since the
rays fan out), then kept for the whole episode. One point's correction follows the tool
keypoint's error at the pose the arm happens to be in; the solution over many poses averages it.
What it cannot average is the head's own bias at those poses; ``--calibration hand-eye-twin``
measures it once, in the simulated twin of the calibrated cameras, and takes the episode's
correction relative to the twin's (``HandEye(reference=...)``).
"""

from __future__ import annotations

import numpy as np
import torch

from clfnet.control.episode import EpisodeConfig
from clfnet.control.scenes import draw_tool_pose, in_view, upright
from clfnet.data.config import DatasetConfig
from clfnet.kinematics import UR5_HOME, nearest_ik, rotation_matrices
from clfnet.sim.scene import camera_poses

#: How many arm poses the hand-eye calibration looks at, and the heights (m above the table) of
#: their tool: from just above the cubes, where a reach ends, to the highest start.
POSES = 16
HEIGHTS = (0.08, 0.40)
#: A view that saw the tool at fewer poses than this keeps the config's calibration (fewer rays
#: leave its rotation to one or two noisy keypoints, or undetermined about a single ray).
MIN_POSES = 3
_POSE_STREAM = 7  # the poses' own random stream of a seed (the scenes use 1 and 2)


class Recalibration:
    """One episode's running correction of each of ``views`` cameras (module docstring)."""

    def __init__(self, views: int):
        self.views = views
        self.reset()

    def fresh(self) -> Recalibration:
        """A new correction (for another lane)."""
        return Recalibration(self.views)

    def reset(self) -> None:
        """Forget the correction: the next episode starts from the config's calibration."""
        self.total = torch.zeros(self.views, 3, dtype=torch.float64)
        self.count = torch.zeros(self.views, dtype=torch.float64)

    def __call__(self, omega: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        """This step's rotation vectors ``(V, 3)`` and where they count ``(V,)`` -> the
        corrections ``(V, 3, 3)`` to apply now (the identity for a view that has not yet seen the tool)."""
        use = inside.double().cpu()
        self.total += omega.double().cpu() * use[:, None]
        self.count += use
        return rotation_matrices(self.total / self.count.clamp(min=1)[:, None])

    @property
    def angles_deg(self) -> list[float]:
        """Each view's correction so far, in degrees (for the episode's row)."""
        mean = self.total / self.count.clamp(min=1)[:, None]
        return torch.rad2deg(mean.norm(dim=-1)).tolist()


class HandEye:
    """One episode's hand-eye calibration of each of ``views`` cameras (module docstring): the tool's
    seen and true rays are added at each calibration pose (:meth:`add`), and :attr:`rotations` is
    the correction they give, applied to the cubes' rays for the rest of the episode."""

    def __init__(self, views: int, reference: torch.Tensor | None = None):
        """``reference (V, 3, 3)``: the same calibration in the simulated twin of the calibrated
        cameras (:meth:`clfnet.control.controllers.LearnedController.recalibrated`,
        ``hand-eye-twin``), whose rotation is the head's own bias at these poses: the correction
        is then taken relative to it."""
        self.views, self.reference = views, reference
        self.reset()

    def fresh(self) -> HandEye:
        """A new calibration with the same reference (for another lane)."""
        return HandEye(self.views, self.reference)

    def reset(self) -> None:
        """Forget the calibration: the next episode calibrates again."""
        self.correlation = torch.zeros(self.views, 3, 3, dtype=torch.float64)  # sum of seen x true^T
        self.count = torch.zeros(self.views, dtype=torch.float64)
        self._rotations: torch.Tensor | None = None

    def add(self, seen: torch.Tensor, true: torch.Tensor, inside: torch.Tensor) -> None:
        """One pose's unit rays ``(V, 3)`` of the tool as each view sees it and towards where it
        is, and where they count ``(V,)`` (:meth:`clfnet.models.grasp.GraspRegressor.tool_rays`)."""
        use = inside.double().cpu()
        self.correlation += (
            use[:, None, None] * seen.double().cpu()[:, :, None] * true.double().cpu()[:, None]
        )
        self.count += use
        self._rotations = None

    @property
    def rotations(self) -> torch.Tensor:
        """Per view, the rotation ``(V, 3, 3)`` that best turns the seen rays onto the true ones
        (Kabsch: from the SVD of their correlation, a proper rotation); the identity for a view
        that saw the tool at fewer than :data:`MIN_POSES` poses; after the reference's is undone."""
        if self._rotations is None:
            U, _, Vh = torch.linalg.svd(self.correlation)
            R = Vh.mT @ U.mT
            flip = torch.ones(self.views, 3, dtype=torch.float64)
            flip[:, 2] = torch.sign(torch.linalg.det(R))
            R = Vh.mT @ torch.diag_embed(flip) @ U.mT
            identity = torch.eye(3, dtype=torch.float64).expand_as(R)
            self._rotations = torch.where((self.count >= MIN_POSES)[:, None, None], R, identity)
            if self.reference is not None:
                self._rotations = self._rotations @ self.reference.mT
        return self._rotations

    @property
    def angles_deg(self) -> list[float]:
        """Each view's correction, in degrees (for the episode's row)."""
        cosine = ((torch.diagonal(self.rotations, dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
        return torch.rad2deg(torch.arccos(cosine)).tolist()


def calibration_poses(
    dataset: DatasetConfig, config: EpisodeConfig | None = None, count: int = POSES, seed: int = 0
) -> np.ndarray:
    """``count`` arm configurations ``(count, 6)`` for the hand-eye calibration, the same for every
    episode of a scene: the tool over the workspace at :data:`HEIGHTS` above the table, turned as
    the dataset's samples turn it, the arm in the posture of the episodes' starts, and the tool
    point inside both calibrated cameras' images by ``config.start_border``. The arm is only held
    there to be seen (no physics runs), so no collision test is needed above the table."""
    config = config or EpisodeConfig()
    sim, sampling = dataset.sim, dataset.sampling
    scene, cam = sim.scene, sim.camera
    cameras = camera_poses(scene, cam).values()
    rng = np.random.default_rng([seed, _POSE_STREAM])
    out = []
    for _ in range(200 * count):
        H = draw_tool_pose(rng, scene, sampling, HEIGHTS)
        theta = nearest_ik(H[None], UR5_HOME)[0]
        if theta is None or not upright(theta, config):
            continue
        uv = np.concatenate([cam.project(T, H[None, :3, 3]) for T in cameras])
        if in_view(uv, cam, config.start_border):
            out.append(theta)
            if len(out) == count:
                return np.stack(out)
    raise ValueError(f"no {count} calibration poses with the tool in both cameras' view: check the workspace")
