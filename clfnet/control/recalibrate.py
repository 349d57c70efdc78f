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
correction relative to the twin's (``HandEye(reference=...)``). A rotation cannot undo a focal
length that differs from the config's (it scales every ray's slope from the optical axis, so the
cubes near the image's edges move most); ``--calibration hand-eye-focal`` fits each camera's focal
ratio with its rotation (``HandEye(cameras=...)``: a search over the ratio, Kabsch at each), and
the cubes' ray directions are then mapped by the rotation after the stretch the ratio makes.
A shift of the rig is not fitted: seen from 1.4-1.8 m, poses 8-40 cm apart in height tell a
shift of a centimetre from a rotation only by the spread of their depths, and the rotation takes
up what they cannot tell.
"""

from __future__ import annotations

import math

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
#: The focal ratios (the camera's focal length over the config's) ``hand-eye-focal`` searches:
#: the robustness suite's ``focal`` factor reaches 30%.
FOCAL_RANGE = (0.6, 1.6)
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

    def __call__(self, omega: torch.Tensor, inside: torch.Tensor) -> None:
        """This step's rotation vectors ``(V, 3)`` and where they count ``(V,)``."""
        use = inside.double().cpu()
        self.total += omega.double().cpu() * use[:, None]
        self.count += use

    @property
    def corrections(self) -> torch.Tensor:
        """The rotations ``(V, 3, 3)`` to apply now (the identity for a view that has not yet seen the tool)."""
        return rotation_matrices(self.total / self.count.clamp(min=1)[:, None])

    @property
    def angles_deg(self) -> list[float]:
        """Each view's correction so far, in degrees (for the episode's row)."""
        mean = self.total / self.count.clamp(min=1)[:, None]
        return torch.rad2deg(mean.norm(dim=-1)).tolist()


class HandEye:
    """One episode's hand-eye calibration of each of ``views`` cameras (module docstring): the tool's
    seen and true rays are added at each calibration pose (:meth:`add`), and :attr:`corrections`
    is what they give, applied to the cubes' rays for the rest of the episode."""

    def __init__(
        self, views: int, reference: torch.Tensor | None = None, cameras: torch.Tensor | None = None
    ):
        """``reference (V, 3, 3)``: the same calibration in the simulated twin of the calibrated
        cameras (:meth:`clfnet.control.controllers.LearnedController.recalibrated`,
        ``hand-eye-twin``), whose correction is the head's own bias at these poses: the correction
        is then taken relative to it. ``cameras (V, 3, 3)``: the calibrated world-from-camera
        rotations; given, each camera's focal length is fitted with its rotation
        (``hand-eye-focal``: a focal length off by a fraction scales every ray's slope from the
        optical axis by it, which no rotation undoes)."""
        self.views, self.reference, self.cameras = views, reference, cameras
        self.reset()

    def fresh(self) -> HandEye:
        """A new calibration with the same reference (for another lane)."""
        return HandEye(self.views, self.reference, self.cameras)

    def reset(self) -> None:
        """Forget the calibration: the next episode calibrates again."""
        self.seen: list[torch.Tensor] = []  # per pose, (V, 3) unit rays; where a view did not see it, 0
        self.true: list[torch.Tensor] = []
        self._solved: tuple[torch.Tensor, torch.Tensor] | None = None

    def add(self, seen: torch.Tensor, true: torch.Tensor, inside: torch.Tensor) -> None:
        """One pose's unit rays ``(V, 3)`` of the tool as each view sees it and towards where it
        is, and where they count ``(V,)`` (:meth:`clfnet.models.grasp.GraspRegressor.tool_rays`)."""
        use = inside.double().cpu()[:, None]
        self.seen.append(seen.double().cpu() * use)
        self.true.append(true.double().cpu() * use)
        self._solved = None

    def _solve(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per view, the focal ratio ``(V,)`` (1 unless fitted) and the correction of the ray
        directions ``(V, 3, 3)``, after the reference's is undone."""
        if self._solved is None:
            identity = torch.eye(3, dtype=torch.float64).expand(self.views, 3, 3)
            scale = torch.ones(self.views, dtype=torch.float64)
            correction = identity
            if self.seen:
                seen, true = torch.stack(self.seen, 1), torch.stack(self.true, 1)  # (V, n, 3)
                enough = (seen != 0).any(-1).sum(1) >= MIN_POSES
                if self.cameras is not None:
                    scale = torch.where(enough, _focal_ratios(seen, true, self.cameras.double()), scale)
                stretch = self._stretch(scale)
                R = _kabsch(torch.einsum("vij,vnj->vni", stretch, seen), true)
                correction = torch.where(enough[:, None, None], R @ stretch, identity)
            if self.reference is not None:
                correction = correction @ torch.linalg.inv(self.reference.double())
            self._solved = scale, correction
        return self._solved

    def _stretch(self, scale: torch.Tensor) -> torch.Tensor:
        """Per view, the map ``(V, 3, 3)`` of a world ray direction cast through the config's focal
        length to the one through ``scale`` times it (the identity without ``cameras``)."""
        if self.cameras is None:
            return torch.eye(3, dtype=torch.float64).expand(self.views, 3, 3)
        C = self.cameras.double().cpu()
        inverse = torch.diag_embed(torch.stack([1 / scale, 1 / scale, torch.ones_like(scale)], -1))
        return C @ inverse @ C.mT

    @property
    def corrections(self) -> torch.Tensor:
        """Per view, the linear map ``(V, 3, 3)`` applied to the cubes' ray directions: the rotation
        that best turns the seen rays onto the true ones (Kabsch: from the SVD of their correlation,
        a proper rotation), after the focal ratio where it is fitted; the identity for a view that
        saw the tool at fewer than :data:`MIN_POSES` poses; after the reference's is undone."""
        return self._solve()[1]

    @property
    def angles_deg(self) -> list[float]:
        """Each view's correction as a rotation, in degrees (for the episode's row): the rotation
        factor of its polar decomposition (the correction itself where no focal ratio is fitted)."""
        U, _, Vh = torch.linalg.svd(self.corrections)
        R = U @ Vh
        cosine = ((torch.diagonal(R, dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
        return torch.rad2deg(torch.arccos(cosine)).tolist()

    @property
    def focal_ratios(self) -> list[float]:
        """Each view's fitted focal length over the config's (1 where it is not fitted)."""
        return self._solve()[0].tolist()


def _kabsch(seen: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Per view, the proper rotation ``(V, 3, 3)`` that best turns the rays ``seen (V, n, 3)`` onto
    ``true`` in the least-squares sense (zero rows do not count)."""
    U, _, Vh = torch.linalg.svd(seen.mT @ true)
    flip = torch.ones(seen.shape[0], 3, dtype=torch.float64)
    flip[:, 2] = torch.sign(torch.linalg.det(Vh.mT @ U.mT))
    return Vh.mT @ torch.diag_embed(flip) @ U.mT


def _focal_ratios(seen: torch.Tensor, true: torch.Tensor, cameras: torch.Tensor) -> torch.Tensor:
    """Per view, the focal ratio ``s`` (``FOCAL_RANGE``) whose rays, turned by their best rotation,
    fit the true ones best: a grid over log s, then golden sections about the grid's best point."""
    local = torch.einsum("vji,vnj->vni", cameras, seen)  # camera frame: x right, y down, z forward
    slope = local[..., :2] / local[..., 2:].clamp(min=1e-12)  # (V, n, 2): zero rows stay zero
    used = (seen != 0).any(-1, keepdim=True)

    def cost(log_s: torch.Tensor) -> torch.Tensor:  # (V,) -> (V,): the misfit after the best rotation
        rays = torch.cat([slope / log_s.exp()[:, None, None], torch.ones_like(slope[..., :1])], -1)
        rays = torch.nn.functional.normalize(rays, dim=-1) * used
        world = torch.einsum("vij,vnj->vni", cameras, rays)
        R = _kabsch(world, true)
        return ((torch.einsum("vij,vnj->vni", R, world) - true) ** 2).sum((1, 2))

    low, high = (math.log(s) for s in FOCAL_RANGE)
    grid = torch.linspace(low, high, 41, dtype=torch.float64)
    costs = torch.stack([cost(g.expand(len(seen))) for g in grid], 1)  # (V, 41)
    best = costs.argmin(1)
    step = grid[1] - grid[0]
    a, b = (grid[best] - step).clamp(min=low), (grid[best] + step).clamp(max=high)
    golden = (math.sqrt(5) - 1) / 2  # each step keeps one of its two probes: one cost a step
    c, d = b - golden * (b - a), a + golden * (b - a)
    fc, fd = cost(c), cost(d)
    for _ in range(60):
        left = fc < fd  # the minimum is in [a, d]: d becomes c's, a new c; else in [c, b]
        a, b = torch.where(left, a, c), torch.where(left, d, b)
        probe = torch.where(left, b - golden * (b - a), a + golden * (b - a))
        f = cost(probe)
        c, d, fc, fd = (
            torch.where(left, probe, d),
            torch.where(left, c, probe),
            torch.where(left, f, fd),
            torch.where(left, fc, f),
        )
    return ((a + b) / 2).exp()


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
