"""The table's height measured in the loop by the stereo pair (issue 36, ``--geometry fitted``).

The grasp head places each cube where its views' rays meet the plane of resting cubes that the
scene config describes. That plane is a strong prior where it is right (about 4 mm along the line
of sight, against 20 mm for the pair's own depth, ``clfnet depth``) and a wrong one where the
table is not at its configured height: 3 cm off moves every cube 5 cm along its line of sight,
and the loop drives to where no cube is (docs/results.md, issue 36). Triangulating the two views'
rays needs no plane but pays the pair's depth error on every cube at every step.

Both can be had: the table's height is one number per scene, the same for every cube and every
step, so the pair can measure it over the episode far better than it measures any one cube.
:class:`TableFit` keeps, per episode, each step's median over the cubes the head sees of their
triangulated heights above the configured plane, and takes the median of those over the steps so
far (a median: a cube the arm hides gives a stray keypoint now and then). The controller casts its
rays onto the plane at that height (``GraspRegressor.recast``) unless the measured offset is within
``tolerance`` of zero, where the config's plane is kept: a calibrated table is then exactly the
trained geometry, and a table off by more than the pair's error is found.

One table height is wrong for cubes that stand each at its own height (on blocks, on another
cube). ``--geometry per-cube`` keeps the same median for each cube over the steps it is seen and
casts that cube's rays at its own height where this differs from the table's by more than the
tolerance (:meth:`TableFit.cube_offsets`); the other cubes keep the table's.

The pair reads a calibrated table a few millimetres high (the head's triangulated cubes sit
towards the rig: ``clfnet depth`` prints the median over its validation split), and near the
tolerance that bias decides whether the trained plane is kept. ``bias`` (``--table-bias``) is
that reading, subtracted from every height.
"""

from __future__ import annotations

import statistics

import torch

from clfnet.models.geometry import TRIANGULATED_Z

#: How far (m) the measured table may be from the config's before the loop believes it: above
#: the spread of a calibrated table's measured height over scenes (docs/results.md, issue 36).
TABLE_TOLERANCE_M = 0.01


class TableFit:
    """One episode's measured height of the table above the config's (module docstring)."""

    def __init__(self, tolerance: float = TABLE_TOLERANCE_M, bias: float = 0.0):
        if not tolerance >= 0:
            raise ValueError(f"the table's tolerance is a distance >= 0 (m), got {tolerance!r}")
        if not abs(bias) <= tolerance:
            raise ValueError(f"the table's bias is a reading within its tolerance (m), got {bias!r}")
        self.tolerance, self.bias = tolerance, bias
        self.reset()

    def reset(self) -> None:
        """Forget the table: the next episode starts from the config's."""
        self.steps: list[float] = []
        self.cubes: dict[int, list[float]] = {}  # each cube's heights over the steps it was seen

    def __call__(self, heights: torch.Tensor, present: torch.Tensor) -> float:
        """This step's triangulated cube heights above the config's plane ``(n,)`` (m) and which
        cubes the head sees ``(n,)`` -> the table's offset to use now (m; 0 until a cube is seen),
        each height less :attr:`bias`."""
        present = present.cpu()
        seen = (heights.double().cpu()[present] - self.bias).clamp(*TRIANGULATED_Z)
        if len(seen):
            self.steps.append(float(seen.quantile(0.5)))  # two cubes: their mean (median is the lower)
        for j, height in zip(present.nonzero()[:, 0].tolist(), seen.tolist(), strict=True):
            self.cubes.setdefault(j, []).append(height)
        return self.offset

    @property
    def measured(self) -> float | None:
        """The median over the steps so far (m), None before any cube was seen."""
        return statistics.median(self.steps) if self.steps else None

    @property
    def offset(self) -> float:
        """What the loop uses: the measured offset, or 0 where it is within the tolerance."""
        m = self.measured
        return 0.0 if m is None or abs(m) <= self.tolerance else m

    def cube_offsets(self, n: int) -> torch.Tensor:
        """The offsets (m) of cubes ``0..n-1`` for ``--geometry per-cube``, ``(n,)``: a cube's own
        median height over the steps so far where it is more than ``tolerance`` from the table's
        (:attr:`offset`), else the table's (as for a cube never seen)."""
        table = self.offset
        own = [statistics.median(self.cubes[j]) if j in self.cubes else table for j in range(n)]
        return torch.tensor(
            [h if abs(h - table) > self.tolerance else table for h in own], dtype=torch.float64
        )
