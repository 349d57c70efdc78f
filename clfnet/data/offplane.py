"""Cubes off the table's plane (issue 36): cubes on raised blocks of drawn heights, and cubes
stacked on another cube.

Every scene clfnet drew before this put each cube's centre on one plane, ``table_top_z +
cube_size / 2``, and the grasp head's plane geometry relies on it. ``DatasetConfig.off_plane``
breaks that prior in the dataset and in the closed loop (``clfnet.control.scenes``): each present
cube stands on a block with probability ``p_block`` (a static box of the cube's footprint, turned
with it, of a height drawn from ``block_mm``), and a layout of two or more cubes has ``stacked``
of them on top of another cube with probability ``p_stack``. A table drawn higher or lower per
sample is ``randomize.table_mm`` (the dataset) and the robustness suite's ``table_height`` (the
loop). The labels stay exact: they are the cLf of the cubes' true poses, and a cube with another
on top of it is no target (:func:`clfnet.lyapunov.uncovered`).

The draws come from their own stream (:func:`stream`), so the cube layout is drawn as in a plain
scene, and a config with nothing on draws exactly the scenes it drew before (its fingerprint
unchanged: ``DatasetConfig.to_dict`` leaves ``off_plane`` out).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The tallest block allowed (mm). Higher, a cube next to a tall block could read as under it
#: (:func:`clfnet.lyapunov.uncovered`), and the arm's reach from above is checked only to here.
MAX_BLOCK_MM = 100.0
#: The streams of the off-plane draws: a dataset sample's (and the train scenario drawn from its
#: layout, ``clfnet.control.scenes``), and a held-out scenario's.
_STREAMS = {"sample": 10, "train": 10, "heldout": 11}


def stream(seed: int, index: int, kind: str = "sample") -> np.random.Generator:
    """The off-plane draws of sample or scenario ``index``: a stream no other draw uses."""
    return np.random.default_rng([seed, _STREAMS[kind], index])


@dataclass(frozen=True)
class OffPlaneConfig:
    """Where cubes stand off the table's plane; the default, everything 0, is the plain scene."""

    p_block: float = 0.0  # each present cube (not stacked) stands on a block with this probability
    block_mm: tuple[float, float] = (0.0, 0.0)  # ... whose height is drawn uniformly from this range
    p_stack: float = 0.0  # a layout of 2+ cubes has cubes stacked on another with this probability
    stacked: int = 1  # how many: 1 (a cube on a cube) or 2 (a tower of three where three are present)

    def check(self) -> None:
        for name in ("p_block", "p_stack"):
            p = getattr(self, name)
            if not (isinstance(p, int | float) and 0 <= p <= 1):
                raise ValueError(f"off_plane.{name} must be a probability in [0, 1], got {p!r}")
        if len(self.block_mm) != 2 or not all(
            isinstance(v, int | float) and math.isfinite(v) for v in self.block_mm
        ):
            raise ValueError(f"off_plane.block_mm must be a range [low, high] of mm, got {self.block_mm!r}")
        low, high = self.block_mm
        if low > high:
            raise ValueError(f"off_plane.block_mm range {low:g}..{high:g} is empty")
        if low < 0:
            raise ValueError(
                f"off_plane.block_mm range {low:g}..{high:g} mm puts a cube below the table: blocks are "
                f"0..{MAX_BLOCK_MM:g} mm high"
            )
        if high > MAX_BLOCK_MM:
            raise ValueError(
                f"off_plane.block_mm range {low:g}..{high:g} mm is above {MAX_BLOCK_MM:g} mm, the highest "
                "block allowed"
            )
        if self.p_block > 0 and high == 0:
            raise ValueError("off_plane.p_block is set but block_mm is 0..0: give the blocks a height")
        if self.stacked not in (1, 2):
            raise ValueError(f"off_plane.stacked must be 1 or 2 cubes, got {self.stacked!r}")

    @property
    def on(self) -> bool:
        return self.p_block > 0 or self.p_stack > 0

    def highest(self, cube_size: float) -> float:
        """How far (m) above the plane of resting cubes a cube's centre can be: a tower on a block."""
        block = self.block_mm[1] / 1000 if self.p_block > 0 else 0.0
        return block + (self.stacked * cube_size if self.p_stack > 0 else 0.0)

    def draw(
        self, rng: np.random.Generator, cubes: np.ndarray, present: np.ndarray, cube_size: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The layout ``cubes (3, 7)`` (resting on the table, as drawn) moved off the plane, and the
        blocks ``(3, 2)``: per cube, the height (m) of the block under it (0: none) and its yaw.

        Every draw is made whatever its outcome (a block height for every cube, the stack's draw
        for every layout), so a cube's block height does not depend on ``p_block``, ``p_stack`` or
        which cubes are present."""
        cubes, blocks = cubes.copy(), np.zeros((len(cubes), 2))
        on_block = rng.random(len(cubes)) < self.p_block
        heights = rng.uniform(*self.block_mm, size=len(cubes)) / 1000
        stack = rng.random() < self.p_stack
        order = np.flatnonzero(present)
        tops = order[1 : 1 + self.stacked] if stack and len(order) > 1 else order[:0]
        for k in order:
            if on_block[k] and k not in tops:
                blocks[k] = heights[k], _yaw(cubes[k, 3:])
                cubes[k, 2] += heights[k]
        for below, k in zip(order, tops, strict=False):  # each on the one before: a tower on the first
            cubes[k, :2] = cubes[order[0], :2]
            cubes[k, 2] = cubes[below, 2] + cube_size
        return cubes, blocks


def _yaw(quaternion) -> float:
    """The yaw of a cube resting upright (its quaternion a turn about z)."""
    return 2 * math.atan2(quaternion[2], quaternion[3])
