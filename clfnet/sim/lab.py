"""A lab that differs from its config: the changes to a built :class:`~clfnet.sim.scene.Scene` that
the robustness suite (``clfnet.control.perturb``, one episode's world) and domain randomisation
(``clfnet.data.randomize``, one sample's) make. What the scene config says stays what a
controller is calibrated with; these change only what the cameras see and, for the table, where
it is. :func:`restore` puts a scene back to its config (a generator reuses one scene for many
samples)."""

from __future__ import annotations

import math

import numpy as np

from clfnet.sim.scene import CAMERAS, CUBE_COLOURS, camera_poses

#: pybullet's default ambient and diffuse coefficients, the base of a light's intensity.
AMBIENT, DIFFUSE = 0.6, 0.35
TABLE_THICKNESS = 0.04  # as Scene builds it


def rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    """Rodrigues: the rotation by ``degrees`` about the unit ``axis``."""
    a = math.radians(degrees)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def unit(rng: np.random.Generator, dims: int = 3) -> np.ndarray:
    """A direction drawn uniformly."""
    v = rng.normal(size=dims)
    return v / np.linalg.norm(v)


def turn_rig(scene, axis: np.ndarray, degrees: float) -> None:
    """Both cameras rotated together by ``degrees`` about ``axis`` through the rig's centre."""
    poses = {name: scene.camera_pose(name) for name in CAMERAS}
    centre = (poses["left"][:3, 3] + poses["right"][:3, 3]) / 2
    R = rotation(axis, degrees)
    for name, T in poses.items():
        T[:3, :3], T[:3, 3] = R @ T[:3, :3], centre + R @ (T[:3, 3] - centre)
        scene.move_camera(name, T)


def shift_rig(scene, offset: np.ndarray) -> None:
    """Both cameras moved by ``offset`` (world, m)."""
    for name in CAMERAS:
        T = scene.camera_pose(name)
        T[:3, 3] += offset
        scene.move_camera(name, T)


def turn_camera(scene, name: str, axis: np.ndarray, degrees: float) -> None:
    """One camera rotated about its own centre."""
    T = scene.camera_pose(name)
    T[:3, :3] = rotation(axis, degrees) @ T[:3, :3]
    scene.move_camera(name, T)


def turn_light(scene, towards: np.ndarray, degrees: float) -> None:
    """The light's direction turned by ``degrees`` about the axis at right angles to it and to
    ``towards`` (a direction drawn by the caller)."""
    light = np.asarray(scene.light_direction, dtype=float)
    axis = np.cross(light, towards)
    axis /= np.linalg.norm(axis)
    scene.light_direction = tuple((rotation(axis, degrees) @ light).tolist())


def scale_light(scene, scale: float) -> None:
    """The light's ambient and diffuse parts times ``scale`` (brighter above 1)."""
    scene.light = {**scene.light, "lightAmbientCoeff": AMBIENT * scale, "lightDiffuseCoeff": DIFFUSE * scale}


def colour_light(scene, rgb) -> None:
    scene.light = {**scene.light, "lightColor": [float(c) for c in rgb]}


def shade_cubes(scene, factors) -> None:
    """Each cube's colour (red, green, blue) times its factor, clipped to [0, 1]."""
    for body, rgba, factor in zip(scene.cubes, CUBE_COLOURS.values(), factors, strict=True):
        rgb = np.clip(np.asarray(rgba[:3]) * factor, 0, 1)
        scene.client.changeVisualShape(body, -1, rgbaColor=[*rgb.tolist(), rgba[3]])


def add_distractor(scene, shape: str, size: float, rgba, xy, table_top_z: float) -> int:
    """A seen-only object (``box``, ``cylinder`` or ``sphere`` of ``size`` m) resting on the table
    top at ``table_top_z`` at ``xy``: it is rendered but has no collision shape, so it changes
    what the cameras see and nothing the physics does. Returns its body id."""
    c, half = scene.client, size / 2
    if shape == "box":
        visual = c.createVisualShape(c.GEOM_BOX, halfExtents=[half] * 3, rgbaColor=list(rgba))
    elif shape == "cylinder":
        visual = c.createVisualShape(c.GEOM_CYLINDER, radius=half, length=size, rgbaColor=list(rgba))
    else:
        visual = c.createVisualShape(c.GEOM_SPHERE, radius=half, rgbaColor=list(rgba))
    return c.createMultiBody(baseMass=0, baseVisualShapeIndex=visual, basePosition=[*xy, table_top_z + half])


def set_table_top(scene, table_top_z: float) -> None:
    """The table moved so that its top is at ``table_top_z`` (the cubes are the caller's)."""
    s = scene.config.scene
    centre = (
        (s.table_x[0] + s.table_x[1]) / 2,
        (s.table_y[0] + s.table_y[1]) / 2,
        table_top_z - TABLE_THICKNESS / 2,
    )
    scene.client.resetBasePositionAndOrientation(scene.table, centre, (0, 0, 0, 1))


def restore(scene) -> None:
    """Cameras, light, cube colours and table as the scene config says (distractors are the caller's)."""
    for name, T in camera_poses(scene.config.scene, scene.config.camera).items():
        scene.move_camera(name, T)
    scene.set_fov(scene.config.camera.fov_deg)
    scene.light_direction, scene.light = scene.config.render.light_direction, {}
    shade_cubes(scene, np.ones(len(scene.cubes)))
    set_table_top(scene, scene.config.scene.table_top_z)
