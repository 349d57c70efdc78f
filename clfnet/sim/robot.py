"""A UR5 URDF generated from the DH table of SPEC §2, with a two-finger parallel gripper.

Every revolute joint of the URDF sits exactly on a DH frame: joint i turns about z of DH frame
i-1, and its child link carries the constant part ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` of the DH
transform to the next joint. So the link frame pybullet reports for ``tcp`` is
``clfnet.kinematics.tcp_pose`` by construction (a test checks it to 1e-5).

Geometry is primitive (cylinders and boxes) and the gripper is a 2F-140-class parallel gripper:
a palm from the flange and two prismatic fingers (no ``<mimic>``: pybullet ignores it; the
controller drives both fingers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from clfnet.kinematics import TCP_OFFSET_M, UR5_A, UR5_ALPHA, UR5_D

#: Link masses (kg) of the real UR5, from UR's published dynamics parameters.
UR5_MASSES = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)
ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
ARM_LINKS = (
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)


@dataclass(frozen=True)
class GripperGeometry:
    """Dimensions (m) of the simulated parallel gripper, measured along the flange z axis."""

    palm_length: float = 0.145
    palm_radius: float = 0.042
    finger_length: float = 0.07  # along z; the fingertips end at the tool point
    finger_width: float = 0.03  # along x
    finger_thickness: float = 0.012  # along the closing direction y
    # Fingertips at the tool point: at a grasp frame (the cube centroid) they clear the table by
    # half a cube; tips further out hit the table more often on the oracle's approach (issue 5).
    finger_centre_z: float = TCP_OFFSET_M - 0.035
    max_half_opening: float = 0.07  # a 140 mm stroke
    finger_mass: float = 0.08
    palm_mass: float = 0.9


GRIPPER = GripperGeometry()

#: Lateral offsets (m, along each link's joint axis) of the real UR5's upper arm and forearm. The
#: DH table folds them into d4 (0.13585 - 0.1197 + 0.093 = 0.10915); the geometry keeps them, so
#: that, as on the real robot, the upper arm passes beside the base instead of through it.
BEAM_OFFSET = (0.0, 0.13585, 0.01615, 0.0, 0.0, 0.0)

_GREY = '<material name="grey"><color rgba="0.72 0.73 0.76 1"/></material>'
_DARK = '<material name="dark"><color rgba="0.22 0.24 0.28 1"/></material>'


def _inertial(mass: float, radius: float, length: float, xyz: str = "0 0 0") -> str:
    # A solid cylinder about its own axis; good enough for velocity-controlled joints.
    ixx = mass * (3 * radius**2 + length**2) / 12
    izz = mass * radius**2 / 2
    return (
        f'<inertial><origin xyz="{xyz}"/><mass value="{mass}"/>'
        f'<inertia ixx="{ixx:.6g}" iyy="{ixx:.6g}" izz="{izz:.6g}" ixy="0" ixz="0" iyz="0"/></inertial>'
    )


def _shape(geometry: str, xyz: str, rpy: str, material: str) -> str:
    origin = f'<origin xyz="{xyz}" rpy="{rpy}"/>'
    return (
        f"<visual>{origin}<geometry>{geometry}</geometry>"
        f'<material name="{material}"/></visual>'
        f"<collision>{origin}<geometry>{geometry}</geometry></collision>"
    )


def _cylinder_between(z0: float, z1: float, radius: float, along: str = "z", height: float = 0.0) -> str:
    """A cylinder from ``z0`` to ``z1`` along the link's z (or x, at height ``height`` in z)."""
    length = abs(z1 - z0)
    if length < 1e-6:
        return ""
    mid = (z0 + z1) / 2
    geometry = f'<cylinder radius="{radius}" length="{length:.6f}"/>'
    if along == "z":
        return _shape(geometry, f"0 0 {mid:.6f}", "0 0 0", "grey")
    return _shape(geometry, f"{mid:.6f} 0 {height:.6f}", f"0 {math.pi / 2:.6f} 0", "grey")


def _housing(radius: float, z0: float, z1: float) -> str:
    """A joint housing along the joint axis (the link's z) from ``z0`` to ``z1``."""
    length, mid = z1 - z0, (z0 + z1) / 2
    return _shape(f'<cylinder radius="{radius}" length="{length:.6f}"/>', f"0 0 {mid:.6f}", "0 0 0", "dark")


def ur5_urdf(gripper: GripperGeometry = GRIPPER) -> str:
    """The URDF text of the UR5 with gripper; links are named as in ARM_LINKS plus
    ``flange`` (with the palm), ``finger_left``, ``finger_right`` and ``tcp``."""
    parts = ['<?xml version="1.0"?>', '<robot name="clfnet_ur5">', _GREY, _DARK]
    parts.append(
        '<link name="base_link">'
        + _cylinder_between(0.0, 0.02, 0.075)
        + _inertial(4.0, 0.075, 0.02, "0 0 0.01")
        + "</link>"
    )
    parent, origin = _arm(parts)
    _gripper(parts, gripper, parent, origin)
    parts.append("</robot>")
    return "\n".join(parts)


def _arm(parts: list[str]) -> tuple[str, tuple[str, str]]:
    """The six links and revolute joints of the UR5 (its DH parameters), appended to ``parts``;
    the last link and the origin of what it carries."""
    # Radii of the joint housings and of the links that follow them.
    housing = (0.065, 0.065, 0.055, 0.045, 0.045, 0.045)
    limb = (0.06, 0.05, 0.04, 0.04, 0.04, 0.04)
    parent, origin = "base_link", ("0 0 0", "0 0 0")
    for i, (joint, link) in enumerate(zip(ARM_JOINTS, ARM_LINKS, strict=True)):
        d, a, alpha = UR5_D[i], UR5_A[i], UR5_ALPHA[i]
        # The link carries Tz(d) Tx(a): a column along its z up to d, then a beam along x at
        # z = d + its lateral offset; the housing at its joint spans from the parent's beam to its own.
        offset, previous = BEAM_OFFSET[i], BEAM_OFFSET[i - 1] if i in (2, 3) else 0.0
        body = ""
        if i > 0:
            body += _housing(
                housing[i], min(previous, offset) - housing[i], max(previous, offset) + housing[i]
            )
        start = housing[i] if i > 0 else 0.0
        body += _cylinder_between(start if d > 0 else 0.0, d, limb[i])
        body += _cylinder_between(0.0, a, limb[i], along="x", height=d + offset)
        length = max(abs(a), abs(d), 0.05)
        parts.append(f'<link name="{link}">{body}{_inertial(UR5_MASSES[i], limb[i], length)}</link>')
        parts.append(
            f'<joint name="{joint}" type="revolute"><parent link="{parent}"/><child link="{link}"/>'
            f'<origin xyz="{origin[0]}" rpy="{origin[1]}"/><axis xyz="0 0 1"/>'
            f'<limit lower="{-2 * math.pi:.6f}" upper="{2 * math.pi:.6f}" effort="150" velocity="3.15"/>'
            '<dynamics damping="0.0" friction="0.0"/></joint>'
        )
        parent, origin = link, (f"{a} 0 {d}", f"{alpha:.9f} 0 0")
    return parent, origin


def _gripper(parts: list[str], g: GripperGeometry, parent: str, origin: tuple[str, str]) -> None:
    """The palm on the flange, two prismatic fingers and the tool point, appended to ``parts``."""
    palm = _cylinder_between(0.0, g.palm_length, g.palm_radius)
    parts.append(f'<link name="flange">{palm}{_inertial(g.palm_mass, g.palm_radius, g.palm_length)}</link>')
    parts.append(
        f'<joint name="flange_fixed" type="fixed"><parent link="{parent}"/><child link="flange"/>'
        f'<origin xyz="{origin[0]}" rpy="{origin[1]}"/></joint>'
    )
    box = f'<box size="{g.finger_width} {g.finger_thickness} {g.finger_length}"/>'
    for side, sign in (("left", 1), ("right", -1)):
        # The joint value is the distance of the finger's inner face from the tool axis.
        body = _shape(box, f"0 {sign * g.finger_thickness / 2} 0", "0 0 0", "dark")
        parts.append(
            f'<link name="finger_{side}">{body}'
            f"{_inertial(g.finger_mass, g.finger_thickness, g.finger_length)}</link>"
        )
        parts.append(
            f'<joint name="finger_{side}_joint" type="prismatic"><parent link="flange"/>'
            f'<child link="finger_{side}"/><origin xyz="0 0 {g.finger_centre_z}"/>'
            f'<axis xyz="0 {sign} 0"/><limit lower="0" upper="{g.max_half_opening}" effort="140" velocity="0.15"/>'
            "</joint>"
        )
    parts.append(f'<link name="tcp">{_inertial(0.001, 0.001, 0.001)}</link>')
    parts.append(
        '<joint name="tcp_fixed" type="fixed"><parent link="flange"/><child link="tcp"/>'
        f'<origin xyz="0 0 {TCP_OFFSET_M}"/></joint>'
    )
