"""What the grasp head takes from the scene config (:class:`GraspGeometry`), the cameras it casts
rays from (:class:`Cameras`) and the limits on those rays: the exact, stated geometry that
:class:`clfnet.models.grasp.GraspRegressor` adds to what the network finds in the images."""

from __future__ import annotations

from typing import NamedTuple

import torch

#: The most a keypoint's ray may rise (its z direction component): rays above the horizon are
#: cut off there, so that a stray keypoint gives a far point, not an infinite one.
MIN_RAY_DESCENT = 0.05
#: Ray points are softly limited (tanh, so a far keypoint still learns where to go) to this many
#: workspace half-extents around the workspace centre.
RAY_BOX = 3.0


#: Where the loop's cube positions come from (``GraspRegressor.cube_poses``): the views' rays met
#: with the plane of resting cubes and corrected by the MLP (``plane``, what the head is trained
#: on), or the point closest to the views' refined rays, with no plane and no correction
#: (``triangulated``: stereo's own depth, issue 36), or the plane at the height the pair measures
#: (``fitted``: the table's, one for every cube; ``per-cube``: each cube's own, :mod:`clfnet.control.table`).
GEOMETRIES = ("plane", "triangulated", "fitted", "per-cube")
#: The geometries that cast the plane's rays at measured heights (``GraspRegressor.cube_poses``).
FITTED = ("fitted", "per-cube")
#: The heights (m, about the resting plane) a triangulated cube is kept between.
TRIANGULATED_Z = (-0.1, 0.3)


class GraspGeometry(NamedTuple):
    """What the head takes from the scene config: where the workspace is, how high cubes rest,
    and where the cameras are (world-from-camera rotations and centres, the pinhole inverse)."""

    centre_x: float
    centre_y: float
    half_x: float
    half_y: float
    cube_z: float  # z of a resting cube's centroid: table_top_z + cube_size / 2
    camera_rotations: tuple = ()  # per view (left, right): 3 x 3, row-major
    camera_centres: tuple = ()  # per view: (x, y, z)
    intrinsics_inverse: tuple = ()  # 3 x 3, row-major; pixels with the origin at the top-left corner
    image_size: tuple = ()  # stored (width, height) in pixels
    pad_rows: int = 0  # rows the input pipeline pads at the top and the bottom (clfnet.data.augment)

    def table_xy(self, cubes: torch.Tensor) -> torch.Tensor:
        """Cube poses ``(..., 7)`` -> their x, y ``(..., 2)`` in normalised workspace units."""
        x = (cubes[..., 0] - self.centre_x) / self.half_x
        return torch.stack([x, (cubes[..., 1] - self.centre_y) / self.half_y], -1)

    @classmethod
    def from_sim(cls, sim) -> GraspGeometry:
        import numpy as np

        from clfnet.data.augment import pad_rows
        from clfnet.sim.scene import camera_poses

        scene, camera = sim.scene, sim.camera
        (x0, x1), (y0, y1) = scene.workspace_x, scene.workspace_y
        poses = camera_poses(scene, camera)
        views = ("left", "right")
        return cls(
            (x0 + x1) / 2,
            (y0 + y1) / 2,
            (x1 - x0) / 2,
            (y1 - y0) / 2,
            scene.table_top_z + scene.cube_size / 2,
            tuple(tuple(poses[v][:3, :3].ravel().tolist()) for v in views),
            tuple(tuple(poses[v][:3, 3].tolist()) for v in views),
            tuple(np.linalg.inv(camera.intrinsics()).ravel().tolist()),
            (camera.width, camera.height),
            pad_rows(camera.height),
        )


class Cameras(NamedTuple):
    """Per sample, cameras other than the calibrated ones (:meth:`GraspRegressor.seen_cameras`):
    world-from-camera ``rotations (B, V, 3, 3)`` and ``centres (B, V, 3)``, float64."""

    rotations: torch.Tensor
    centres: torch.Tensor
