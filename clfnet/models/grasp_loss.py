"""The grasp head's training terms (SPEC §6, ``head: grasp``): the exact cLf of predicted cubes at
the Siamese rows, the direct pose term against the store's cubes, and, with ``tool_keypoint``,
the tool's image term. The network itself is :mod:`clfnet.models.grasp`."""

from __future__ import annotations

import torch
import torch.nn as nn

from clfnet.lyapunov import cube_clf
from clfnet.models.geometry import RAY_BOX, Cameras, GraspGeometry
from clfnet.models.grasp import TOOL_INSIDE, GraspPrediction, GraspRegressor
from clfnet.models.yaw import yaw_code, yaw_error_deg, yaw_from_code, yaw_of

#: ``tool_keypoint``: the tool's image error is measured in units of this many input pixels (about
#: a cube's width at 256 x 256, as the cubes' errors are measured in cube edges).
TOOL_UNIT_PIXELS = 8.0
#: Length (m) in whose units the pose term measures position errors: the cube's edge.
POSE_POSITION_UNIT = 0.05


def siamese_clf(
    joints: torch.Tensor,
    cubes: torch.Tensor,
    present: torch.Tensor,
    dtheta: float,
    *,
    position_scale: float,
    approach_scale: float,
) -> torch.Tensor:
    """The exact cLf of predicted cubes at the 7 Siamese rows: ``(B, 7, 7)`` as the thesis head's output.

    joints ``(B, 6)`` rad, cubes ``(B, 3, 7)``, present ``(B, 3)`` bool; the scales are the dataset's
    (``DatasetConfig.clf_scales``). Row 0 at theta, row i at
    ``theta + dtheta e_i``; column 0 is V, columns 1..6 dV/dtheta. Float64, outside autocast.
    """
    device_type = joints.device.type
    with torch.autocast(device_type, enabled=False):
        theta = joints.double()[:, None, :] + dtheta * torch.cat(
            [
                torch.zeros(1, 6, dtype=torch.float64, device=joints.device),
                torch.eye(6, dtype=torch.float64, device=joints.device),
            ]
        )
        r = cube_clf(
            theta,
            cubes.double()[:, None],
            present[:, None],
            position_scale=position_scale,
            approach_scale=approach_scale,
        )
        return torch.cat([r.V[..., None], r.dV], -1)


def cube_position_errors(pred: GraspPrediction, cubes: torch.Tensor, geometry: GraspGeometry) -> torch.Tensor:
    """Each cube's predicted table position's distance (m) to its true one: ``(B, 3)``."""
    g = geometry
    xy_true = g.table_xy(cubes)
    scale = torch.tensor([g.half_x, g.half_y], device=cubes.device, dtype=torch.float32)
    return ((pred.xy.float() - xy_true.float()) * scale).norm(dim=-1)


def ray_targets(cubes: torch.Tensor, geometry: GraspGeometry, views: int) -> torch.Tensor:
    """Where each view's ray through each cube's true centre meets the plane of resting cube
    centres: ``(B, views, 3, 2)``, normalised and limited as :meth:`GraspRegressor.table_points`
    gives them, i.e. the ray point of a keypoint exactly on the cube. A resting cube's is its own
    x, y in every view, computed as before cubes left the plane (bit for bit); a raised one's lies
    further along each camera's line of sight (issue 36), so the keypoint is asked to sit on the
    cube in the image, wherever the cube is."""
    g = geometry
    c = torch.tensor(g.camera_centres[:views], dtype=torch.float64, device=cubes.device)[:, None]  # (V, 1, 3)
    z = cubes[:, None, :, 2].double()  # (B, 1, n): a resting cube's is exactly g.cube_z (tested)
    beyond = (g.cube_z - z) / (z - c[..., 2])  # (B, V, n): exactly 0 for a resting cube
    shift = beyond[..., None] * (cubes[:, None, :, :2].double() - c[..., :2])  # (B, V, n, 2) m
    half = torch.tensor([g.half_x, g.half_y], dtype=torch.float64, device=cubes.device)
    xy = g.table_xy(cubes)
    xy = xy[:, None] + (shift / half).to(xy)
    return RAY_BOX * torch.tanh(xy.float() / RAY_BOX)


def seen_targets(
    model: GraspRegressor, cubes: torch.Tensor, cameras: Cameras
) -> tuple[torch.Tensor, torch.Tensor]:
    """``model.seen_cameras`` (issue 35): a sample rendered by ``cameras``, not the calibrated
    ones, asks each keypoint to sit on its cube in the image, wherever the rig put it. Returns
    the ray targets ``(B, V, 3, 2)``, where the calibrated cameras cast the pixels at which
    ``cameras`` see each cube's centre (as :func:`ray_targets`: a plain sample's are its own),
    and the rig's shift ``(B, 3, 2)`` of each cube's table position (normalised): the mean over
    the views of where ``cameras`` cast those pixels minus where the calibrated ones do. The
    head's position plus the shift is trained onto the true one, so that the head places the
    cubes as the calibrated cameras see them and the loop's correction of the rig from the tool
    (``--calibration tool``, :meth:`GraspRegressor.recast`) adds the shift back."""
    seen = model.image_points(cubes[..., :3], cameras)  # (B, V, 3, 2)
    calibrated = model.plane_points(seen)
    shift = (model.plane_points(seen, cameras=cameras) - calibrated).mean(1)
    return RAY_BOX * torch.tanh(calibrated.float() / RAY_BOX), shift


def pose_loss(
    pred: GraspPrediction,
    cubes: torch.Tensor,
    present: torch.Tensor,
    geometry: GraspGeometry,
    ray_true: torch.Tensor | None = None,
):
    """Per-sample direct pose term ``(B,)`` and its parts, against the store's ``cubes`` and ``present``.

    position: mean over present cubes of ``|xy error|^2`` in units of POSE_POSITION_UNIT (m);
    rays (with keypoints): the same for every view's ray point alone, averaged over the views, so
    that each keypoint sits on its cube's centre and the glimpse around it is centred (left to
    the MLP's correction, the red and green keypoints sat 5 px off and the yaw was not learned),
    against ``ray_true (B, V, 3, 2)`` where given (:func:`seen_targets`), else :func:`ray_targets`;
    refined (with ``refine``): the same for the refined points;
    yaw: mean over present cubes of the squared error of the yaw code; presence: mean BCE over
    the three cubes. Also the per-sample metrics ``position_error_m`` (mean over present cubes)
    and ``yaw_error_deg`` (modulo 90 degrees).
    """
    g = geometry
    scale = torch.tensor([g.half_x, g.half_y], device=cubes.device, dtype=torch.float32)
    error_m = cube_position_errors(pred, cubes, geometry)  # (B, 3)
    yaw_true = yaw_of(cubes[..., 3:]).float()
    code_true = yaw_code(yaw_true)
    weight = present.float()
    count = weight.sum(-1).clamp(min=1)
    position = ((error_m / POSE_POSITION_UNIT) ** 2 * weight).sum(-1) / count
    rays, refined = torch.zeros_like(position), torch.zeros_like(position)
    if pred.rays is not None:
        # Against the target as table_points limits it (a far cube's raw target would ask the
        # keypoint to sit further out than any ray point can, 3.5% at the workspace edge), and
        # along each view's ray through the cube's true centre (a cube off the plane).
        if ray_true is None:
            ray_true = ray_targets(cubes, g, pred.rays.shape[1])

        def ray_term(points):  # mean over views of the present cubes' squared error, in cube edges
            error_m = ((points.float() - ray_true) * scale).norm(dim=-1)  # (B, V, 3)
            return ((error_m / POSE_POSITION_UNIT) ** 2 * weight[:, None]).sum(-1).mean(-1) / count

        rays = ray_term(pred.rays)
        if pred.refined_rays is not None:  # the same for the refined points
            refined = ray_term(pred.refined_rays)
    yaw = (((pred.yaw_code.float() - code_true) ** 2).sum(-1) * weight).sum(-1) / count
    presence = nn.functional.binary_cross_entropy_with_logits(
        pred.logit.float(), weight, reduction="none"
    ).mean(-1)
    yaw_error = yaw_error_deg(yaw_from_code(pred.yaw_code.float()), yaw_true)
    return {
        "pose": position + rays + refined + yaw + presence,
        "pose_position": position,
        "pose_rays": rays,
        "pose_refined": refined,
        "pose_yaw": yaw,
        "pose_presence": presence,
        "position_error_m": (error_m * weight).sum(-1) / count,
        "yaw_error_deg": (yaw_error * weight).sum(-1) / count,
        "presence_accuracy": ((pred.logit > 0) == present).float().mean(-1),
    }


def tool_loss(pred: GraspPrediction, true: torch.Tensor, size: int) -> dict:
    """Per sample, the tool keypoints' term ``(B,)`` and their error: ``true (B, V, 2)`` is where
    the calibrated cameras see the tool (``GraspRegressor.image_points`` of forward kinematics),
    ``size`` the input's side in pixels. The term: the squared pixel error of the raw and the
    refined points in units of TOOL_UNIT_PIXELS, averaged over the views that see the tool inside
    the image; ``tool_error_px``: the refined points' mean error (pixels), 0 where no view does."""
    inside = (true.abs() < TOOL_INSIDE).all(-1).float()  # (B, V)
    count = inside.sum(-1).clamp(min=1)

    def pixels(points):
        return ((points.float() - true.float()) * (size / 2)).norm(dim=-1)  # (B, V)

    raw, refined = pixels(pred.tool_keypoints), pixels(pred.tool)
    term = (((raw / TOOL_UNIT_PIXELS) ** 2 + (refined / TOOL_UNIT_PIXELS) ** 2) * inside).sum(-1) / count
    return {"pose_tool": term, "tool_error_px": (refined * inside).sum(-1) / count}
