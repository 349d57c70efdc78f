"""Domain randomisation (issue 35): each sample drawn in a lab that differs from the config.

``DatasetConfig.randomize`` gives, per factor, a range ``(low, high)`` from which each sample
draws its own value, uniformly; ``(0, 0)``, the default of every factor, leaves the lab as the
config says, and a dataset with no factor on is the one it was before this existed (its
fingerprint unchanged). The factors are those of the robustness suite that exist when a
dataset is made: the rig's pose, the table's height, the light, the cubes' shade, distractors
and pixel noise. The labels stay exact (the cLf of the true poses, the cubes where they really
are), and the scene config stays the calibration a model is trained with: a randomised store
teaches a network that the cameras, the table and the light are only nearly where it is told.

The draws of sample ``index`` come from their own stream ``(seed, 7, index)``, not the sample's,
so the cube layout and the tool pose are drawn as in the plain store (the table height aside,
which moves the cubes), and a randomised store is a pure function of (seed, index) like any
other. Each sample's draws are stored in the array ``randomization`` (columns
:data:`COLUMNS`, also in its attributes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from clfnet.sim import lab

#: Each factor's unit and the widest range allowed (a range must lie within it).
LIMITS = {
    "camera_deg": ("deg", 0.0, 10.0),  # the rig turned about an axis drawn per sample
    "camera_mm": ("mm", 0.0, 100.0),  # the rig moved along a direction drawn per sample
    "table_mm": ("mm", -50.0, 50.0),  # the table and its cubes this much higher
    "light_deg": ("deg", 0.0, 90.0),  # the light's direction turned
    "light_intensity": ("%", -90.0, 200.0),  # ambient and diffuse light scaled by 1 + x / 100
    "light_colour": ("%", -50.0, 50.0),  # each colour channel of the light scaled by 1 + x / 100
    "cube_shade": ("%", -90.0, 90.0),  # each cube's colour scaled by 1 + x / 100 (a draw per cube)
    "distractors": ("objects", 0.0, 8.0),  # seen-only objects on the table
    "noise": ("levels", 0.0, 50.0),  # Gaussian pixel noise of this standard deviation (of 255), per view
}
#: The columns of the store's ``randomization`` array, one row per sample.
COLUMNS = (
    *("camera_axis_x", "camera_axis_y", "camera_axis_z", "camera_deg"),
    *("camera_shift_x_mm", "camera_shift_y_mm", "camera_shift_z_mm"),
    "table_mm",
    *("light_x", "light_y", "light_z", "light_scale", "light_r", "light_g", "light_b"),
    *("shade_red", "shade_green", "shade_blue"),
    "distractors",
    *("noise_left", "noise_right"),
)
DISTRACTOR_SHAPES = ("box", "cylinder", "sphere")
#: A distractor stays this far (m) from every present cube's centre.
CLEARANCE = 0.06


@dataclass(frozen=True)
class RandomizeConfig:
    """Per factor of :data:`LIMITS`, the range ``(low, high)`` each sample draws from."""

    camera_deg: tuple[float, float] = (0.0, 0.0)
    camera_mm: tuple[float, float] = (0.0, 0.0)
    table_mm: tuple[float, float] = (0.0, 0.0)
    light_deg: tuple[float, float] = (0.0, 0.0)
    light_intensity: tuple[float, float] = (0.0, 0.0)
    light_colour: tuple[float, float] = (0.0, 0.0)
    cube_shade: tuple[float, float] = (0.0, 0.0)
    distractors: tuple[int, int] = (0, 0)
    noise: tuple[float, float] = (0.0, 0.0)

    def check(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            unit, lowest, highest = LIMITS[f.name]
            if len(value) != 2 or not all(isinstance(v, int | float) and math.isfinite(v) for v in value):
                raise ValueError(f"randomize.{f.name} must be a range [low, high] of numbers, got {value!r}")
            low, high = value
            if low > high:
                raise ValueError(f"randomize.{f.name} range {low:g}..{high:g} is empty")
            if low < lowest or high > highest:
                raise ValueError(
                    f"randomize.{f.name} range {low:g}..{high:g} {unit} is outside {lowest:g}..{highest:g}"
                )

    @property
    def on(self) -> bool:
        return any(v != 0 for f in fields(self) for v in getattr(self, f.name))

    def draw(self, seed: int, index: int, light_direction) -> np.ndarray:
        """Sample ``index``'s draws, a row of :data:`COLUMNS` (the light's direction after its turn
        from the config's ``light_direction``)."""
        rng = np.random.default_rng([seed, 7, index])

        def u(bounds):  # one draw from a range (a draw even where it is (0, 0): the stream stays aligned)
            return rng.uniform(*bounds)

        axis, degrees = lab.unit(rng), u(self.camera_deg)
        shift = lab.unit(rng) * u(self.camera_mm)
        table = u(self.table_mm)
        light = np.asarray(light_direction, dtype=float)
        turn = np.cross(light, lab.unit(rng))
        light = lab.rotation(turn / np.linalg.norm(turn), u(self.light_deg)) @ light
        scale = 1 + u(self.light_intensity) / 100
        colour = 1 + rng.uniform(*self.light_colour, size=3) / 100
        shades = 1 + rng.uniform(*self.cube_shade, size=3) / 100
        low, high = self.distractors
        count = int(rng.integers(low, high + 1))
        noise = rng.uniform(*self.noise, size=2)
        return np.array([*axis, degrees, *shift, table, *light, scale, *colour, *shades, count, *noise])


def row(draws: np.ndarray) -> dict:
    """A ``randomization`` row by column name."""
    return dict(zip(COLUMNS, draws.tolist(), strict=True))


class Randomizer:
    """Applies each sample's draws to a generator's scene, and takes them off again."""

    def __init__(self, config: RandomizeConfig, seed: int):
        self.config, self.seed = config, seed
        self._distractors: list[int] = []

    def table_top(self, scene, draws: np.ndarray) -> float:
        """Before the sample is drawn: the lab put back as the config says (nothing of the last
        sample left), then the table moved to its drawn height; its top's z."""
        self._clear(scene)
        lab.restore(scene)
        z = scene.config.scene.table_top_z + row(draws)["table_mm"] / 1000
        lab.set_table_top(scene, z)
        return z

    def stage(
        self, scene, draws: np.ndarray, cubes: np.ndarray, present: np.ndarray, index: int, table_top_z: float
    ) -> None:
        """Once the sample is drawn (``cubes``, ``present``, on the table at ``table_top_z``):
        cameras, light, shades, distractors."""
        r = row(draws)
        lab.turn_rig(
            scene, np.array([r["camera_axis_x"], r["camera_axis_y"], r["camera_axis_z"]]), r["camera_deg"]
        )
        lab.shift_rig(
            scene, np.array([r["camera_shift_x_mm"], r["camera_shift_y_mm"], r["camera_shift_z_mm"]]) / 1000
        )
        scene.light_direction = (r["light_x"], r["light_y"], r["light_z"])
        if r["light_scale"] != 1:
            lab.scale_light(scene, r["light_scale"])
        if (r["light_r"], r["light_g"], r["light_b"]) != (1, 1, 1):
            lab.colour_light(scene, np.clip([r["light_r"], r["light_g"], r["light_b"]], 0, None))
        lab.shade_cubes(scene, [r["shade_red"], r["shade_green"], r["shade_blue"]])
        self._place_distractors(scene, int(r["distractors"]), cubes, present, index, table_top_z)

    def _place_distractors(self, scene, count: int, cubes, present, index: int, z: float) -> None:
        rng = np.random.default_rng([self.seed, 8, index])
        ws = scene.config.scene
        taken = [cubes[k, :2] for k in range(len(cubes)) if present[k]]
        for _ in range(count):
            for _ in range(100):
                xy = np.array([rng.uniform(*ws.workspace_x), rng.uniform(*ws.workspace_y)])
                if all(np.linalg.norm(xy - t) > CLEARANCE for t in taken):
                    break
            else:
                return  # no room left on this table
            shape = str(rng.choice(DISTRACTOR_SHAPES))
            rgba = (*rng.uniform(0.1, 0.9, 3), 1.0)
            self._distractors.append(lab.add_distractor(scene, shape, ws.cube_size, rgba, xy.tolist(), z))
            taken.append(xy)

    def images(self, images: dict[str, np.ndarray], draws: np.ndarray, index: int) -> dict[str, np.ndarray]:
        """Each view with its drawn pixel noise (a stream of the sample's own)."""
        r = row(draws)
        rng = np.random.default_rng([self.seed, 9, index])
        out = {}
        for name in sorted(images):
            sigma = r[f"noise_{name}"]
            image = images[name]
            out[name] = (
                image
                if sigma == 0
                else np.clip(image + rng.normal(0, sigma, image.shape), 0, 255).round().astype(np.uint8)
            )
        return out

    def _clear(self, scene) -> None:
        for body in self._distractors:
            scene.client.removeBody(body)
        self._distractors = []
