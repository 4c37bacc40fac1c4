"""The cell as one Pinocchio model: free-flyer platform + master + slave, and its momentum blocks.

Index conventions (shared with control/ and the emulator):

* ``q`` (nq = 19): platform position x y z (m, inertial), platform orientation as a
  quaternion x y z w (platform -> inertial), master A1..A6, slave A1..A6 (rad).
* ``v`` (nv = 18): platform body twist (linear velocity of the platform origin, then
  angular velocity, both in PLATFORM axes - Pinocchio's LOCAL free-flyer velocity),
  master qd, slave qd (rad/s).

The paper's Eq. 2-5 use platform velocities in inertial axes. Pinocchio's
generalised momentum ``M v`` has as its first six entries the system's spatial
momentum about the platform origin in platform axes, so with T = diag(R, R)
(R: platform -> inertial) the inertial-axes blocks are M_p = T M_pp T^T and
M_pri = T M_pa_i. Then ``M_p [v0; w0] + M_pr1 qd1 + M_pr2 qd2`` is the momentum of
the whole system (linear; angular about the platform origin) in inertial axes,
with [v0; w0] the platform's twist at its origin in inertial axes.

The model is built once from the cell configuration (so masses, mounts and tools
change in cell.yaml only); every method reuses one preallocated Pinocchio Data.
An instance is therefore not thread-safe: give each thread its own CellModel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rsi_controller.config import ModelConfig, Payload, Pose
from rsi_controller.dynamics.arm import ArmDescription, load_arm, payload_body, rpy_matrix
from rsi_controller.errors import RsiControllerError

Arm = Literal["master", "slave"]
FloatArray = NDArray[np.float64]

NQ = 19
NV = 18
#: Slices into q and v.
Q_PLATFORM = slice(0, 7)
Q_MASTER = slice(7, 13)
Q_SLAVE = slice(13, 19)
V_PLATFORM = slice(0, 6)
V_MASTER = slice(6, 12)
V_SLAVE = slice(12, 18)
#: Platform x, y translation and z rotation rows of the momentum equation (Eq. 9).
CONSTRAINED_ROWS = (0, 1, 5)
#: Frame names of one arm, after the "master_"/"slave_" prefix.
ARM_FRAME_NAMES = ("base_link", *(f"link_{i}" for i in range(1, 7)), "flange", "tool0", "payload")

PLATFORM_FRAME = "platform"
_QUAT_TOLERANCE = 1e-6
_FLOAT64 = np.dtype(np.float64)


class DynamicsError(RsiControllerError, ValueError):
    """Bad input to the dynamics model: wrong shape, non-finite values, unknown frame or arm."""


@dataclass(frozen=True)
class MomentumBlocks:
    """Blocks of Eq. 2-5 at one configuration; platform rows/cols in inertial axes.

    Linear rows are momentum, angular rows are angular momentum about the platform
    origin; platform columns multiply the platform twist at its origin in inertial axes.
    """

    M_p: FloatArray  # (6, 6) platform (system composite inertia at the platform origin)
    M_pr1: FloatArray  # (6, 6) platform-master coupling
    M_pr2: FloatArray  # (6, 6) platform-slave coupling
    M_r1: FloatArray  # (6, 6) master joint-space inertia (armature included)
    M_r2: FloatArray  # (6, 6) slave joint-space inertia (armature included)


@dataclass(frozen=True)
class ConstrainedBlocks:
    """What one slave cycle needs of :class:`MomentumBlocks`: the couplings' rows
    ``CONSTRAINED_ROWS`` (x, y, rz; inertial axes) and the slave's inertia."""

    M_pr1: FloatArray  # (3, 6) platform-master coupling, constrained rows
    M_pr2: FloatArray  # (3, 6) platform-slave coupling, constrained rows
    M_r2: FloatArray  # (6, 6) slave joint-space inertia (armature included)


def _se3(pose_xyz: ArrayLike, rpy: ArrayLike) -> pin.SE3:
    return pin.SE3(rpy_matrix(np.asarray(rpy, dtype=float)), np.asarray(pose_xyz, dtype=float))


def _vector(value: ArrayLike, n: int, what: str) -> FloatArray:
    try:
        out = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise DynamicsError(f"{what}: must be {n} numbers, got {value!r}") from None
    if out.shape != (n,):
        raise DynamicsError(f"{what}: must have {n} entries, got shape {np.shape(value)}")
    if not np.isfinite(out).all():
        raise DynamicsError(f"{what}: must be finite, got {out}")
    return out


def _add_frame(
    model: pin.Model,
    name: str,
    joint: int,
    placement: pin.SE3,
    kind: pin.FrameType = pin.FrameType.OP_FRAME,
) -> int:
    return int(model.addFrame(pin.Frame(name, joint, placement, kind), False))


def _add_arm(
    model: pin.Model,
    arm: ArmDescription,
    prefix: str,
    parent_joint: int,
    mount: pin.SE3,
    payload: Payload | None,
    armature: ArrayLike,
) -> None:
    """Append one arm (and its payload as a body fixed to tool0) below ``parent_joint``."""
    base = arm.links[0]
    model.appendBodyToJoint(
        parent_joint, pin.Inertia(base.mass, np.array(base.com_xyz), base.inertia_tensor()), mount
    )
    _add_frame(model, prefix + base.name, parent_joint, mount, pin.FrameType.BODY)
    parent, placement_in_parent = parent_joint, mount
    for joint, link in zip(arm.joints, arm.links[1:], strict=True):
        placement = placement_in_parent * _se3(joint.origin_xyz, joint.origin_rpy)
        jid = model.addJoint(parent, pin.JointModelRZ(), placement, prefix + joint.name)
        iq, iv = model.joints[jid].idx_q, model.joints[jid].idx_v
        model.lowerPositionLimit[iq] = joint.lower
        model.upperPositionLimit[iq] = joint.upper
        model.velocityLimit[iv] = joint.velocity
        model.effortLimit[iv] = joint.effort
        model.appendBodyToJoint(
            jid,
            pin.Inertia(link.mass, np.array(link.com_xyz), link.inertia_tensor()),
            pin.SE3.Identity(),
        )
        _add_frame(model, prefix + link.name, jid, pin.SE3.Identity(), pin.FrameType.BODY)
        parent, placement_in_parent = jid, pin.SE3.Identity()
    for frame in arm.fixed_frames:
        _add_frame(model, prefix + frame.name, parent, _se3(frame.origin_xyz, frame.origin_rpy))
    tool0 = arm.fixed_frame("tool0")
    tool0_placement = _se3(tool0.origin_xyz, tool0.origin_rpy)
    if payload is not None and payload.parts:
        body = payload_body(payload)
        model.appendBodyToJoint(
            parent, pin.Inertia(body.mass, body.com, body.inertia), tool0_placement
        )
    _add_frame(model, prefix + "payload", parent, tool0_placement, pin.FrameType.BODY)
    first_v = model.joints[parent].idx_v - 5
    model.armature[first_v : first_v + 6] = np.asarray(armature, dtype=float)


def build_cell_model(
    config: ModelConfig, arm: ArmDescription | None = None, *, gravity: bool = True
) -> pin.Model:
    """The cell's Pinocchio model: platform free flyer, then master joints, then slave joints."""
    arm = arm or load_arm(config.arm_file)
    model = pin.Model()
    model.name = "cell"
    platform = config.platform
    root = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "platform_free_flyer")
    model.appendBodyToJoint(
        root,
        pin.Inertia(platform.mass, np.array(platform.com_offset), np.diag(platform.inertia_diag)),
        pin.SE3.Identity(),
    )
    _add_frame(model, PLATFORM_FRAME, root, pin.SE3.Identity(), pin.FrameType.BODY)
    for prefix, mount, payload in (
        ("master_", config.master_mount, config.master_payload),
        ("slave_", config.slave_mount, config.slave_payload),
    ):
        _add_arm(model, arm, prefix, root, _pose_se3(mount), payload, config.armature)
        _add_frame(model, prefix + "mount", root, _pose_se3(mount))
    model.gravity.linear = np.array([0.0, 0.0, -config.gravity if gravity else 0.0])
    return model


def build_arm_model(
    arm: ArmDescription, payload: Payload | None = None, armature: ArrayLike = (0.0,) * 6
) -> pin.Model:
    """One fixed-base arm (base_link = the universe), frames without prefix."""
    model = pin.Model()
    model.name = "arm"
    _add_arm(model, arm, "", 0, pin.SE3.Identity(), payload, armature)
    return model


def _pose_se3(pose: Pose) -> pin.SE3:
    return _se3(pose.xyz, pose.rpy)


def quaternion_matrix(quat_xyzw: FloatArray) -> FloatArray:
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = quat_xyzw
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class CellModel:
    """The cell's multibody model with preallocated Pinocchio data.

    Public attributes: ``model`` (pin.Model, treat as immutable), ``data`` (the scratch
    pin.Data every method reuses; callers running Pinocchio algorithms themselves may
    share it, but then no method's result may be read from it later), ``config``,
    ``arm`` (the ArmDescription), ``frame_names``, ``nq``, ``nv``.
    """

    def __init__(self, model: ModelConfig, *, gravity: bool = True) -> None:
        self.config = model
        self.arm = load_arm(model.arm_file)
        self.model = build_cell_model(model, self.arm, gravity=gravity)
        self.data = self.model.createData()
        self.nq: int = int(self.model.nq)
        self.nv: int = int(self.model.nv)
        if (self.nq, self.nv) != (NQ, NV):
            raise DynamicsError(f"cell model has nq={self.nq}, nv={self.nv}; expected {NQ}, {NV}")
        self.frame_names: tuple[str, ...] = tuple(f.name for f in self.model.frames)
        self._frame_ids = {name: i for i, name in enumerate(self.frame_names)}
        self._arm_model = build_arm_model(self.arm)
        self._arm_data = self._arm_model.createData()
        self._arm_frame_ids = {f.name: i for i, f in enumerate(self._arm_model.frames)}
        self._rot6 = np.zeros((6, 6))
        # The rows CONSTRAINED_ROWS (x, y, rz) of the 6 x 6 rotation blockdiag(R, R).
        self._rot_constrained = np.zeros((3, 6))
        probe = pin.randomConfiguration(self.model, -np.ones(NQ), np.ones(NQ))
        probe_m = pin.crba(self.model, self.data, probe, pin.Convention.WORLD)
        # Older Pinocchio releases fill only the upper triangle; this one returns it whole.
        self._crba_returns_full = bool(np.array_equal(probe_m, probe_m.T))
        self._accel = np.zeros(NV)

    # ------------------------------------------------------------------ configuration

    def neutral_q(
        self,
        q_master: ArrayLike,
        q_slave: ArrayLike,
        platform_xyz: ArrayLike = (0.0, 0.0, 0.0),
        platform_quat_xyzw: ArrayLike = (0.0, 0.0, 0.0, 1.0),
    ) -> FloatArray:
        """A full q from both arms' joint angles and the platform pose (quaternion normalised)."""
        quat = _vector(platform_quat_xyzw, 4, "platform_quat_xyzw")
        norm = float(np.linalg.norm(quat))
        if norm < 1e-9:
            raise DynamicsError("platform_quat_xyzw: must not be the zero quaternion")
        return np.concatenate(
            [
                _vector(platform_xyz, 3, "platform_xyz"),
                quat / norm,
                _vector(q_master, 6, "q_master"),
                _vector(q_slave, 6, "q_slave"),
            ]
        )

    def _check_q(self, q: ArrayLike) -> FloatArray:
        if type(q) is not np.ndarray or q.shape != (NQ,) or q.dtype is not _FLOAT64:
            q = _vector(q, NQ, "q")
        # In plain floats (19 entries: cheaper than numpy's calls); one sum catches NaN and
        # infinity anywhere (they propagate).
        values = q.tolist()
        if not math.isfinite(sum(values)):
            raise DynamicsError(f"q: must be finite, got {q}")
        x, y, z, w = values[3:7]
        norm2 = x * x + y * y + z * z + w * w
        if abs(norm2 - 1.0) > _QUAT_TOLERANCE:
            raise DynamicsError(
                f"q[3:7]: platform quaternion must have unit norm, got norm {math.sqrt(norm2):.9f}"
            )
        return q

    def _crba(self, q: FloatArray) -> FloatArray:
        """Full symmetric M(q); also leaves the joint placements (data.oMi) updated."""
        m = pin.crba(self.model, self.data, q, pin.Convention.WORLD)
        if not self._crba_returns_full:
            m = np.triu(m) + np.triu(m, 1).T
        return np.asarray(m)

    def platform_rotation(self, q: ArrayLike) -> FloatArray:
        """R (platform -> inertial) of configuration q."""
        return quaternion_matrix(self._check_q(q)[3:7])

    # ------------------------------------------------------------------ inertia

    def mass_matrix(self, q: ArrayLike) -> FloatArray:
        """The full symmetric joint-space inertia M(q) (18x18, Pinocchio's LOCAL platform twist)."""
        return self._crba(self._check_q(q))

    def momentum_blocks(self, q: ArrayLike) -> MomentumBlocks:
        """M_p, M_pr1, M_pr2, M_r1, M_r2 of Eq. 2-5 (platform parts in inertial axes)."""
        m = self._crba(self._check_q(q))
        t = self._rot6
        rot = self.data.oMi[1].rotation
        t[:3, :3] = rot
        t[3:, 3:] = rot
        m_p = t @ m[:6, :6] @ t.T
        coupling = t @ m[:6, 6:]
        return MomentumBlocks(
            M_p=m_p,
            M_pr1=coupling[:, :6],
            M_pr2=coupling[:, 6:],
            M_r1=m[6:12, 6:12].copy(),
            M_r2=m[12:, 12:].copy(),
        )

    def constrained_blocks(self, q: ArrayLike) -> ConstrainedBlocks:
        """The rows of :meth:`momentum_blocks` one slave cycle uses, without the platform
        block and the master's inertia it does not (the compensator's per-cycle call)."""
        m = self._crba(self._check_q(q))
        rot = self.data.oMi[1].rotation
        t = self._rot_constrained
        t[:2, :3] = rot[:2]
        t[2, 3:] = rot[2]
        coupling = t @ m[:6, 6:]
        return ConstrainedBlocks(
            M_pr1=coupling[:, :6], M_pr2=coupling[:, 6:], M_r2=m[12:, 12:].copy()
        )

    def total_momentum(self, q: ArrayLike, v: ArrayLike) -> FloatArray:
        """System momentum: linear, then angular about the WORLD origin, inertial axes."""
        q = self._check_q(q)
        v = _vector(v, NV, "v")
        hg = pin.computeCentroidalMomentum(self.model, self.data, q, v)
        linear = np.array(hg.linear)
        com = np.array(self.data.com[0])
        return np.concatenate([linear, np.array(hg.angular) + np.cross(com, linear)])

    def mass_properties(self, q: ArrayLike | None = None) -> tuple[float, FloatArray]:
        """Total mass (kg) and centre of mass (m, world) at q (default: all zero, platform at origin)."""
        q = self.neutral_q(np.zeros(6), np.zeros(6)) if q is None else self._check_q(q)
        com = pin.centerOfMass(self.model, self.data, q)
        return float(pin.computeTotalMass(self.model)), np.array(com)

    # ------------------------------------------------------------------ dynamics

    def platform_acceleration(
        self, q: ArrayLike, v: ArrayLike, qdd_arms: ArrayLike, wrench_platform_world: ArrayLike
    ) -> FloatArray:
        """Platform body-twist derivative (Pinocchio LOCAL) with the arms' accelerations prescribed.

        Eq. 6 solved for the platform: M_pp a_p = f - (C_p + G_p + M_pa qdd), where the
        bracket is the platform rows of RNEA at zero platform acceleration.
        ``wrench_platform_world``: force (N) at the platform origin and torque (N m),
        inertial axes (cables, damping, contact); gravity is the model's own.
        """
        q = self._check_q(q)
        v = _vector(v, NV, "v")
        accel = self._accel
        accel[:6] = 0.0
        accel[6:] = _vector(qdd_arms, 12, "qdd_arms")
        wrench = _vector(wrench_platform_world, 6, "wrench_platform_world")
        bias = pin.rnea(self.model, self.data, q, v, accel)[:6]
        rot_t = quaternion_matrix(q[3:7]).T
        force_local = np.concatenate([rot_t @ wrench[:3], rot_t @ wrench[3:]])
        m_pp = self._crba(q)[:6, :6]
        return np.asarray(np.linalg.solve(m_pp, force_local - bias))

    def integrate(self, q: ArrayLike, v_dt: ArrayLike) -> FloatArray:
        """q (+) v_dt on the configuration manifold (the quaternion stays unit)."""
        return np.asarray(pin.integrate(self.model, self._check_q(q), _vector(v_dt, NV, "v_dt")))

    # ------------------------------------------------------------------ kinematics

    def frame_pose(self, q: ArrayLike, name: str) -> tuple[FloatArray, FloatArray]:
        """World position (m) and rotation (frame -> world) of a named frame.

        Names: "platform", "<arm>_mount", and per arm ("master_"/"slave_" prefix)
        base_link, link_1..link_6, flange (KUKA's FLANGE, x out of the flange),
        tool0 (z out of the flange) and payload (= tool0, where the payload hangs).
        """
        fid = self._frame_ids.get(name)
        if fid is None:
            raise DynamicsError(f"unknown frame {name!r}; known: {', '.join(self.frame_names[1:])}")
        q = self._check_q(q)
        pin.forwardKinematics(self.model, self.data, q)
        placement = pin.updateFramePlacement(self.model, self.data, fid)
        return np.array(placement.translation), np.array(placement.rotation)

    def arm_frame_in_base(
        self, arm: Arm, q_arm: ArrayLike, frame: str = "flange"
    ) -> tuple[FloatArray, FloatArray]:
        """Pose of an arm's frame relative to its own base_link (the KRC's ROBROOT).

        This is what the KRC reports as RIst/RSol with $BASE = $ROBROOT and no tool
        ("flange") - the same for both arms, whatever their mount.
        """
        if arm not in ("master", "slave"):
            raise DynamicsError(f"arm must be 'master' or 'slave', got {arm!r}")
        fid = self._arm_frame_ids.get(frame)
        if fid is None:
            raise DynamicsError(f"unknown arm frame {frame!r}; known: {', '.join(ARM_FRAME_NAMES)}")
        q_arm = _vector(q_arm, 6, f"q_{arm}")
        pin.forwardKinematics(self._arm_model, self._arm_data, q_arm)
        placement = pin.updateFramePlacement(self._arm_model, self._arm_data, fid)
        return np.array(placement.translation), np.array(placement.rotation)


__all__ = [
    "ARM_FRAME_NAMES",
    "CONSTRAINED_ROWS",
    "NQ",
    "NV",
    "PLATFORM_FRAME",
    "Q_MASTER",
    "Q_PLATFORM",
    "Q_SLAVE",
    "V_MASTER",
    "V_PLATFORM",
    "V_SLAVE",
    "CellModel",
    "DynamicsError",
    "MomentumBlocks",
    "build_arm_model",
    "build_cell_model",
    "quaternion_matrix",
]
