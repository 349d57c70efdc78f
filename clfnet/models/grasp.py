"""clfnet's own head (SPEC §6, ``head: grasp``): predict where the cubes are, let the exact cLf do the rest.

The thesis's head has to learn forward kinematics, a relative pose and a minimum from raw
numbers, and does not learn them precisely enough to servo even from the true cube poses
(issue 11). This head predicts, for each of the three cubes (their colours are distinct, so
output slot j is always cube j), from the same features and the 72-number joint descriptor:

- a presence logit;
- its position on the table: x, y in units of the workspace's half extent about its centre.
  The cubes rest upright, so z is the scene's prior ``table_top_z + cube_size / 2``, not predicted;
- its yaw as ``(cos 4 psi, sin 4 psi)``: a cube and its four grasp frames look the same every
  90 degrees, so the yaw is only defined modulo 90 degrees and this code is continuous there.

V-hat and dV-hat are then :func:`clfnet.lyapunov.cube_clf` of the predicted poses at the measured
joint angles, in float64, differentiable, for every Siamese row: exact by construction, so the
Siamese term l_c only pays the curvature of V (as the exact labels do).

Where the cubes are, with ``pool="spatial_softmax"``: keypoints 0, 1, 2 of every view are the
red, green and blue cube's image positions, and each is cast as a ray from its camera (the
scene config's poses and intrinsics, a stated prior like the table height) onto the plane of
resting cube centroids; the views' points are averaged and the MLP adds a correction. The
network then only has to find each cube in the image; the geometry is exact. One image row is
about 2 cm of table depth at 160x120, so this matters: an MLP would have to learn the camera.
With ``pool="avg"`` there are no keypoints and the MLP predicts the position itself.
A cube's yaw and presence are local questions (which way do its faces turn, is it there at
all), and a cube is only 4-8 pixels wide, so with keypoints the head also looks *at* each
cube: a ``model.glimpse_pixels``-wide patch of the full-size input around the cube's keypoint in
every view (the ResNet itself may see a downsampled copy, ``trunk_size``) goes through a small
CNN shared by the cubes and the views, and an MLP turns the patches' features into the yaw code
and a correction of the presence logit.

Presence enters the min in two ways. In training the *true* mask is used (the labels are the
min over the present cubes; a predicted mask would make the loss jump when a logit crosses 0,
and the presence logit is trained by the pose term's BCE instead). In the loop the *predicted*
mask is used (logit > 0); if no logit is positive, the most likely cube is the target.

``perception="true_state"``: the head sees the true poses (``encoder.state_features``) and its
output is their encoding plus a learned residual whose last layer starts at zero, so before
any training it is the oracle exactly: a test of the machinery (pose decoding, yaw code, z
prior, presence, the batched cLf).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from clfnet.kinematics import rotation_matrices
from clfnet.models.config import GLIMPSE_PIXELS, ModelConfig
from clfnet.models.encoder import SpatialSoftmax
from clfnet.models.geometry import (
    FITTED,
    GEOMETRIES,
    MIN_RAY_DESCENT,
    RAY_BOX,
    TRIANGULATED_Z,
    Cameras,
    GraspGeometry,
)
from clfnet.models.regressor import Perceiving
from clfnet.models.yaw import yaw_code, yaw_from_code, yaw_of

NUM_CUBES = 3
OUTPUTS_PER_CUBE = 5  # presence logit, x, y, cos 4 psi, sin 4 psi (with keypoints: the first 3)
HIDDEN = (512, 512)
#: The presence logit the true-state encoding gives a present (+) or absent (-) cube.
STATE_LOGIT = 10.0
GLIMPSE_CHANNELS = 64
GLIMPSE_HIDDEN = 128
#: In training, a present cube's glimpses are cut around its true image position plus this much
#: Gaussian jitter (input pixels, per axis: about the keypoints' median error, 1.6 px at 256 x 256)
#: for a ``GLIMPSE_PIXELS`` glimpse; a larger ``model.glimpse_pixels`` (a larger input) scales it
#: with the glimpse, as the keypoints' error in input pixels scales with the input. See
#: GraspRegressor.forward.
GLIMPSE_JITTER_PIXELS = 1.5
#: ``refine``: the glimpse's own soft-argmax (SpatialSoftmax over a full-resolution score map of
#: the patch) moves each keypoint to where in its glimpse the cube's centre is.
LOCATOR_CHANNELS = 16
#: A view's tool point counts in the loss only where the calibrated camera sees the tool inside
#: this much of the image's half-extent (near the border the soft-argmax cannot reach it).
TOOL_INSIDE = 0.95


class GraspPrediction(NamedTuple):
    """Raw head outputs: ``logit (B, 3)``, ``xy (B, 3, 2)`` normalised, ``yaw_code (B, 3, 2)``;
    with keypoints also ``rays (B, V, 3, 2)``: each view's ray point alone, before the views are
    averaged and corrected (normalised like ``xy``), and the ``keypoints (B, V, 3, 2)`` in the
    input's [-1, 1]; with ``refine`` also the ``refined`` points and their ``refined_rays``, which
    then place ``xy``; with ``tool_keypoint`` also each view's tool point (:func:`tool_loss`)."""

    logit: torch.Tensor
    xy: torch.Tensor
    yaw_code: torch.Tensor
    rays: torch.Tensor | None = None
    keypoints: torch.Tensor | None = None
    refined: torch.Tensor | None = None
    refined_rays: torch.Tensor | None = None
    tool_keypoints: torch.Tensor | None = None  # with ``tool_keypoint``: (B, V, 2), as ``keypoints``
    tool: torch.Tensor | None = None  # ... and refined by the tool's glimpse


class GraspRegressor(Perceiving):
    """images ``(B, V, 3, H, W)`` + descriptor ``(B, 72)`` -> :class:`GraspPrediction`."""

    def __init__(
        self, config: ModelConfig, mode: str, perception: str, channels_last: bool, geometry: GraspGeometry
    ):
        """``geometry``: the scene the training data was drawn in (:meth:`GraspGeometry.from_sim`)."""
        super().__init__()
        width = self._perceive(config, mode, perception, channels_last)
        pool, refine = config.pool, config.refine
        self.geometry = geometry
        self.rays = perception == "images" and pool == "spatial_softmax"
        self.refine = refine
        self.tool_keypoint, self.tool_jitter = config.tool_keypoint, config.tool_jitter
        self.glimpse_pixels = config.glimpse_pixels
        # With keypoints the yaw is the glimpses' alone: the MLP gives presence and a position correction.
        self.outputs = 3 if self.rays else OUTPUTS_PER_CUBE
        self.head = nn.Sequential(
            nn.Linear(width, HIDDEN[0]),
            nn.ReLU(),
            nn.Linear(HIDDEN[0], HIDDEN[1]),
            nn.ReLU(),
            nn.Linear(HIDDEN[1], NUM_CUBES * self.outputs),
        )
        if perception == "true_state":  # the residual starts at zero: the oracle before training
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)
        if self.rays:
            self._build_glimpses(refine, config.glimpse_grid)
            if self.tool_keypoint:  # the tool's own locator: its glimpse looks nothing like a cube's
                self.tool_locator = _locator(1)
            self._register_cameras(geometry)
            with torch.no_grad():  # the MLP's position outputs start as a zero correction of the rays
                rows = self.head[-1].weight.view(NUM_CUBES, self.outputs, -1)
                rows[:, 1:3].zero_()
                self.head[-1].bias.view(NUM_CUBES, self.outputs)[:, 1:3].zero_()

    def _build_glimpses(self, refine: bool, grid: int) -> None:
        """Per cube: its patch in every view and which cube it is -> presence and yaw code (the
        patch's features pooled to ``grid`` x ``grid`` cells); with ``refine``, a score map of the
        patch at full resolution -> where the cube's centre is."""
        self.patch_net = nn.Sequential(
            nn.Conv2d(3, 32, 3, padding=1),
            nn.BatchNorm2d(32),
            nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.BatchNorm2d(64),
            nn.ReLU(),
            nn.Conv2d(64, GLIMPSE_CHANNELS, 3, stride=2, padding=1),
            nn.BatchNorm2d(GLIMPSE_CHANNELS),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(grid),
            nn.Flatten(),
        )
        self.glimpse = nn.Sequential(
            nn.Linear(self.views * GLIMPSE_CHANNELS * grid * grid + NUM_CUBES, GLIMPSE_HIDDEN),
            nn.ReLU(),
            nn.Linear(GLIMPSE_HIDDEN, GLIMPSE_HIDDEN),
            nn.ReLU(),
            nn.Linear(GLIMPSE_HIDDEN, 3),
        )
        if refine:
            self.locator = _locator(NUM_CUBES)

    def _register_cameras(self, g: GraspGeometry) -> None:
        """The views' cameras as buffers, in float64: exact geometry, kept out of any autocast or
        precision change."""
        f64 = torch.float64
        rotations = torch.tensor(g.camera_rotations[: self.views], dtype=f64).reshape(-1, 3, 3)
        self.register_buffer("camera_rotations", rotations)
        self.register_buffer("camera_centres", torch.tensor(g.camera_centres[: self.views], dtype=f64))
        inverse = torch.tensor(g.intrinsics_inverse, dtype=f64).reshape(3, 3)
        self.register_buffer("intrinsics_inverse", inverse)
        self.register_buffer("intrinsics", torch.linalg.inv(inverse), persistent=False)  # derived

    def seen_cameras(self, rig: torch.Tensor) -> Cameras:
        """The cameras a randomised sample was rendered with (issue 35, ``model.seen_cameras``):
        ``rig (B, 7)``, the store's draws ``camera_axis_x, _y, _z, camera_deg, camera_shift_x_mm,
        _y_mm, _z_mm`` (:data:`clfnet.data.randomize.COLUMNS`), applied to the calibrated cameras
        as :mod:`clfnet.sim.lab` moves the rendered ones: both turned about the rig's centre, then
        shifted. Float64."""
        rig = rig.double()
        turn = rotation_matrices(rig[:, :3] * torch.deg2rad(rig[:, 3:4]))  # (B, 3, 3)
        every = torch.tensor(self.geometry.camera_centres, dtype=rig.dtype, device=rig.device)
        centre = every.mean(0)  # the rig's: between the two cameras, whichever views the model has
        rotations = torch.einsum("bij,vjk->bvik", turn, self.camera_rotations)
        centres = centre + torch.einsum("bij,vj->bvi", turn, self.camera_centres - centre)
        return Cameras(rotations, centres + rig[:, None, 4:7] / 1000)

    def ray_directions(self, keypoints: torch.Tensor, cameras: Cameras | None = None) -> torch.Tensor:
        """Keypoints ``(B, V, n, 2)`` in [-1, 1] of the network input -> the world directions
        ``(B, V, n, 3)`` of their rays from the calibrated cameras, or from ``cameras`` (float64,
        not unit length)."""
        g = self.geometry
        width, height = g.image_size
        u = (keypoints[..., 0].double() + 1) / 2 * width
        v = (keypoints[..., 1].double() + 1) / 2 * (height + 2 * g.pad_rows) - g.pad_rows
        pixel = torch.stack([u, v, torch.ones_like(u)], -1)
        if cameras is not None:
            return torch.einsum("bvij,jk,bvnk->bvni", cameras.rotations, self.intrinsics_inverse, pixel)
        return torch.einsum("vij,jk,bvnk->bvni", self.camera_rotations, self.intrinsics_inverse, pixel)

    def table_points(
        self,
        keypoints: torch.Tensor,
        corrections: torch.Tensor | None = None,
        heights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Keypoints ``(B, V, n, 2)`` in [-1, 1] of the network input -> where their camera rays
        meet the plane of resting cube centroids: world ``(B, V, n, 2)`` x, y in normalised workspace
        units. ``corrections (B, V, 3, 3)``: each view's ray directions mapped by this first (a
        corrected calibration, :meth:`recast`: a rotation, with a focal ratio a linear map); ``heights (B,)``: the plane that far (m) above the config's,
        or ``(B, n)``: each cube's own."""
        return RAY_BOX * torch.tanh(self.plane_points(keypoints, corrections, heights) / RAY_BOX)

    def plane_points(
        self,
        keypoints: torch.Tensor,
        corrections: torch.Tensor | None = None,
        heights: torch.Tensor | None = None,
        cameras: Cameras | None = None,
    ) -> torch.Tensor:
        """:meth:`table_points` before the soft limit, and cast from the calibrated cameras or
        from ``cameras``."""
        g = self.geometry
        direction = self.ray_directions(keypoints, cameras)
        if cameras is None:
            c = self.camera_centres[None, :, None]  # (1, V, 1, 3)
        else:
            c = cameras.centres[:, :, None]  # (B, V, 1, 3)
        if corrections is not None:
            direction = torch.einsum("bvij,bvnj->bvni", corrections.double(), direction)
        descent = direction[..., 2].clamp(max=-MIN_RAY_DESCENT)
        plane = g.cube_z if heights is None else g.cube_z + _per_cube(heights.double())[:, None]
        t = (plane - c[..., 2]) / descent
        x = (c[..., 0] + t * direction[..., 0] - g.centre_x) / g.half_x
        y = (c[..., 1] + t * direction[..., 1] - g.centre_y) / g.half_y
        return torch.stack([x, y], -1)

    def triangulate(self, keypoints: torch.Tensor) -> torch.Tensor:
        """Keypoints ``(B, V, n, 2)`` of two or more views -> the world points ``(B, n, 3)`` closest
        to their rays from the calibrated cameras in the least-squares sense (for two views, the
        midpoint of the rays' common perpendicular): the cube's position from the pair alone, with
        no table-plane prior (issue 36). Float64."""
        if keypoints.shape[1] < 2:
            raise ValueError("triangulation needs two views; a mono model has one")
        d = self.ray_directions(keypoints)
        d = d / d.norm(dim=-1, keepdim=True)
        # Each ray's projector onto the plane normal to it: sum_v P_v x = sum_v P_v c_v.
        P = (
            torch.eye(3, dtype=d.dtype, device=d.device) - d[..., :, None] * d[..., None, :]
        )  # (B, V, n, 3, 3)
        A = P.sum(1)
        b = torch.einsum("bvnij,vj->bni", P, self.camera_centres)
        return torch.linalg.solve(A, b)

    def recast(
        self,
        pred: GraspPrediction,
        corrections: torch.Tensor | None = None,
        heights: torch.Tensor | None = None,
    ) -> GraspPrediction:
        """``pred`` with its table positions cast again along each view's rays mapped by
        ``corrections (B, V, 3, 3)`` and/or onto the plane ``heights (B,)`` m above the config's (or
        each cube onto its own, ``(B, n)``): the views' ray points are replaced, the MLP's
        correction kept."""
        placed = pred.refined if pred.refined is not None else pred.keypoints
        shift = self.table_points(placed, corrections, heights).mean(1) - self.table_points(placed).mean(1)
        return pred._replace(xy=(pred.xy.double() + shift).to(pred.xy.dtype))

    def tool_rays(
        self, tool: torch.Tensor, tcp: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per view, the unit ray of the tool the camera sees (``tool (B, V, 2)``, the refined tool
        keypoints) and the unit ray towards where forward kinematics puts it (``tcp (B, 3)``,
        world), both ``(B, V, 3)`` in the world frame from the calibrated camera, and whether that
        camera sees the tool inside the image ``(B, V)`` (elsewhere the keypoint is not trained)."""
        seen = self.ray_directions(tool[:, :, None])[:, :, 0]
        expected = tcp.double()[:, None] - self.camera_centres[None]
        inside = (self.image_points(tcp[:, None]).abs() < TOOL_INSIDE).all(-1)[:, :, 0]
        return seen / seen.norm(dim=-1, keepdim=True), expected / expected.norm(dim=-1, keepdim=True), inside

    def tool_rotations(self, tool: torch.Tensor, tcp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per view, the rotation (a rotation vector, rad, world frame) that takes the seen tool's
        ray to the true one (:meth:`tool_rays`): ``(B, V, 3)``, and where it means something ``(B, V)``."""
        a, b, inside = self.tool_rays(tool, tcp)
        cross = torch.linalg.cross(a, b)
        sine = cross.norm(dim=-1, keepdim=True)
        angle = torch.atan2(sine, (a * b).sum(-1, keepdim=True))
        return cross / sine.clamp(min=1e-12) * angle, inside

    def image_points(self, points: torch.Tensor, cameras: Cameras | None = None) -> torch.Tensor:
        """World points ``(B, n, 3)`` -> where each calibrated camera (or each of ``cameras``) sees
        them: ``(B, V, n, 2)`` in the network input's [-1, 1] (the inverse of :meth:`table_points`'s
        pixel mapping), clamped to the image. Points behind a camera are not handled: use it for
        points on the table."""
        g = self.geometry
        width, height = g.image_size
        if cameras is None:
            local = torch.einsum(
                "bvnj,vji->bvni",
                points.double()[:, None] - self.camera_centres[None, :, None],
                self.camera_rotations,
            )
        else:
            local = torch.einsum(
                "bvnj,bvji->bvni", points.double()[:, None] - cameras.centres[:, :, None], cameras.rotations
            )
        uvw = local @ self.intrinsics.T
        u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
        normalised = torch.stack(
            [u / width * 2 - 1, (v + g.pad_rows) / (height + 2 * g.pad_rows) * 2 - 1], -1
        )
        return normalised.clamp(-1, 1)

    def encode(self, cubes: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """The output ``(B, 15)`` that decodes to the poses ``cubes (B, 3, 7)`` and the mask ``present``."""
        g = self.geometry
        logit = torch.where(present, STATE_LOGIT, -STATE_LOGIT).to(cubes.dtype)
        code = yaw_code(yaw_of(cubes[..., 3:]))
        out = torch.cat([logit[..., None], g.table_xy(cubes), code], -1)
        absent = torch.tensor([-STATE_LOGIT, 0.0, 0.0, 1.0, 0.0], dtype=out.dtype, device=out.device)
        return torch.where(present[..., None], out, absent).flatten(1)

    def forward(
        self, images, descriptor: torch.Tensor, cubes=None, present=None, tool=None, cameras=None
    ) -> GraspPrediction:
        """``tool (B, 3)``: the tool point (world), in training with ``tool_keypoint`` (its glimpse is
        then cut around where the calibrated cameras see it, as the cubes' are). ``cameras``: in
        training with ``seen_cameras``, the cameras the images were rendered with (the glimpses are
        then cut where those see the cubes and the tool)."""
        feats = self.features(images, cubes, present)
        out = self.head(torch.cat([feats, descriptor.to(feats.dtype)], -1))
        if self.perception == "true_state":  # in float64, so that untrained it is the oracle to 1e-12
            out = out.double() + self.encode(cubes.double(), present)
        out = out.reshape(-1, NUM_CUBES, self.outputs)
        logit, xy = out[..., 0], out[..., 1:3]
        if not self.rays:
            return GraspPrediction(logit, xy, out[..., 3:5])
        keypoints = self.encoder.keypoints_of(feats, NUM_CUBES)  # (B, V, 3, 2)
        rays = self.table_points(keypoints)
        # The glimpses look where the keypoints are but do not move them (the ray term places them),
        # and the yaw is theirs alone: an MLP yaw output, driven by features that change from
        # sample to sample, was noise the glimpses had to cancel, and the yaw was not learned.
        centres = keypoints.detach()
        if self.training and cubes is not None:
            # Teacher forcing: a present cube's glimpses are cut around its true image position,
            # jittered by about the keypoints' error, so the yaw learns from the first step instead
            # of waiting for the keypoints to settle (in the loop, and in validation, the keypoints
            # are used). An absent cube's glimpse stays at its keypoint, as in the loop, so that
            # presence cannot be read off the glimpse's position. With ``refine`` the locator
            # learns to undo the jitter: where in its glimpse the cube's centre is.
            true = self.image_points(cubes[..., :3], cameras).to(centres.dtype)
            jitter_pixels = GLIMPSE_JITTER_PIXELS * self.glimpse_pixels / GLIMPSE_PIXELS
            jitter = torch.randn_like(true) * (2 * jitter_pixels / images.shape[-1])
            centres = torch.where(present[:, None, :, None], true + jitter, centres)
        patches = self.patches(images, centres)
        local = self.glimpse(self.glimpse_features(patches))  # (B, 3, 3)
        refined = refined_rays = None
        placed = rays
        if self.refine:
            refined = centres + self.locate(patches) * (self.glimpse_pixels / images.shape[-1])
            refined_rays = placed = self.table_points(refined)
        # The views' ray points, averaged, plus the MLP's correction; in float32 at least (a bf16
        # sum would round the position to about 1 mm).
        xy = xy.float() + placed.mean(1).float()
        pred = GraspPrediction(
            logit + local[..., 0], xy, local[..., 1:], rays, keypoints, refined, refined_rays
        )
        if not self.tool_keypoint:
            return pred
        tool_keypoints = self.encoder.keypoints_of(feats, NUM_CUBES + 1)[:, :, NUM_CUBES]  # (B, V, 2)
        centre = tool_keypoints.detach()
        if self.training and tool is not None:  # teacher forcing, as for the cubes
            true = self.image_points(tool[:, None], cameras).to(centre.dtype)[:, :, 0]
            centre = true + torch.randn_like(true) * (2 * self.tool_jitter / images.shape[-1])
        patches = self.patches(images, centre[:, :, None])  # (B, V, 1, 3, P, P)
        b, v = patches.shape[:2]
        located = self.tool_locator(patches.flatten(0, 2).float()).reshape(b, v, 3)[..., :2]
        refined_tool = centre + located * (self.glimpse_pixels / images.shape[-1])
        return pred._replace(tool_keypoints=tool_keypoints, tool=refined_tool)

    def patches(self, images: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """Per view and cube, the ``model.glimpse_pixels``-wide patch of the full-size input around its
        centre: images ``(B, V, 3, S, S)``, centres ``(B, V, 3, 2)`` in [-1, 1] -> ``(B, V, 3, 3, P, P)``."""
        b, v, n, _ = centres.shape
        size, side = images.shape[-1], self.glimpse_pixels
        step = torch.arange(side, device=images.device, dtype=images.dtype)
        offsets = (step - (side - 1) / 2) * (2 / size)  # pixel spacing in [-1, 1] units
        grid_y, grid_x = torch.meshgrid(offsets, offsets, indexing="ij")
        grid = centres.reshape(b * v, n, 1, 1, 2).to(images.dtype) + torch.stack([grid_x, grid_y], -1)
        grid = grid.reshape(b * v, n * side, side, 2)  # (B V, n P, P, 2)
        patches = F.grid_sample(
            images.flatten(0, 1), grid, mode="bilinear", padding_mode="zeros", align_corners=False
        )  # (B V, 3, n P, P)
        patches = patches.reshape(b * v, 3, n, side, side).transpose(1, 2)
        return patches.reshape(b, v, n, 3, side, side)

    def glimpse_features(self, patches: torch.Tensor) -> torch.Tensor:
        """Per cube, the features of its patch in each view and its one-hot identity: ``(B, 3, V C + 3)``."""
        b, v, n = patches.shape[:3]
        feats = self.patch_net(patches.flatten(0, 2))  # (B V n, C)
        feats = feats.reshape(b, v, n, -1).permute(0, 2, 1, 3).flatten(2)  # (B, n, V C)
        identity = torch.eye(n, dtype=feats.dtype, device=feats.device).expand(b, n, n)
        return torch.cat([feats, identity], -1)

    def locate(self, patches: torch.Tensor) -> torch.Tensor:
        """Where in each patch its cube's centre is: ``(B, V, 3, 2)`` in the patch's [-1, 1] (the
        soft-argmax of cube j's score map, for the patch of cube j)."""
        b, v, n = patches.shape[:3]
        out = self.locator(patches.flatten(0, 2).float()).reshape(b, v, n, 3, NUM_CUBES)  # x, y, peak
        own = torch.arange(n, device=patches.device)
        return out[:, :, own, :2, own].permute(1, 2, 0, 3)  # (n, B, V, 2) -> (B, V, n, 2)

    def cube_poses(
        self,
        pred: GraspPrediction,
        yaw_gradient: bool = True,
        positions: str = "plane",
        heights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicted cube poses ``(B, 3, 7)`` float64, world frame, upright. ``positions``: the
        geometry they come from (:data:`GEOMETRIES`); the :data:`FITTED` ones need ``heights``, the
        table's ``(B,)`` or each cube's ``(B, 3)`` (m above the config's), and ``pred`` already
        recast onto them (:meth:`recast`).
        ``yaw_gradient=False``: no gradient flows back from the poses into the yaw code."""
        g = self.geometry
        code = pred.yaw_code if yaw_gradient else pred.yaw_code.detach()
        half_yaw = yaw_from_code(code.double()) / 2
        if (positions in FITTED) != (heights is not None):
            raise ValueError(f"cube_poses: heights go with positions in {FITTED}, and only with them")
        if positions in ("plane", *FITTED):
            xy = pred.xy.double()
            x = g.centre_x + g.half_x * xy[..., 0]
            y = g.centre_y + g.half_y * xy[..., 1]
            z = torch.zeros_like(x) + g.cube_z + (0 if heights is None else _per_cube(heights.to(x)))
        elif positions == "triangulated":
            placed = pred.refined if pred.refined is not None else pred.keypoints
            if placed is None:
                raise ValueError(
                    "geometry triangulated needs the keypoints of a grasp head with spatial_softmax"
                )
            x, y, z = self.triangulate(placed).unbind(-1)
            # A stray keypoint (an absent cube's) can put the rays' closest point anywhere: into the
            # box the plane's points have, and between the heights a cube can be at.
            x = x.clamp(g.centre_x - RAY_BOX * g.half_x, g.centre_x + RAY_BOX * g.half_x)
            y = y.clamp(g.centre_y - RAY_BOX * g.half_y, g.centre_y + RAY_BOX * g.half_y)
            z = z.clamp(g.cube_z + TRIANGULATED_Z[0], g.cube_z + TRIANGULATED_Z[1])
        else:
            raise ValueError(f"geometry must be one of {', '.join(GEOMETRIES)}, got {positions!r}")
        zero = torch.zeros_like(x)
        return torch.stack([x, y, z, zero, zero, torch.sin(half_yaw), torch.cos(half_yaw)], -1)


def _per_cube(heights: torch.Tensor) -> torch.Tensor:
    """Heights ``(B,)``, one plane for every cube, or ``(B, n)``, each cube's: ``(B, 1 or n)``."""
    return heights[:, None] if heights.dim() == 1 else heights


def _locator(points: int) -> nn.Sequential:
    """A score map of a glimpse at full resolution -> the soft-argmax of each of ``points``
    channels, ``(N, 3 points)``: x, y in the patch's [-1, 1] and a peak."""
    locator = nn.Sequential(
        nn.Conv2d(3, LOCATOR_CHANNELS, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(LOCATOR_CHANNELS, LOCATOR_CHANNELS, 3, padding=1),
        nn.ReLU(),
        SpatialSoftmax(LOCATOR_CHANNELS, points),
    )
    # Uniform scores at the start: the expectation is the patch's centre, no move.
    nn.init.zeros_(locator[-1].scores.weight)
    nn.init.zeros_(locator[-1].scores.bias)
    return locator


def predicted_present(logit: torch.Tensor) -> torch.Tensor:
    """The loop's mask ``(B, 3)``: logit > 0, or the most likely cube where none is."""
    mask = logit > 0
    best = torch.nn.functional.one_hot(logit.argmax(-1), logit.shape[-1]).bool()
    return mask | (best & ~mask.any(-1, keepdim=True))  # logic, not a bool where: ONNX Runtime has none
