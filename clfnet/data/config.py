"""Dataset generation config: the one place for every default of SPEC §5.

A config and a seed determine a dataset exactly; the config is stored in the dataset's
attributes, and its hash identifies the dataset.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field

from clfnet.config import build
from clfnet.data.offplane import OffPlaneConfig
from clfnet.data.randomize import RandomizeConfig
from clfnet.kinematics import UR5_HOME
from clfnet.lyapunov import DEFAULT_APPROACH_SCALE, DEFAULT_POSITION_SCALE
from clfnet.sim.scene import CameraConfig, RenderConfig, SceneConfig, SimConfig


@dataclass(frozen=True)
class SamplingConfig:
    """How a sample is drawn (SPEC §5). Angles in rad, lengths in metres."""

    p_present: float = 0.7  # each cube is on the table with this probability (at least one is)
    cube_gap: float = 0.01  # minimum free space between two cubes' circumscribed circles
    sigma: float = 0.15  # radius |N(0, sigma)| for half the samples ...
    r_max: float = 0.6  # ... and U(0, r_max) for the other half
    roll: tuple[float, float] = (math.pi - 0.5, math.pi + 0.5)  # tool Euler angles, R = Rz Ry Rx
    pitch: tuple[float, float] = (-0.5, 0.5)
    yaw: tuple[float, float] = (-math.pi, math.pi)
    # Gripper open while reaching (m, each finger from the axis): fully open, a 140 mm gap; at 90 mm
    # the oracle's fingers often land on the cube and knock it over (issue 5).
    half_opening: float = 0.07
    ik_reference: tuple[float, ...] = UR5_HOME  # the IK branch nearest this configuration is used
    max_attempts: int = 100  # tool poses tried per cube layout before the layout is redrawn

    def check(self) -> None:
        if not 0 < self.p_present <= 1:
            raise ValueError(f"sampling.p_present must be in (0, 1], got {self.p_present}")
        if self.sigma <= 0 or self.r_max <= 0:
            raise ValueError("sampling.sigma and sampling.r_max must be positive")
        for name in ("roll", "pitch", "yaw"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"sampling.{name} range {lo}..{hi} is empty")
        if self.max_attempts < 1:
            raise ValueError("sampling.max_attempts must be at least 1")
        if len(self.ik_reference) != 6:
            raise ValueError("sampling.ik_reference must have 6 joint angles")


@dataclass(frozen=True)
class DatasetConfig:
    samples: int
    seed: int = 0
    sim: SimConfig = field(default_factory=SimConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    position_scale: float = DEFAULT_POSITION_SCALE  # lambda of SPEC §3, in metres
    approach_scale: float = DEFAULT_APPROACH_SCALE  # lambda_a: along the tool axis (clfnet.lyapunov)
    dtheta: float = 0.05  # step of the stored ``descriptors`` (rad); training's own step is loss.dtheta
    block_size: int = 0  # samples per shard and per unit of work; 0 picks one from the resolution
    randomize: RandomizeConfig = field(default_factory=RandomizeConfig)  # off unless a range is given
    off_plane: OffPlaneConfig = field(default_factory=OffPlaneConfig)  # cubes on blocks, stacked: off

    def check(self) -> None:
        if not isinstance(self.samples, int) or self.samples <= 0:
            raise ValueError(f"samples must be a positive integer, got {self.samples!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.block_size < 0:
            raise ValueError("block_size must be >= 0 (0 = automatic)")
        if not (self.position_scale > 0 and self.approach_scale > 0 and self.dtheta > 0):
            raise ValueError("position_scale, approach_scale and dtheta must be positive")
        self.sim.check()
        self.sampling.check()
        self.randomize.check()
        self.off_plane.check()

    @property
    def clf_scales(self) -> dict[str, float]:
        """The keyword arguments of :func:`clfnet.lyapunov.cube_clf` that shape this dataset's V."""
        return {"position_scale": self.position_scale, "approach_scale": self.approach_scale}

    @property
    def blocks(self) -> int:
        return -(-self.samples // self.block)

    @property
    def block(self) -> int:
        """Samples per block: the explicit ``block_size`` or about 128 MB of images per block."""
        if self.block_size:
            return self.block_size
        cam = self.sim.camera
        per_sample = 2 * cam.width * cam.height * 3
        block = 16
        while block < 256 and 2 * block * per_sample <= 128 * 2**20:
            block *= 2
        return block

    def to_dict(self) -> dict:
        """The config as plain values; ``randomize`` and ``off_plane`` only where they are on, so
        that a plain dataset's dict (and fingerprint) is what it was before they existed."""
        out = dataclasses.asdict(self)
        for name in ("randomize", "off_plane"):
            if not getattr(self, name).on:
                del out[name]
        return out

    def fingerprint(self) -> str:
        """SHA-256 of the canonical JSON of the config: equal configs give equal datasets."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @classmethod
    def from_dict(cls, data: dict) -> DatasetConfig:
        return build(cls, data)


__all__ = [
    "CameraConfig",
    "DatasetConfig",
    "OffPlaneConfig",
    "RenderConfig",
    "SamplingConfig",
    "SceneConfig",
    "SimConfig",
]
