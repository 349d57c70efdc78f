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
"""

from __future__ import annotations

import torch

from clfnet.kinematics import rotation_matrices


class Recalibration:
    """One episode's running correction of each of ``views`` cameras (module docstring)."""

    def __init__(self, views: int):
        self.views = views
        self.reset()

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
