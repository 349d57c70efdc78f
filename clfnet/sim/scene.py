"""The pybullet scene of the UR5 lab set-up (SPEC §5): robot, pedestal, table, cubes, stereo camera.

World frame = the robot's base frame (DH frame 0): z up, the arm works at negative x (UR's
convention: at zero angles and at the home pose the arm stretches along -x). The table top is
at ``table_top_z``, the floor at ``floor_z``; the stereo camera stands beyond the table at
negative x, looking back at the robot along +x, pitched down.

One :class:`Scene` owns one ``BulletClient`` in DIRECT mode: make one per process.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import asdict, dataclass, field

import numpy as np

from clfnet.sim.hull import convex_hull_area
from clfnet.sim.quiet import c_output_silenced
from clfnet.sim.robot import ARM_LINKS, GRIPPER, ur5_urdf

with c_output_silenced():  # its build time (stderr)
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

CUBE_COLOURS = {"red": (0.85, 0.1, 0.1, 1.0), "green": (0.1, 0.7, 0.15, 1.0), "blue": (0.1, 0.2, 0.85, 1.0)}
CUBE_NAMES = tuple(CUBE_COLOURS)
BLOCK_COLOUR = (0.55, 0.5, 0.44, 1.0)  # a block a cube stands on (clfnet.data.offplane)
#: Where absent cubes are parked: far below the floor, out of every view (pose x, y, z, qx, qy, qz, qw).
PARKED_POSE = (0.0, 0.0, -10.0, 0.0, 0.0, 0.0, 1.0)
#: The cameras of the stereo rig, and those a model of each mode sees (the one place that says so).
CAMERAS = ("left", "right")
VIEWS_OF_MODE = {"stereo": CAMERAS, "mono": ("left",)}


def views_of(mode: str) -> tuple[str, ...]:
    """The cameras a ``stereo`` or ``mono`` model sees; another mode is refused."""
    if mode not in VIEWS_OF_MODE:
        raise ValueError(f"mode must be 'stereo' or 'mono', got {mode!r}")
    return VIEWS_OF_MODE[mode]


@dataclass(frozen=True)
class SceneConfig:
    """Static layout, in metres in the world (= robot base) frame."""

    # The pedestal holds the base 0.1 m above the table: at table height the upper arm and the
    # forearm of the oracle's reaches hit the table (issue 5).
    table_top_z: float = -0.1
    table_x: tuple[float, float] = (-1.05, -0.16)
    table_y: tuple[float, float] = (-0.85, 0.85)
    floor_z: float = -0.75
    pedestal_radius: float = 0.09
    wall_x: float = 0.9  # a plain wall behind the robot
    cube_size: float = 0.05
    workspace_x: tuple[float, float] = (-0.65, -0.25)  # 0.4 m deep ...
    workspace_y: tuple[float, float] = (-0.55, 0.45)  # ... and 1.0 m wide, all of it reachable from above
    cube_mass: float = 0.1
    shadows: bool = False

    def check(self) -> None:
        (x0, x1), (y0, y1) = self.workspace_x, self.workspace_y
        if not (
            self.table_x[0] <= x0 < x1 <= self.table_x[1] and self.table_y[0] <= y0 < y1 <= self.table_y[1]
        ):
            raise ValueError(f"cube workspace x {self.workspace_x}, y {self.workspace_y} is not on the table")
        if min(abs(x0), abs(x1)) < self.pedestal_radius + self.cube_size:
            raise ValueError("cube workspace overlaps the robot pedestal")
        if self.cube_size <= 0 or self.cube_size > 2 * GRIPPER.max_half_opening:
            raise ValueError(f"cube_size {self.cube_size} m does not fit the gripper")
        if not self.floor_z < self.table_top_z:
            raise ValueError("the floor must lie below the table top")


@dataclass(frozen=True)
class CameraConfig:
    """The stereo pair: both cameras share orientation and intrinsics, offset along their x axis."""

    height_above_floor: float = 1.6
    distance: float = 1.7  # horizontal distance from the robot base, along -x
    lateral: float = -0.1  # y of the rig's centre
    pitch_deg: float = 21.0  # downwards
    baseline: float = 0.12
    fov_deg: float = 50.0  # vertical field of view
    width: int = 320
    height: int = 240
    near: float = 0.05
    far: float = 6.0

    def check(self, scene: SceneConfig) -> None:
        if self.width < 16 or self.height < 16:
            raise ValueError(f"camera resolution {self.width}x{self.height} is too small (16 px minimum)")
        if not 5 < self.fov_deg < 170:
            raise ValueError(f"camera fov_deg {self.fov_deg} must be within (5, 170)")
        if self.baseline <= 0:
            raise ValueError("camera baseline must be positive")
        if not 0 < self.near < self.far:
            raise ValueError("camera near and far planes must satisfy 0 < near < far")
        z = scene.floor_z + self.height_above_floor
        x = -self.distance
        on_table = scene.table_x[0] - 0.05 <= x <= scene.table_x[1] + 0.05
        if z <= scene.floor_z or (on_table and z <= scene.table_top_z + 0.05):
            raise ValueError(f"camera at x={x:.2f} m, z={z:.2f} m is inside the table or the floor")
        if x > -0.2:
            raise ValueError(f"camera distance {self.distance} m puts it at the robot")

    def intrinsics(self) -> np.ndarray:
        """Pinhole matrix K (pixels; u right, v down, origin at the top-left pixel corner)."""
        f = (self.height / 2) / math.tan(math.radians(self.fov_deg) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])

    def project(self, pose: np.ndarray, points) -> np.ndarray:
        """Pixel coordinates ``(n, 2)`` (u right, v down) of world points ``(n, 3)`` seen by this camera
        at the world-from-camera ``pose`` (4 x 4); NaN behind it."""
        local = (np.asarray(points, dtype=float) - pose[:3, 3]) @ pose[:3, :3]
        uv = (local @ self.intrinsics().T)[:, :2] / local[:, 2:]
        uv[local[:, 2] <= self.near] = np.nan
        return uv


@dataclass(frozen=True)
class RenderConfig:
    renderer: str = "tiny"  # "tiny" (TinyRenderer, CPU, deterministic) or "egl" (GPU plugin)
    light_direction: tuple[float, float, float] = (-1.0, -0.4, 2.0)

    def check(self) -> None:
        if self.renderer not in ("tiny", "egl"):
            raise ValueError(f"renderer must be 'tiny' or 'egl', got {self.renderer!r}")


@dataclass(frozen=True)
class SimConfig:
    scene: SceneConfig = field(default_factory=SceneConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def check(self) -> None:
        self.scene.check()
        self.camera.check(self.scene)
        self.render.check()

    def to_dict(self) -> dict:
        return asdict(self)


def camera_poses(scene: SceneConfig, camera: CameraConfig) -> dict[str, np.ndarray]:
    """World-from-camera poses (4 x 4) of the left and right cameras, in the computer-vision
    convention: x right, y down, z forward (optical axis)."""
    pitch = math.radians(camera.pitch_deg)
    forward = np.array([math.cos(pitch), 0.0, -math.sin(pitch)])  # towards the robot (+x), down
    right = np.array([0.0, -1.0, 0.0])  # looking along +x, the image's right is world -y
    down = np.cross(forward, right)
    centre = np.array([-camera.distance, camera.lateral, scene.floor_z + camera.height_above_floor])
    poses = {}
    for name, offset in zip(CAMERAS, (-camera.baseline / 2, camera.baseline / 2), strict=True):
        T = np.eye(4)
        T[:3, :3] = np.stack([right, down, forward], axis=1)
        T[:3, 3] = centre + offset * right
        poses[name] = T
    return poses


def _rgb(rgba, cam: CameraConfig, scale: int = 1) -> np.ndarray:
    shape = (cam.height // scale, cam.width // scale, 4)
    return np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(shape)[..., :3])


class Scene:
    """The simulated lab: one pybullet client with the robot, the table and three cubes."""

    def __init__(self, config: SimConfig | None = None):
        self.config = config or SimConfig()
        self.config.check()
        with c_output_silenced():  # argv[0]= (stdout)
            self.client = BulletClient(connection_mode=pybullet.DIRECT)
        self._egl = None
        if self.config.render.renderer == "egl":
            self._load_egl()
        c = self.client
        c.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        c.setGravity(0, 0, -9.81)
        self._build_room(self.config.scene)  # the bodies in a fixed order: pybullet's ids follow it
        self._load_robot(self.config.scene)
        self.cubes = [self._cube(rgba) for rgba in CUBE_COLOURS.values()]  # last: visibility relies on it
        self.blocks: list[int] = []  # what cubes off the table's plane stand on (set_blocks)
        self._self_pairs = self._non_adjacent_pairs()
        self._cameras = camera_poses(self.config.scene, self.config.camera)
        self._view = {name: self._view_matrix(T) for name, T in self._cameras.items()}
        cam = self.config.camera
        self._projection = c.computeProjectionMatrixFOV(
            cam.fov_deg, cam.width / cam.height, cam.near, cam.far
        )
        self.light_direction = self.config.render.light_direction
        self.light: dict = {}  # more of the light (lightColor, ...) where a perturbed lab sets it

    # --- building -------------------------------------------------------------------------
    def _build_room(self, s) -> None:
        """The floor, the table, the robot's pedestal and the wall behind the table."""
        c = self.client
        self.floor = self._box((0, 0, s.floor_z - 0.05), (6, 6, 0.1), (0.35, 0.35, 0.36, 1))
        tx, ty = s.table_x, s.table_y
        table_thickness = 0.04
        self.table = self._box(
            ((tx[0] + tx[1]) / 2, (ty[0] + ty[1]) / 2, s.table_top_z - table_thickness / 2),
            (tx[1] - tx[0], ty[1] - ty[0], table_thickness),
            (0.78, 0.76, 0.72, 1),
        )
        pedestal_height = -s.floor_z
        shape = c.createCollisionShape(c.GEOM_CYLINDER, radius=s.pedestal_radius, height=pedestal_height)
        visual = c.createVisualShape(
            c.GEOM_CYLINDER, radius=s.pedestal_radius, length=pedestal_height, rgbaColor=(0.3, 0.3, 0.32, 1)
        )
        self.pedestal = c.createMultiBody(0, shape, visual, (0, 0, s.floor_z / 2))
        self.wall = self._box((s.wall_x + 0.05, 0, s.floor_z + 1.5), (0.1, 6, 3), (0.9, 0.9, 0.88, 1))

    def _load_robot(self, s) -> None:
        """The UR5 with its gripper (``ur5_urdf``), its joint and link indices, on the pedestal."""
        c = self.client
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "ur5.urdf")
            with open(path, "w") as f:
                f.write(ur5_urdf())
            flags = (
                c.URDF_USE_INERTIA_FROM_FILE
                | c.URDF_USE_SELF_COLLISION
                | c.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
            )
            self.robot = c.loadURDF(path, (0, 0, 0), useFixedBase=True, flags=flags)
        self.joint_index = {
            c.getJointInfo(self.robot, j)[1].decode(): j for j in range(c.getNumJoints(self.robot))
        }
        self.link_index = {
            c.getJointInfo(self.robot, j)[12].decode(): j for j in range(c.getNumJoints(self.robot))
        }
        self.arm_joints = [self.link_index[name] for name in ARM_LINKS]
        self.finger_joints = [self.joint_index["finger_left_joint"], self.joint_index["finger_right_joint"]]
        self.tcp_link = self.link_index["tcp"]
        # The base is bolted to the pedestal and the shoulder turns on it: no contacts between them.
        # Left on, the shoulder's resting contact (1 mm deep) pushed the arm: under zero-velocity
        # commands the lift and wrist joints drifted at up to 0.4 rad/s (issue 5).
        for link in (-1, self.arm_joints[0]):
            c.setCollisionFilterPair(self.robot, self.pedestal, link, -1, 0)

    def _box(self, centre, size, rgba, mass=0.0):
        c = self.client
        half = [v / 2 for v in size]
        shape = c.createCollisionShape(c.GEOM_BOX, halfExtents=half)
        visual = c.createVisualShape(c.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
        return c.createMultiBody(mass, shape, visual, centre)

    def _cube(self, rgba):
        s = self.config.scene
        body = self._box(PARKED_POSE[:3], (s.cube_size,) * 3, rgba, mass=s.cube_mass)
        self.client.changeDynamics(body, -1, lateralFriction=1.0, spinningFriction=0.001, rollingFriction=0.0)
        return body

    def _load_egl(self):
        import importlib.util

        spec = importlib.util.find_spec("eglRenderer")  # shipped with pybullet's wheels
        if spec is None or spec.origin is None:
            raise RuntimeError("the pybullet EGL renderer plugin is not available; use renderer='tiny'")
        self._egl = self.client.loadPlugin(spec.origin, "_eglRendererPlugin")
        if self._egl < 0:
            raise RuntimeError("the pybullet EGL renderer plugin did not load here; use renderer='tiny'")

    def _non_adjacent_pairs(self) -> set[tuple[int, int]]:
        """Robot link pairs that can collide: neither is the other's parent, not both in the gripper."""
        c = self.client
        parent = {j: c.getJointInfo(self.robot, j)[16] for j in range(c.getNumJoints(self.robot))}
        links = [-1, *self.arm_joints, self.link_index["flange"], *self.finger_joints]
        gripper = {self.link_index["flange"], *self.finger_joints}
        gripper_mount = {self.link_index["wrist_3_link"]}  # the palm is bolted to it
        pairs = set()  # (a, b) with a < b: link indices ascend along `links`
        for i, a in enumerate(links):
            for b in links[i + 1 :]:
                if parent.get(b) == a or parent.get(a) == b:
                    continue
                if {a, b} <= gripper or (a in gripper_mount and b in gripper):
                    continue
                pairs.add((a, b))
        return pairs

    @staticmethod
    def _view_matrix(T: np.ndarray) -> list[float]:
        # OpenGL's camera looks along its -z with y up: flip our y (down) and z (forward).
        view = np.linalg.inv(T @ np.diag([1.0, -1.0, -1.0, 1.0]))
        return view.T.reshape(-1).tolist()  # column-major

    # --- state ----------------------------------------------------------------------------
    def set_joints(self, theta, half_opening: float | None = None) -> None:
        """Teleport the arm to ``theta`` (rad, 6) and the fingers to a half opening (m)."""
        c = self.client
        for j, t in zip(self.arm_joints, theta, strict=True):
            c.resetJointState(self.robot, j, float(t), 0.0)
        if half_opening is not None:
            for j in self.finger_joints:
                c.resetJointState(self.robot, j, float(half_opening), 0.0)

    def set_cubes(self, poses, present) -> None:
        """Place the cubes (``(3, 7)`` x, y, z, qx, qy, qz, qw) or park the absent ones."""
        c = self.client
        for body, pose, here in zip(self.cubes, poses, present, strict=True):
            pose = pose if here else PARKED_POSE
            c.resetBasePositionAndOrientation(body, pose[:3], pose[3:])
            c.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0))

    def set_blocks(self, cubes, blocks) -> None:
        """The blocks the cubes stand on: ``blocks (3, 2)`` per cube its block's height (m, 0: none)
        and yaw, under ``cubes (3, 7)``; static boxes of the cube's footprint (the last ones
        removed). ``blocks`` None: no block."""
        for body in self.blocks:
            self.client.removeBody(body)
        self.blocks, size = [], self.config.scene.cube_size
        for pose, (height, yaw) in zip(
            cubes, np.zeros((len(cubes), 2)) if blocks is None else blocks, strict=True
        ):
            if height > 0:
                centre = (pose[0], pose[1], pose[2] - size / 2 - height / 2)
                body = self._box(centre, (size, size, height), BLOCK_COLOUR)
                orientation = (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2))
                self.client.resetBasePositionAndOrientation(body, centre, orientation)
                self.blocks.append(body)

    def joint_angles(self) -> np.ndarray:
        """The arm's measured joint angles (rad, 6)."""
        return np.array([s[0] for s in self.client.getJointStates(self.robot, self.arm_joints)])

    def finger_openings(self) -> np.ndarray:
        """Each finger's measured distance from the tool axis (m, 2): the gripper's own encoders."""
        return np.array([s[0] for s in self.client.getJointStates(self.robot, self.finger_joints)])

    def cube_poses(self) -> np.ndarray:
        """The cubes' current poses ``(3, 7)`` (x, y, z, qx, qy, qz, qw)."""
        return np.array([sum(self.client.getBasePositionAndOrientation(b), ()) for b in self.cubes])

    # --- actuation (dynamic simulation) ---------------------------------------------------------
    def drive_arm(self, velocities, force: float = 500.0) -> None:
        """Command the arm's joint velocities (rad/s); each motor exerts at most ``force`` N m."""
        c = self.client
        c.setJointMotorControlArray(
            self.robot,
            self.arm_joints,
            c.VELOCITY_CONTROL,
            targetVelocities=[float(v) for v in velocities],
            forces=[force] * len(self.arm_joints),
        )

    def hold_arm(self, positions, force: float = 500.0) -> None:
        """Servo the arm to joint ``positions`` (rad)."""
        c = self.client
        c.setJointMotorControlArray(
            self.robot,
            self.arm_joints,
            c.POSITION_CONTROL,
            targetPositions=[float(p) for p in positions],
            forces=[force] * len(self.arm_joints),
        )

    def drive_fingers(self, half_opening: float, force: float) -> None:
        """Move both fingers towards ``half_opening`` (m from the tool axis), pushing at most ``force`` N."""
        c = self.client
        c.setJointMotorControlArray(
            self.robot,
            self.finger_joints,
            c.POSITION_CONTROL,
            targetPositions=[float(half_opening)] * 2,
            forces=[force] * 2,
        )

    def step(self, substeps: int = 1) -> None:
        for _ in range(substeps):
            self.client.stepSimulation()

    def tcp_pose(self) -> np.ndarray:
        """The tool link's frame (the URDF link frame, not its centre of mass) in the world."""
        state = self.client.getLinkState(self.robot, self.tcp_link, computeForwardKinematics=True)
        T = np.eye(4)
        T[:3, :3] = np.array(self.client.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        T[:3, 3] = state[4]
        return T

    # --- collision --------------------------------------------------------------------------
    def collisions(self) -> list[str]:
        """What the robot penetrates now: 'table', 'floor', 'wall', 'pedestal', 'block', 'cube:red', 'self:a-b'.

        One collision pass; contacts closer than 0 (penetration) count, touching does not.
        """
        c = self.client
        c.performCollisionDetection()
        names = {self.table: "table", self.floor: "floor", self.wall: "wall", self.pedestal: "pedestal"}
        names.update({body: f"cube:{name}" for name, body in zip(CUBE_NAMES, self.cubes, strict=True)})
        names.update({body: "block" for body in self.blocks})
        found = set()
        for pt in c.getContactPoints(bodyA=self.robot):
            other, link_a, link_b, distance = pt[2], pt[3], pt[4], pt[8]
            if distance >= 0:
                continue
            if other == self.robot:
                pair = (min(link_a, link_b), max(link_a, link_b))
                if pair in self._self_pairs:
                    found.add(f"self:{pair[0]}-{pair[1]}")
            elif other in names:
                found.add(names[other])
        return sorted(found)

    # --- cameras ------------------------------------------------------------------------------
    def render(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """RGB image ``(H, W, 3) uint8`` and the segmentation mask ``(H, W) int32`` (body ids)."""
        (rgba, seg), cam = self._camera_image(camera, segmentation=True), self.config.camera
        return _rgb(rgba, cam), np.asarray(seg, dtype=np.int32).reshape(cam.height, cam.width)

    def image(self, camera: str, scale: int = 1) -> np.ndarray:
        """The RGB image of :meth:`render` alone (the same pixels, not the mask's cost): the loop's.
        ``scale`` > 1 renders ``1/scale`` of the resolution (``scale**2`` times fewer pixels) and
        repeats each pixel ``scale`` times across and down: the camera's size, not the same image."""
        cam = self.config.camera
        if cam.width % scale or cam.height % scale:
            raise ValueError(f"render scale {scale} does not divide the {cam.width}x{cam.height} cameras")
        rgba = self._camera_image(camera, segmentation=False, scale=scale)[0]
        small = _rgb(rgba, cam, scale)
        return small if scale == 1 else small.repeat(scale, 0).repeat(scale, 1)

    def _camera_image(self, camera: str, segmentation: bool, scale: int = 1):
        cam, c = self.config.camera, self.client
        renderer = c.ER_TINY_RENDERER if self._egl is None else c.ER_BULLET_HARDWARE_OPENGL
        _, _, rgba, _, seg = c.getCameraImage(
            cam.width // scale,
            cam.height // scale,
            self._view[camera],
            self._projection,
            shadow=int(self.config.scene.shadows),
            lightDirection=self.light_direction,
            renderer=renderer,
            **self.light,
            flags=0 if segmentation else c.ER_NO_SEGMENTATION_MASK,
        )
        return rgba, seg

    def cube_silhouette_area(self, camera: str, pose) -> float:
        """Area (px) the whole cube would cover in the image, in or out of the frame, unoccluded.

        The silhouette of a convex body under perspective is the convex hull of its projected
        corners. Returns 0 for a cube behind the camera.
        """
        half = self.config.scene.cube_size / 2
        corners = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)])
        R = np.array(self.client.getMatrixFromQuaternion(pose[3:])).reshape(3, 3)
        uv = self.project(camera, corners @ R.T + np.asarray(pose[:3]))
        return 0.0 if np.isnan(uv).any() else convex_hull_area(uv)

    # --- a lab that differs from its config (clfnet.control.perturb) -----------------------------
    def move_camera(self, camera: str, T: np.ndarray) -> None:
        """Render ``camera`` from pose ``T`` (4 x 4) from now on; what was calibrated from the config stays."""
        self._cameras[camera] = np.asarray(T, dtype=float)
        self._view[camera] = self._view_matrix(self._cameras[camera])

    def set_fov(self, fov_deg: float) -> None:
        """Render both cameras with a vertical field of view of ``fov_deg`` (another focal length)."""
        cam = self.config.camera
        self._projection = self.client.computeProjectionMatrixFOV(
            fov_deg, cam.width / cam.height, cam.near, cam.far
        )

    def camera_pose(self, camera: str) -> np.ndarray:
        return self._cameras[camera].copy()  # world-from-camera (4 x 4), as it renders

    def project(self, camera: str, points) -> np.ndarray:
        """Pixel coordinates ``(n, 2)`` (u right, v down) of world points ``(n, 3)``; NaN behind the camera."""
        return self.config.camera.project(self._cameras[camera], points)

    def visibility(self, segmentation: dict[str, np.ndarray], poses, present) -> np.ndarray:
        """Per cube and camera, the fraction of the cube's silhouette seen: ``(3, len(cameras))``.

        Seen pixels come from the segmentation mask (occlusion by the arm, leaving the frame);
        absent cubes have 0.
        """
        out = np.zeros((len(self.cubes), len(segmentation)), dtype=np.float32)
        first, top = min(self.cubes), max(self.cubes) + 1
        for m, (name, seg) in enumerate(segmentation.items()):
            cube_pixels = seg[seg >= first]  # the cubes are the last bodies made: ids first..top-1
            counts = np.bincount(cube_pixels - first, minlength=top - first)
            for k, (body, pose, here) in enumerate(zip(self.cubes, poses, present, strict=True)):
                area = self.cube_silhouette_area(name, pose) if here else 0.0
                if area > 0:
                    out[k, m] = min(1.0, counts[body - first] / area)
        return out

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
