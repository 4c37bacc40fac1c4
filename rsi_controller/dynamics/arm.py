"""The KR 20 R1820-2 E as data: the arm YAML -> typed links, joints and fixed frames.

One description feeds two outputs: the reference URDF in ``models/`` (for viewers
and other tools) and the Pinocchio cell model built in code (``model.py``). Both
turn the YAML's principal inertias into full tensors with :func:`link_inertia_tensor`,
so they cannot disagree about the inertia.

Joint convention (verified in ``tests/test_dynamics_kinematics.py``): every joint is
revolute about the local z axis of its child frame and the joint angle equals the
KRC axis angle A1..A6 in radians, with KUKA's zero (arm stretched horizontally
along the base x axis) and KUKA's directions. The YAML bakes KUKA's direction of
A1 into joint_1's origin: ``origin_rpy [-pi, 0, 0]`` turns link_1's z axis to point
DOWN, so a positive A1 turns the arm clockwise seen from above (from +x towards
-y) for a floor-mounted robot - the same as KUKA's own A1, whose positive sense is
about the downward vertical.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import yaml
from numpy.typing import NDArray

from rsi_controller import defaults
from rsi_controller.config import Payload
from rsi_controller.errors import RsiControllerError

Vec3 = tuple[float, float, float]

ARM_JOINTS = tuple(f"joint_{i}" for i in range(1, 7))
ARM_LINKS = ("base_link", *(f"link_{i}" for i in range(1, 7)))
ARM_FIXED_FRAMES = ("flange", "tool0")


class ArmModelError(RsiControllerError, ValueError):
    """The arm description file is missing data or holds values the model cannot use."""


@dataclass(frozen=True)
class ArmLink:
    name: str
    mass: float  # kg
    com_xyz: Vec3  # m, link frame
    inertia_rpy: Vec3  # rad, principal axes relative to the link frame (URDF rpy)
    inertia_diag: Vec3  # kg m^2, principal moments about the com

    def inertia_tensor(self) -> NDArray[np.float64]:
        """3x3 inertia about the com, in link axes."""
        return link_inertia_tensor(self.inertia_rpy, self.inertia_diag)


@dataclass(frozen=True)
class ArmJoint:
    name: str
    parent: str
    child: str
    origin_xyz: Vec3
    origin_rpy: Vec3
    lower: float  # rad
    upper: float
    velocity: float  # rad/s
    acceleration: float  # rad/s^2
    effort: float  # N m


@dataclass(frozen=True)
class ArmFixedFrame:
    name: str
    parent: str
    origin_xyz: Vec3
    origin_rpy: Vec3


@dataclass(frozen=True)
class ArmDescription:
    """A 6-axis serial arm: base_link, link_1..6 in chain order, flange and tool0."""

    source: Path
    links: tuple[ArmLink, ...]  # base_link first
    joints: tuple[ArmJoint, ...]  # joint_1..joint_6
    fixed_frames: tuple[ArmFixedFrame, ...]

    def link(self, name: str) -> ArmLink:
        for link in self.links:
            if link.name == name:
                return link
        raise ArmModelError(f"{self.source}: no link {name!r}")

    def fixed_frame(self, name: str) -> ArmFixedFrame:
        for frame in self.fixed_frames:
            if frame.name == name:
                return frame
        raise ArmModelError(f"{self.source}: no fixed frame {name!r}")

    @property
    def total_mass(self) -> float:
        return sum(link.mass for link in self.links)


def rpy_matrix(rpy: Vec3 | NDArray[np.float64]) -> NDArray[np.float64]:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def link_inertia_tensor(inertia_rpy: Vec3, inertia_diag: Vec3) -> NDArray[np.float64]:
    """Full tensor in link axes from principal moments in a frame rotated by inertia_rpy."""
    rot = rpy_matrix(inertia_rpy)
    tensor = rot @ np.diag(inertia_diag) @ rot.T
    return 0.5 * (tensor + tensor.T)


def _vec3(value: object, where: str) -> Vec3:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ArmModelError(f"{where}: must be a list of 3 numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ArmModelError(f"{where}: must be a list of 3 finite numbers, got {value!r}")
        out.append(float(v))
    return (out[0], out[1], out[2])


def _number(entry: dict[str, object], key: str, where: str, positive: bool = False) -> float:
    value = entry.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ArmModelError(f"{where}.{key}: must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ArmModelError(f"{where}.{key}: must be > 0, got {value!r}")
    return float(value)


def _mapping(data: object, key: str, where: str) -> dict[str, object]:
    value = data.get(key) if isinstance(data, dict) else None
    if not isinstance(value, dict):
        raise ArmModelError(f"{where}: missing mapping {key!r}")
    return value


def load_arm(path: str | Path) -> ArmDescription:
    """Read and check the arm YAML (``models/kr20_r1820_2_e.yaml`` layout)."""
    source = Path(path)
    try:
        # libyaml's safe loader where PyYAML has it: every model built reads this file.
        loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
        data = yaml.load(source.read_text(encoding="utf-8"), Loader=loader)
    except (OSError, UnicodeDecodeError) as exc:
        raise ArmModelError(f"{source}: cannot read: {exc}") from None
    except yaml.YAMLError as exc:
        raise ArmModelError(f"{source}: not valid YAML: {exc}") from None
    links_in = _mapping(data, "links", str(source))
    joints_in = _mapping(data, "joints", str(source))
    frames_in = _mapping(data, "fixed_frames", str(source))

    links = []
    for name in ARM_LINKS:
        where = f"{source}: links.{name}"
        entry = _mapping(links_in, name, where)
        diag = _vec3(entry.get("inertia_diag"), f"{where}.inertia_diag")
        if min(diag) < 0:
            raise ArmModelError(f"{where}.inertia_diag: principal moments must be >= 0, got {diag}")
        links.append(
            ArmLink(
                name=name,
                mass=_number(entry, "mass", where, positive=True),
                com_xyz=_vec3(entry.get("com_xyz"), f"{where}.com_xyz"),
                inertia_rpy=_vec3(entry.get("inertia_rpy"), f"{where}.inertia_rpy"),
                inertia_diag=diag,
            )
        )

    joints = []
    for i, name in enumerate(ARM_JOINTS):
        where = f"{source}: joints.{name}"
        entry = _mapping(joints_in, name, where)
        parent, child = entry.get("parent"), entry.get("child")
        if parent != ARM_LINKS[i] or child != ARM_LINKS[i + 1]:
            raise ArmModelError(
                f"{where}: must join {ARM_LINKS[i]} -> {ARM_LINKS[i + 1]} "
                f"(a serial chain), got {parent!r} -> {child!r}"
            )
        lower, upper = _number(entry, "lower", where), _number(entry, "upper", where)
        if not lower < upper:
            raise ArmModelError(f"{where}: lower ({lower}) must be below upper ({upper})")
        joints.append(
            ArmJoint(
                name=name,
                parent=ARM_LINKS[i],
                child=ARM_LINKS[i + 1],
                origin_xyz=_vec3(entry.get("origin_xyz"), f"{where}.origin_xyz"),
                origin_rpy=_vec3(entry.get("origin_rpy"), f"{where}.origin_rpy"),
                lower=lower,
                upper=upper,
                velocity=_number(entry, "velocity", where, positive=True),
                acceleration=_number(entry, "acceleration", where, positive=True),
                effort=_number(entry, "effort", where, positive=True),
            )
        )

    frames = []
    for name in ARM_FIXED_FRAMES:
        where = f"{source}: fixed_frames.{name}"
        entry = _mapping(frames_in, name, where)
        if entry.get("parent") != "link_6":
            raise ArmModelError(f"{where}.parent: must be 'link_6', got {entry.get('parent')!r}")
        frames.append(
            ArmFixedFrame(
                name=name,
                parent="link_6",
                origin_xyz=_vec3(entry.get("origin_xyz"), f"{where}.origin_xyz"),
                origin_rpy=_vec3(entry.get("origin_rpy"), f"{where}.origin_rpy"),
            )
        )
    return ArmDescription(
        source=source, links=tuple(links), joints=tuple(joints), fixed_frames=tuple(frames)
    )


# --------------------------------------------------------------------------- payload


@dataclass(frozen=True)
class RigidBody:
    """Mass properties of one rigid body: com and inertia (about the com) in its frame's axes."""

    mass: float
    com: NDArray[np.float64]  # (3,)
    inertia: NDArray[np.float64]  # (3, 3) about the com


def combine_parts(parts: list[tuple[float, NDArray[np.float64], NDArray[np.float64]]]) -> RigidBody:
    """One rigid body from (mass, com, inertia about own com) parts sharing one frame.

    Parallel-axis theorem: each part's inertia is moved from its own com to the
    combined com, I_c = sum(I_i + m_i (|d_i|^2 E - d_i d_i^T)) with d_i = c_i - c.
    """
    total = sum(m for m, _, _ in parts)
    if total <= 0:
        return RigidBody(0.0, np.zeros(3), np.zeros((3, 3)))
    com = sum((m * np.asarray(c, dtype=float) for m, c, _ in parts), np.zeros(3)) / total
    inertia = np.zeros((3, 3))
    for m, c, i_own in parts:
        d = np.asarray(c, dtype=float) - com
        inertia += np.asarray(i_own, dtype=float) + m * (float(d @ d) * np.eye(3) - np.outer(d, d))
    return RigidBody(float(total), com, 0.5 * (inertia + inertia.T))


def payload_body(payload: Payload) -> RigidBody:
    """The payload's parts (tool0 frame, principal axes along tool0) as one rigid body."""
    return combine_parts(
        [(p.mass, np.array(p.com_xyz, dtype=float), np.diag(p.inertia_diag)) for p in payload.parts]
    )


# --------------------------------------------------------------------------- URDF


def _fmt(x: float) -> str:
    # repr round-trips exactly, so the URDF holds the YAML's numbers and nothing rounded.
    return repr(float(x)) if x != 0 else "0.0"


def _triple(v: Vec3 | NDArray[np.float64]) -> str:
    return " ".join(_fmt(float(x)) for x in v)


def _inertial_xml(
    mass: float, com: Vec3 | NDArray[np.float64], tensor: NDArray[np.float64], indent: str
) -> list[str]:
    t = tensor
    return [
        f"{indent}<inertial>",
        f'{indent}  <origin xyz="{_triple(com)}" rpy="0.0 0.0 0.0"/>',
        f'{indent}  <mass value="{_fmt(mass)}"/>',
        f'{indent}  <inertia ixx="{_fmt(t[0, 0])}" ixy="{_fmt(t[0, 1])}" ixz="{_fmt(t[0, 2])}" '
        f'iyy="{_fmt(t[1, 1])}" iyz="{_fmt(t[1, 2])}" izz="{_fmt(t[2, 2])}"/>',
        f"{indent}</inertial>",
    ]


def arm_urdf(
    arm: ArmDescription,
    *,
    robot_name: str = "kr20_r1820_2_e",
    prefix: str = "",
    payload: Payload | None = None,
) -> str:
    """The arm as URDF text; inertias as full tensors in link axes (no inertia rpy).

    ``payload`` adds a ``<prefix>payload`` link fixed to tool0 holding the payload's
    combined mass properties. Joint limits carry velocity and effort (URDF has no
    acceleration field; it stays in the YAML).
    """
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Generated by rsi_controller.dynamics.arm.arm_urdf from "
        f"{arm.source.name}; do not edit, regenerate. -->",
        f"<robot name={quoteattr(robot_name)}>",
    ]
    for link in arm.links:
        lines.append(f"  <link name={quoteattr(prefix + link.name)}>")
        lines += _inertial_xml(link.mass, link.com_xyz, link.inertia_tensor(), "    ")
        lines.append("  </link>")
    for joint in arm.joints:
        lines += [
            f'  <joint name={quoteattr(prefix + joint.name)} type="revolute">',
            f"    <parent link={quoteattr(prefix + joint.parent)}/>",
            f"    <child link={quoteattr(prefix + joint.child)}/>",
            f'    <origin xyz="{_triple(joint.origin_xyz)}" rpy="{_triple(joint.origin_rpy)}"/>',
            '    <axis xyz="0.0 0.0 1.0"/>',
            f'    <limit lower="{_fmt(joint.lower)}" upper="{_fmt(joint.upper)}" '
            f'velocity="{_fmt(joint.velocity)}" effort="{_fmt(joint.effort)}"/>',
            "  </joint>",
        ]
    for frame in arm.fixed_frames:
        lines += [
            f"  <link name={quoteattr(prefix + frame.name)}/>",
            f'  <joint name={quoteattr(prefix + frame.parent + "-" + frame.name)} type="fixed">',
            f"    <parent link={quoteattr(prefix + frame.parent)}/>",
            f"    <child link={quoteattr(prefix + frame.name)}/>",
            f'    <origin xyz="{_triple(frame.origin_xyz)}" rpy="{_triple(frame.origin_rpy)}"/>',
            "  </joint>",
        ]
    if payload is not None and payload.parts:
        body = payload_body(payload)
        lines.append(f"  <link name={quoteattr(prefix + 'payload')}>")
        lines += _inertial_xml(body.mass, body.com, body.inertia, "    ")
        lines += [
            "  </link>",
            f'  <joint name={quoteattr(prefix + "tool0-payload")} type="fixed">',
            f"    <parent link={quoteattr(prefix + 'tool0')}/>",
            f"    <child link={quoteattr(prefix + 'payload')}/>",
            '    <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0"/>',
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def models_dir() -> Path:
    """The arm models shipped with the package (the repository's ``models/``)."""
    return defaults.models_dir()


def default_arm_path() -> Path:
    return models_dir() / "kr20_r1820_2_e.yaml"


def reference_urdf_path() -> Path:
    return models_dir() / "kr20_r1820_2_e.urdf"


def write_reference_urdf(path: Path | None = None) -> Path:
    """Regenerate the checked-in reference URDF of one bare arm from the arm YAML."""
    target = path or reference_urdf_path()
    target.write_text(arm_urdf(load_arm(default_arm_path())), encoding="utf-8")
    return target
