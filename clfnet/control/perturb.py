"""The world a real lab has (issue 35): closed-loop episodes in a lab that differs from its config.

A :class:`Perturbation` is one factor at one severity. It lives in the scene and the episode, not
in the controller: the rendered cameras move while a network keeps the geometry it was trained
with, a cube slides while the controller looks, the images it is given are noisy or old. Every
draw (an axis, a direction, a sign) comes from the scene's own stream ``(seed, index, factor)``,
so every controller meets the same perturbed world in scene ``index``, and the draws are
recorded in the episode's row.

Two kinds of factor:

- ``image``: only what the cameras see changes (the pose, focal length and lighting of the
  rendered cameras, the images, the cubes' shade). The scene is drawn and simulated exactly as at
  nominal: a controller that reads the true state (the oracle) has the same outcomes, scene by
  scene, which checks the suite itself.
- ``physical``: the task changes (the table's height, the cubes' size, a moving cube, an old
  observation, noisy joint encoders). Table height and cube size draw the scene in that world
  (the start of the arm stays at its height above the table).

Severities are magnitudes in the factor's unit; each factor's defaults run from what a carefully
calibrated lab has to what a careless one has (``FACTORS``, ``clfnet robustness --list``).
"""

from __future__ import annotations

import dataclasses
import io
import math
import zlib
from collections import deque
from dataclasses import dataclass

import numpy as np

from clfnet.data.offplane import OffPlaneConfig
from clfnet.sim import lab
from clfnet.sim.scene import CUBE_COLOURS, SimConfig


@dataclass(frozen=True)
class Factor:
    name: str
    unit: str
    kind: str  # "image" or "physical"
    severities: tuple[float, ...]  # the defaults, calibrated lab first
    lowest: float  # the severities allowed: lowest <= s <= highest (s != 0 where zero is nominal)
    highest: float
    what: str  # what a severity does, and why the defaults

    def check(self, severity: float) -> None:
        if not (isinstance(severity, int | float) and math.isfinite(severity)):
            raise ValueError(f"factor {self.name}: severity {severity!r} is not a number")
        if not self.lowest <= severity <= self.highest:
            raise ValueError(
                f"factor {self.name}: severity {severity:g} {self.unit} is outside [{self.lowest:g}, {self.highest:g}]"
            )


FACTORS = {
    f.name: f
    for f in (
        Factor(
            "camera_pose",
            "deg",
            "image",
            (0.25, 0.5, 1.0, 2.0),
            0,
            10,
            "both cameras rotated together about the rig's centre, about an axis drawn per scene; a "
            "hand-eye calibration is good to about 0.25 deg, a bumped rig is off by 1-2",
        ),
        Factor(
            "camera_shift",
            "mm",
            "image",
            (2.0, 5.0, 10.0, 20.0),
            0,
            100,
            "both cameras moved together along a direction drawn per scene; a calibrated rig is within "
            "2 mm, a tripod moved and put back 1-2 cm",
        ),
        Factor(
            "camera_one",
            "deg",
            "image",
            (0.25, 0.5, 1.0, 2.0),
            0,
            10,
            "the right camera alone rotated about its centre, about an axis drawn per scene: the stereo "
            "pair's own miscalibration (a mono controller sees only the left camera)",
        ),
        Factor(
            "focal",
            "%",
            "image",
            (0.5, 1.0, 2.0, 5.0),
            0,
            30,
            "both cameras' focal length off by this fraction, the sign drawn per scene; intrinsic "
            "calibration is good to under 1%, a nominal datasheet value 2-5%",
        ),
        Factor(
            "table_height",
            "mm",
            "physical",
            (-20.0, -10.0, -5.0, 5.0, 10.0, 20.0),
            -50,
            50,
            "the table and the cubes on it this much higher (or lower) than the config says; a table "
            "measured by hand is within 5 mm, another table 1-2 cm",
        ),
        Factor(
            "blocks",
            "mm",
            "physical",
            (10.0, 20.0, 40.0),
            0,
            100,
            "every cube on a block of a height drawn per cube up to this (clfnet.data.offplane): cubes "
            "on a shelf, a tray or a box, each at its own height, where the plane prior has none",
        ),
        Factor(
            "stack",
            "cubes",
            "physical",
            (1.0, 2.0),
            1,
            2,
            "this many cubes stacked on another where the scene has two or more (2: a tower of three "
            "where three are present); the covered cube is no target",
        ),
        Factor(
            "lighting",
            "deg",
            "image",
            (15.0, 30.0, 60.0),
            0,
            90,
            "the light's direction turned by this angle about an axis drawn per scene (a lab lit "
            "from another window or lamp)",
        ),
        Factor(
            "light_intensity",
            "%",
            "image",
            (10.0, 20.0, 40.0),
            0,
            90,
            "the light's ambient and diffuse parts brighter or dimmer by this fraction, the sign drawn "
            "per scene: a lamp's output drifts by 10%, a lab by day or by night differs by 40",
        ),
        Factor(
            "light_colour",
            "%",
            "image",
            (5.0, 10.0, 25.0),
            0,
            50,
            "each colour channel of the light scaled by up to this fraction, drawn per channel and "
            "scene: one lamp's white against another's (warm or cool) differs by 10-25%",
        ),
        Factor(
            "distractors",
            "objects",
            "image",
            (1.0, 2.0, 4.0),
            1,
            8,
            "this many seen-only objects on the table, away from the cubes: the first a box of a "
            "colour near a present cube's (its hue turned a little), the rest cylinders and spheres "
            "of drawn colours (a cluttered bench)",
        ),
        Factor(
            "noise",
            "levels",
            "image",
            (2.0, 5.0, 10.0, 20.0),
            0,
            100,
            "Gaussian pixel noise of this standard deviation (of 255), each view and step its own; a "
            "good camera in good light has about 2, a dim lab 10-20",
        ),
        Factor(
            "blur",
            "px",
            "image",
            (0.5, 1.0, 2.0),
            0,
            10,
            "Gaussian blur of this standard deviation, per view (focus or motion blur)",
        ),
        Factor(
            "jpeg",
            "quality",
            "image",
            (90.0, 70.0, 50.0, 30.0),
            1,
            100,
            "each view JPEG-compressed at this quality (lower is worse): a camera streamed over a network",
        ),
        Factor(
            "cube_size",
            "%",
            "physical",
            (-10.0, -5.0, 5.0, 10.0),
            -30,
            30,
            "the cubes this much larger (or smaller) than the config's 5 cm; bought cubes differ by a few %",
        ),
        Factor(
            "cube_shade",
            "%",
            "image",
            (10.0, 20.0, 40.0),
            0,
            90,
            "each cube's colour brighter or darker by this fraction (the sign drawn per cube): another "
            "batch of paint, another light",
        ),
        Factor(
            "push",
            "cm",
            "physical",
            (2.0, 5.0, 10.0),
            0,
            30,
            "the target cube slid this far across the table, along a direction drawn per scene, when "
            "the tool has covered half its starting distance to it (someone moves the cube)",
        ),
        Factor(
            "slide",
            "cm/s",
            "physical",
            (1.0, 2.0, 5.0),
            0,
            30,
            "the target cube moves at this speed from the start, along a direction drawn per scene, "
            "until the workspace's edge (a conveyor)",
        ),
        Factor(
            "latency",
            "periods",
            "physical",
            (1.0, 2.0, 4.0),
            0,
            30,
            "the controller acts on the observation this many control periods (1/30 s) old: the "
            "camera-to-command delay of a real pipeline is 1-4",
        ),
        Factor(
            "encoder_noise",
            "rad",
            "physical",
            (0.001, 0.005, 0.01),
            0,
            0.1,
            "Gaussian noise of this standard deviation on each joint angle the controller is given; a "
            "UR5's encoders are far better than 0.001 rad, a worn or filtered arm worse",
        ),
    )
}
NOMINAL = "nominal"
#: How fast a pushed cube slides (m/s): the push of a hand.
PUSH_SPEED = 0.3
#: A moved cube stays this far (m) inside the workspace and from the other cubes' centres.
CLEARANCE = 0.06


@dataclass(frozen=True)
class Perturbation:
    """``factor`` (a name of :data:`FACTORS`, or ``nominal``) at ``severity`` (its unit).
    ``push_at``: the fraction of its starting distance to the target the tool has covered when a
    ``push`` comes."""

    factor: str = NOMINAL
    severity: float = 0.0
    push_at: float = 0.5

    def check(self) -> None:
        if self.factor == NOMINAL:
            if self.severity != 0:
                raise ValueError(f"the nominal world has no severity, got {self.severity!r}")
            return
        if self.factor not in FACTORS:
            raise ValueError(f"unknown factor {self.factor!r}; the factors: {', '.join(FACTORS)}")
        FACTORS[self.factor].check(self.severity)
        if self.factor in ("table_height", "cube_size", "blocks") and self.severity == 0:
            raise ValueError(f"factor {self.factor}: severity 0 is the nominal world; give --factor nominal")
        if self.factor in ("stack", "distractors") and self.severity != int(self.severity):
            unit = FACTORS[self.factor].unit
            raise ValueError(
                f"factor {self.factor}: severity {self.severity:g} is not a whole number of {unit}"
            )
        if not 0 < self.push_at < 1:
            raise ValueError(f"push_at must be within (0, 1), got {self.push_at!r}")

    @property
    def kind(self) -> str:
        return "nominal" if self.factor == NOMINAL else FACTORS[self.factor].kind

    @property
    def label(self) -> str:
        """``factor=severity`` (``push=5@0.3`` for a push at another time): a cell's folder name."""
        if self.factor == NOMINAL:
            return NOMINAL
        when = f"@{self.push_at:g}" if self.push_at != Perturbation.push_at else ""
        return f"{self.factor}={self.severity:g}{when}"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def rng(self, seed: int, index: int) -> np.random.Generator:
        """The draws of scene ``index``: its own stream, the same for every controller and severity."""
        return np.random.default_rng([seed, 3, index, zlib.crc32(self.factor.encode())])

    def world(self, sim: SimConfig) -> SimConfig:
        """The lab the episode is drawn and simulated in: the table or the cubes changed."""
        s = sim.scene
        if self.factor == "table_height":
            s = dataclasses.replace(s, table_top_z=s.table_top_z + self.severity / 1000)
        elif self.factor == "cube_size":
            s = dataclasses.replace(s, cube_size=s.cube_size * (1 + self.severity / 100))
        return dataclasses.replace(sim, scene=s)

    def off_plane(self, base: OffPlaneConfig) -> OffPlaneConfig:
        """Where the episode's cubes stand: on blocks or stacked for those factors, else ``base``."""
        if self.factor == "blocks":
            return OffPlaneConfig(p_block=1.0, block_mm=(0.0, float(self.severity)))
        if self.factor == "stack":
            return OffPlaneConfig(p_stack=1.0, stacked=int(self.severity))
        return base

    def disturbance(self, seed: int, index: int) -> Disturbance:
        return Disturbance(self, self.rng(seed, index))


class Disturbance:
    """What a perturbation does in one episode: ``stage`` changes the drawn scene before the first
    step (cameras, focal length, light, shades), ``move`` moves the target cube at each step
    (push, slide), ``observe`` turns each true observation into what the controller is given
    (image corruption, latency, encoder noise). ``record``: the draws, for the episode's row."""

    def __init__(self, perturbation: Perturbation, rng: np.random.Generator):
        self.p, self.rng = perturbation, rng
        self.record: dict = {"factor": perturbation.factor, "severity": perturbation.severity}
        self._history: deque = deque()
        self._motion: np.ndarray | None = None  # the target's step (m per control period) while it moves
        self._moves_left = 0

    def stage(self, scene, target: int, present: np.ndarray, config) -> None:
        """Called once the scenario is set, with the target cube (smallest true V at the start)."""
        f, s, rng = self.p.factor, self.p.severity, self.rng
        self.target, self.present, self.period = target, present, config.control_period
        if f in ("camera_pose", "camera_shift", "camera_one"):
            axis = lab.unit(rng)
            if f == "camera_pose":
                lab.turn_rig(scene, axis, s)
            elif f == "camera_shift":
                lab.shift_rig(scene, s / 1000 * axis)
            else:
                lab.turn_camera(scene, "right", axis, s)
            self.record["axis"] = axis.tolist()
        elif f == "focal":
            sign = float(rng.choice([-1.0, 1.0]))
            cam = scene.config.camera
            half = math.atan(math.tan(math.radians(cam.fov_deg) / 2) / (1 + sign * s / 100))
            scene.set_fov(math.degrees(2 * half))
            self.record["sign"] = sign
        elif f == "lighting":
            lab.turn_light(scene, lab.unit(rng), s)
            self.record["light_direction"] = list(scene.light_direction)
        elif f == "light_intensity":
            sign = float(rng.choice([-1.0, 1.0]))
            lab.scale_light(scene, 1 + sign * s / 100)
            self.record["sign"] = sign
        elif f == "light_colour":
            colour = np.clip(1 + rng.uniform(-s / 100, s / 100, size=3), 0, None)
            lab.colour_light(scene, colour)
            self.record["light_colour"] = colour.tolist()
        elif f == "distractors":
            self.record["distractors"] = self._distractors(scene, int(s))
        elif f == "cube_shade":
            signs = rng.choice([-1.0, 1.0], size=len(CUBE_COLOURS))
            lab.shade_cubes(scene, 1 + signs * s / 100)
            self.record["signs"] = signs.tolist()
        elif f in ("push", "slide"):
            self._direction = self._free_direction(scene)
            self.record["direction"] = self._direction.tolist()
            if f == "slide":
                self._motion, self._moves_left = self._direction * s / 100 * self.period, -1

    def _distractors(self, scene, n: int) -> list[dict]:
        """``n`` seen-only objects at free places of the workspace (away from the present cubes)."""
        ws, cubes = scene.config.scene, scene.cube_poses()
        size = ws.cube_size
        taken = [cubes[k, :2] for k in range(len(cubes)) if self.present[k]]
        placed = []
        for k in range(n):
            if k == 0:  # a colour near a present cube's: its hue turned a little
                near = list(CUBE_COLOURS.values())[int(self.rng.choice(np.flatnonzero(self.present)))]
                rgba, shape = (*np.roll(near[:3], 1) * 0.35 + np.asarray(near[:3]) * 0.65, 1.0), "box"
            else:
                rgba, shape = (
                    (*self.rng.uniform(0.2, 0.9, 3), 1.0),
                    str(self.rng.choice(["cylinder", "sphere"])),
                )
            for _ in range(100):
                xy = np.array([self.rng.uniform(*ws.workspace_x), self.rng.uniform(*ws.workspace_y)])
                if all(np.linalg.norm(xy - t) > CLEARANCE for t in taken):
                    break
            else:
                continue  # no room left on this table
            lab.add_distractor(scene, shape, size, rgba, xy.tolist(), ws.table_top_z)
            taken.append(xy)
            placed.append({"shape": shape, "rgba": [float(x) for x in rgba], "xy": xy.tolist()})
        return placed

    def _free_direction(self, scene) -> np.ndarray:
        """A direction (x, y) along which the target can move ``push`` cm (or slide a while) and stay
        on the workspace, clear of the other cubes: the first of the scene's draws that does."""
        cubes, ws = scene.cube_poses(), scene.config.scene
        reach = self.p.severity / 100 if self.p.factor == "push" else 0.05
        start = cubes[self.target, :2]
        for _ in range(100):
            d = lab.unit(self.rng, 2)
            end = start + reach * d
            inside = (
                ws.workspace_x[0] + CLEARANCE <= end[0] <= ws.workspace_x[1] - CLEARANCE
                and ws.workspace_y[0] + CLEARANCE <= end[1] <= ws.workspace_y[1] - CLEARANCE
            )
            others = [k for k in range(len(cubes)) if k != self.target and self.present[k]]
            clear = all(np.linalg.norm(end - cubes[k, :2]) > CLEARANCE for k in others)
            if inside and clear:
                return np.array([d[0], d[1], 0.0])
        return np.zeros(3)  # nowhere to go: the cube stays (recorded as direction 0)

    def move(self, scene, tool: np.ndarray, start_distance: float) -> None:
        """One control step of the target's motion; ``tool``: the tool point now (world m)."""
        if self.p.factor == "push" and self._motion is None:
            pose = scene.cube_poses()[self.target]
            if np.linalg.norm(tool - pose[:3]) <= (1 - self.p.push_at) * start_distance:
                steps = max(1, math.ceil(self.p.severity / 100 / (PUSH_SPEED * self.period)))
                self._motion, self._moves_left = self._direction * self.p.severity / 100 / steps, steps
                self.record["pushed_at_distance_m"] = float(np.linalg.norm(tool - pose[:3]))
        if self._motion is None or self._moves_left == 0:
            return
        pose = scene.cube_poses()[self.target]
        ws = scene.config.scene
        end = pose[:3] + self._motion
        if not (
            ws.workspace_x[0] <= end[0] <= ws.workspace_x[1]
            and ws.workspace_y[0] <= end[1] <= ws.workspace_y[1]
        ):
            self._moves_left = 0  # a slide stops at the workspace's edge
            return
        scene.client.resetBasePositionAndOrientation(
            scene.cubes[self.target], end.tolist(), pose[3:].tolist()
        )
        self._moves_left -= 1

    def observe(self, obs, still: bool = False):
        """What the controller is given for the true observation ``obs``; ``still``: of an arm held
        at rest (a calibration pose), which a latency does not change and which is kept out of
        the delayed observations."""
        f, s = self.p.factor, self.p.severity
        if f == "latency" and still:
            return obs
        if f == "latency":
            self._history.append(obs)
            while len(self._history) > int(s) + 1:
                self._history.popleft()
            return self._history[0]
        if f == "encoder_noise":
            return dataclasses.replace(obs, theta=obs.theta + self.rng.normal(0, s, size=6))
        if f in ("noise", "blur", "jpeg"):
            return dataclasses.replace(obs, images={k: self._corrupt(v) for k, v in obs.images.items()})
        return obs

    def _corrupt(self, image: np.ndarray) -> np.ndarray:
        f, s = self.p.factor, self.p.severity
        if f == "noise":
            return np.clip(image + self.rng.normal(0, s, image.shape), 0, 255).round().astype(np.uint8)
        if f == "blur":
            from scipy.ndimage import gaussian_filter

            return gaussian_filter(image, sigma=(s, s, 0), mode="nearest")
        from PIL import Image

        buffer = io.BytesIO()
        Image.fromarray(image).save(buffer, format="JPEG", quality=int(round(s)))
        return np.asarray(Image.open(buffer).convert("RGB"))
