"""The arms' momentum as a linear function of their uncertain inertial parameters.

The momentum of a rigid body is linear in its ten inertial parameters ``pi = (m, m c, I_O)``
(mass, first moment, inertia about the frame origin: Pinocchio's dynamic parameters): in its
joint frame ``h = G(pi) v`` with the spatial inertia matrix

    G(pi) = [[m E, -[m c]x], [[m c]x, I_O]]

So the arms' momentum in the constrained rows (platform x, y and yaw about the platform origin,
inertial axes) is ``p = p_nominal + H theta`` for any parameter set whose members are fixed
directions ``d_k`` in some body's parameter space, ``pi_j = pi_j,nominal + sum_k theta_k d_k``.
This module picks those directions and computes ``p_nominal`` and the 3 x n regressor ``H`` at
one configuration and joint velocity, from a model with the nominal parameters.

The directions (``parameter_set``), and why these:

* ``<arm>_payload``: the payload scaled as a whole (mass, first moment and inertia by the same
  factor): a tool of known shape whose mass is off (the dumbbell's weights, a duster's head).
  Its inertia about joint 6 is what cancels yaw, and it scales with the mass.
* ``<arm>_payload_c{x,y,z}``: the payload's first moment shifted along the axes of link 6
  (kg m), its inertia about the frame origin unchanged: a centre of mass off the drawing.
* ``<arm>_link_{1..6}``: each moving link scaled as a whole: the arm's own data are a few per
  cent off.

Not in the set, and why: the platform's mass, centre of mass and inertia, and the cables. The
feedforward uses the platform-arm coupling ``M_pr1``, ``M_pr2`` and the slave inertia ``M_r2``:
entries of the mass matrix whose columns are arm joints, sums over the bodies *below* each arm
joint. The platform's own body is in none of them, so its parameters do not enter the momentum
the feedforward must cancel at all; they (and the cables) only set how far an uncancelled
momentum moves the platform (the sway's inertia and stiffness), which scales the platform's
response, not the residual. The arms' base links are fixed to the platform: no joint moves
them. What of the set is identifiable from the residual is decided by the data, not here: the
three momentum rows see the first moments (linear rows) and the inertia about the vertical
(yaw row) of each body in the combinations the task's motion excites; the identifier's
information matrix says which combinations were seen (``control/identify.py``).

Pure: no clock, no I/O. ``MomentumRegressor`` owns its own Pinocchio data (not thread-safe).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from rsi_controller.config import ModelConfig
from rsi_controller.dynamics.arm import payload_body, rpy_matrix
from rsi_controller.dynamics.model import CONSTRAINED_ROWS, NV, CellModel

FloatArray = NDArray[np.float64]

ARMS = ("master", "slave")
_ROWS = list(CONSTRAINED_ROWS)


@dataclass(frozen=True)
class InertialDirection:
    """One identified parameter: ``pi_joint += theta * direction`` (Pinocchio dynamic parameters,
    joint frame), with its physically plausible range ``[lower, upper]`` and unit."""

    name: str
    joint: int  # Pinocchio joint id the body hangs on
    direction: FloatArray  # (10,)
    lower: float
    upper: float
    unit: str  # "1" (a scale factor minus one) or "kg m"


def spatial_inertia(pi: FloatArray) -> FloatArray:
    """The 6 x 6 spatial inertia of dynamic parameters ``pi`` (linear in ``pi``; mass may be 0)."""
    m, mc = pi[0], pi[1:4]
    ixx, ixy, iyy, ixz, iyz, izz = pi[4:10]
    cross = np.array([[0.0, -mc[2], mc[1]], [mc[2], 0.0, -mc[0]], [-mc[1], mc[0], 0.0]])
    out = np.zeros((6, 6))
    out[:3, :3] = m * np.eye(3)
    out[:3, 3:] = -cross
    out[3:, :3] = cross
    out[3:, 3:] = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    return out


def _arm_joints(model: pin.Model, arm: str) -> list[int]:
    return [model.getJointId(f"{arm}_joint_{i}") for i in range(1, 7)]


def parameter_set(
    config: ModelConfig,
    cell_model: CellModel,
    payload_mass_range: float,
    payload_com_range_m: float,
    link_mass_range: float,
) -> tuple[InertialDirection, ...]:
    """The identified directions of the module docstring, with ranges from the cell."""
    out: list[InertialDirection] = []
    arm = cell_model.arm
    tool0 = arm.fixed_frame("tool0")
    tool0_placement = pin.SE3(rpy_matrix(np.array(tool0.origin_rpy)), np.array(tool0.origin_xyz))
    for name, payload in (("master", config.master_payload), ("slave", config.slave_payload)):
        joints = _arm_joints(cell_model.model, name)
        if payload is not None and payload.parts and payload_mass_range > 0:
            body = payload_body(payload)
            inertia = tool0_placement.act(pin.Inertia(body.mass, body.com, body.inertia))
            pi = np.asarray(inertia.toDynamicParameters(), dtype=float)
            out.append(
                InertialDirection(
                    f"{name}_payload", joints[5], pi, -payload_mass_range, payload_mass_range, "1"
                )
            )
            if payload_com_range_m > 0:
                bound = body.mass * payload_com_range_m
                for axis, label in enumerate("xyz"):
                    d = np.zeros(10)
                    d[1 + axis] = 1.0
                    out.append(
                        InertialDirection(
                            f"{name}_payload_c{label}", joints[5], d, -bound, bound, "kg m"
                        )
                    )
        if link_mass_range > 0:
            for i, (jid, link) in enumerate(zip(joints, arm.links[1:], strict=True), start=1):
                inertia = pin.Inertia(link.mass, np.array(link.com_xyz), link.inertia_tensor())
                pi = np.asarray(inertia.toDynamicParameters(), dtype=float)
                out.append(
                    InertialDirection(
                        f"{name}_link_{i}", jid, pi, -link_mass_range, link_mass_range, "1"
                    )
                )
    return tuple(out)


class MomentumRegressor:
    """``p_nominal`` and ``H`` of the module docstring, from a model with nominal parameters.

    The platform is taken at its nominal pose (the origin), as the feedforward does: the
    constrained rows are then those of the world frame.
    """

    def __init__(self, cell_model: CellModel, directions: tuple[InertialDirection, ...]) -> None:
        self.model = cell_model.model
        self.data = self.model.createData()
        self.directions = directions
        self.n = len(directions)
        self.joints = [*_arm_joints(self.model, "master"), *_arm_joints(self.model, "slave")]
        self._slot = {j: i for i, j in enumerate(self.joints)}
        self._g_nominal = np.stack(
            [
                spatial_inertia(np.asarray(self.model.inertias[j].toDynamicParameters()))
                for j in self.joints
            ]
        )
        self._g_direction = np.stack([spatial_inertia(d.direction) for d in directions])
        self._direction_slot = np.array([self._slot[d.joint] for d in directions], dtype=np.intp)
        self._q = cell_model.neutral_q(np.zeros(6), np.zeros(6))
        self._v = np.zeros(NV)
        nj = len(self.joints)
        self._rot = np.zeros((nj, 3, 3))
        self._pos = np.zeros((nj, 3))
        self._vel = np.zeros((nj, 6))
        self.nominal_parameters = {
            j: np.asarray(self.model.inertias[j].toDynamicParameters(), dtype=float).copy()
            for j in self.joints
        }

    def evaluate(
        self, q_master: FloatArray, qd_master: FloatArray, q_slave: FloatArray, qd_slave: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """``(p_nominal (3,), H (3, n))`` at these joint angles and rates (platform at rest)."""
        q, v = self._q, self._v
        q[7:13], q[13:19] = q_master, q_slave
        v[6:12], v[12:18] = qd_master, qd_slave
        pin.forwardKinematics(self.model, self.data, q, v)
        rot, pos, vel = self._rot, self._pos, self._vel
        # Each access to a Data member goes through the bindings: fetch the containers once.
        placements, velocities = self.data.oMi, self.data.v
        for i, j in enumerate(self.joints):
            placement = placements[j]
            rot[i] = placement.rotation
            pos[i] = placement.translation
            vel[i] = velocities[j].vector
        nominal = self._rows(np.einsum("jab,jb->ja", self._g_nominal, vel), rot, pos)
        slots = self._direction_slot
        local = np.einsum("kab,kb->ka", self._g_direction, vel[slots])
        columns = self._rows(local, rot[slots], pos[slots])
        return nominal.sum(axis=0), np.ascontiguousarray(columns.T)

    @staticmethod
    def _rows(local: FloatArray, rot: FloatArray, pos: FloatArray) -> FloatArray:
        """Body momenta (joint frames) -> their x, y and yaw-about-the-origin rows in the world
        (a force: rotate, then move its moment to the origin)."""
        linear = np.einsum("kab,kb->ka", rot, local[:, :3])
        angular_z = np.einsum("kb,kb->k", rot[:, 2, :], local[:, 3:])
        angular_z += pos[:, 0] * linear[:, 1] - pos[:, 1] * linear[:, 0]
        return np.column_stack([linear[:, 0], linear[:, 1], angular_z])

    def parameters(self, theta: FloatArray) -> dict[int, FloatArray]:
        """The dynamic parameters of every arm joint's body with ``theta`` applied."""
        out = {j: pi.copy() for j, pi in self.nominal_parameters.items()}
        for value, d in zip(theta.tolist(), self.directions, strict=True):
            out[d.joint] += value * d.direction
        return out

    def apply(self, target: CellModel, theta: FloatArray) -> None:
        """Write the bodies of ``theta`` into ``target``'s Pinocchio model (its next mass matrix
        uses them; Pinocchio reads ``model.inertias`` on every CRBA, nothing is cached)."""
        for j, pi in self.parameters(theta).items():
            target.model.inertias[j] = pin.Inertia.FromDynamicParameters(pi)


__all__ = [
    "ARMS",
    "InertialDirection",
    "MomentumRegressor",
    "parameter_set",
    "spatial_inertia",
]
