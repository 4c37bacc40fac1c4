"""The cell's physics: the cable-suspended platform carrying both arms.

* The platform is a free flyer; the arms' joint motions are prescribed (by the KRC servo
  models); the platform's acceleration comes from the hybrid dynamics of the cell model
  (``rsi_controller.dynamics``, built from the plant's OWN "true" ModelConfig, so model
  error can be injected).
* Four (or more) tension-only spring-damper cables join the cell's anchors (inertial) and
  the platform's attachments. Their rest lengths are chosen so the nominal pose (platform
  at the origin, arms at their start poses) is the static equilibrium.
* Structural damping (ModelConfig.structural_damping) acts on the platform twist in
  inertial axes: it gives the slow natural decay of the swing.
* Integration: fixed-step RK4 on the platform state, 4 ms by default (3 steps per 12 ms
  cycle, one per 4 ms cycle). The stiffest mode is the platform's tilt on the cables at
  ~17 Hz (bounce ~12 Hz at 2.2e6 N/m and 1525 kg): omega * h = 0.43, far inside RK4's
  stability limit (2.8), with a numerical damping of that mode of ~4e-5 per step. Measured
  against a 0.5 ms reference over 20 s with both arms moving (sway up to 130 mm): 1 ms steps
  differ by 0.008 mm and 0.002 mrad yaw, 2 ms by 0.024 mm and 0.005 mrad, 4 ms by 0.056 mm -
  far below the camera noise - at ~100 us per step. On the demo's recorded arm motion (20 s of
  car dusting from t = 32 s, with and without compensation) 4 ms steps stay within 0.05 um
  and 2e-5 mrad of 1 ms steps, at half the cost of 2 ms steps. The drives' model keeps its 2 ms
  step (``runner.SERVO_STEP_S``); the plant sees each arm's velocity change over its step.
  Momentum drift of the default hold with the aggressive motion of
  ``tests/test_emulator_plant.py`` over 4 s: 2.3e-4 of its scale at 2 ms, 4.5e-4 at 4 ms
  (the mass-matrix hold dominates; the test allows 1e-3). The arms'
  accelerations are held constant over a substep (the servo model produces them per
  substep). The bias (Coriolis, gravity, arm accelerations) is evaluated at every stage;
  the platform block of the mass matrix by default once per substep: in Pinocchio's LOCAL
  platform twist it depends only on the arm joint angles, which move at most a few
  milliradians per millisecond.

Cost and error of the mass-matrix hold (``PlantOptions.mass_matrix``), measured with both
arms swinging all joints (0.3-1.0 rad amplitude, 0.2-0.6 Hz) for 5 s, no cables and no
gravity, so the total momentum must stay constant (script in ``tests/test_emulator_plant.py``
terms; 2-core VM): "stage" 123 us per 1 ms substep, momentum drift 8e-5 kg m/s and 4e-5
N m s; "substep" 90 us, 5e-3 and 1.4e-2, platform yaw off the reference by 0.03 mrad of
91 mrad; "cycle" 81 us, 6e-2 and 0.17, yaw off by 0.4 mrad.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from rsi_controller.config import ModelConfig, Payload, PlatformConfig, RigidPart
from rsi_controller.dynamics import CellModel

FloatArray = NDArray[np.float64]


class PlantError(ValueError):
    """The plant cannot be set up (e.g. the nominal pose cannot be held by tension-only cables)."""


@dataclass(frozen=True)
class ModelError:
    """How the plant's "true" cell differs from the configured one (the controller's model)."""

    payload_mass_scale_master: float = 1.0
    payload_mass_scale_slave: float = 1.0
    platform_mass_scale: float = 1.0
    platform_com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, added
    cable_stiffness_scale: float = 1.0


def true_model(config: ModelConfig, error: ModelError) -> ModelConfig:
    """The configured ModelConfig with the scenario's model error applied."""

    def scale_payload(p: Payload, s: float) -> Payload:
        return dataclasses.replace(
            p,
            parts=tuple(
                RigidPart(
                    mass=part.mass * s,
                    com_xyz=part.com_xyz,
                    inertia_diag=tuple(i * s for i in part.inertia_diag),
                )  # type: ignore[arg-type]
                for part in p.parts
            ),
        )

    pf = config.platform
    platform = PlatformConfig(
        mass=pf.mass * error.platform_mass_scale,
        size=pf.size,
        com_offset=tuple(
            a + b for a, b in zip(pf.com_offset, error.platform_com_offset, strict=True)
        ),  # type: ignore[arg-type]
        inertia_diag=tuple(i * error.platform_mass_scale for i in pf.inertia_diag),
    )  # type: ignore[arg-type]
    cables = dataclasses.replace(
        config.cables, stiffness=config.cables.stiffness * error.cable_stiffness_scale
    )
    return dataclasses.replace(
        config,
        platform=platform,
        cables=cables,
        master_payload=scale_payload(config.master_payload, error.payload_mass_scale_master),
        slave_payload=scale_payload(config.slave_payload, error.payload_mass_scale_slave),
    )


@dataclass(frozen=True)
class PlantOptions:
    substep_s: float = 0.004
    cables: bool = True
    gravity: bool = True
    structural_damping: bool = True
    cable_damping: bool = True
    # Where the platform block of the mass matrix is evaluated: "stage" (every RK4 stage,
    # the reference), "substep" (the default) or "cycle" (held over one interpolation
    # cycle); the module docstring gives the measured cost and error of each.
    mass_matrix: str = "substep"


class Plant:
    """Platform + arms. State: q (19), v (18) in the cell model's conventions."""

    def __init__(
        self,
        model: ModelConfig,
        q_master: FloatArray,
        q_slave: FloatArray,
        options: PlantOptions | None = None,
    ) -> None:
        self.options = options or PlantOptions()
        self.config = model
        self.cell = CellModel(model, gravity=self.options.gravity)
        self._model = self.cell.model
        self._data = self.cell.data
        self.anchors = np.array(model.cables.anchors, dtype=float)  # (n, 3) inertial
        self.attachments = np.array(model.cables.attachments, dtype=float)  # (n, 3) platform
        self.stiffness = float(model.cables.stiffness)
        self.damping = float(model.cables.damping) if self.options.cable_damping else 0.0
        sd = np.array(model.structural_damping, dtype=float)
        self.structural = sd if self.options.structural_damping else np.zeros(6)
        self._structural = [float(x) for x in self.structural]
        self.q = self.cell.neutral_q(q_master, q_slave)
        self.v = np.zeros(self.cell.nv)
        self.time_s = 0.0
        self._accel = np.zeros(self.cell.nv)
        self._vfull = np.zeros(self.cell.nv)
        self._vfull_stage = np.zeros(self.cell.nv)
        self._held_inverse: FloatArray | None = None
        if self.options.mass_matrix not in ("stage", "substep", "cycle"):
            raise PlantError(
                f"mass_matrix must be stage, substep or cycle, got {self.options.mass_matrix!r}"
            )
        self.rest_lengths, self.static_tensions, self.static_residual = self._equilibrium()
        self._cable_geometry = [
            (tuple(a), tuple(b), float(r))
            for a, b, r in zip(
                self.attachments.tolist(), self.anchors.tolist(), self.rest_lengths, strict=True
            )
        ]

    # ------------------------------------------------------------------ set-up

    def _equilibrium(self) -> tuple[FloatArray, FloatArray, float]:
        """Rest lengths making the current pose static; tensions min-norm among the many solutions."""
        n = len(self.anchors)
        if not self.options.cables:
            return np.zeros(n), np.zeros(n), 0.0
        self._accel[:] = 0.0
        hold = np.array(
            pin.rnea(self._model, self._data, self.q, np.zeros(self.cell.nv), self._accel)[:6]
        )  # wrench (platform axes) that holds the cell
        rot = self._rotation()
        pos = self.q[:3]
        attach_w = pos + self.attachments @ rot.T
        d = self.anchors - attach_w
        lengths = np.linalg.norm(d, axis=1)
        u = d / lengths[:, None]
        arms = attach_w - pos
        columns = np.vstack([u.T, np.cross(arms, u).T])  # world axes, per unit tension
        target = np.concatenate([rot @ hold[:3], rot @ hold[3:]])
        tensions, *_ = np.linalg.lstsq(columns, target, rcond=None)
        residual = float(np.linalg.norm(columns @ tensions - target))
        if (tensions <= 0).any():
            raise PlantError(
                f"the nominal pose needs non-positive cable tensions {tensions.round(1)} N: "
                "tension-only cables cannot hold it (check anchors/attachments)"
            )
        return lengths - tensions / self.stiffness, tensions, residual

    # ------------------------------------------------------------------ state

    def _rotation(self, q: FloatArray | None = None) -> FloatArray:
        x, y, z, w = (self.q if q is None else q)[3:7]
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )

    @property
    def platform_position(self) -> FloatArray:
        return self.q[:3].copy()

    @property
    def platform_rotation(self) -> FloatArray:
        return self._rotation()

    def platform_twist_world(self) -> FloatArray:
        """Platform origin velocity and angular velocity, inertial axes."""
        rot = self._rotation()
        return np.concatenate([rot @ self.v[:3], rot @ self.v[3:6]])

    def set_platform(
        self,
        position: FloatArray,
        quat_xyzw: FloatArray | None = None,
        twist_world: FloatArray | None = None,
    ) -> None:
        """Place the platform (initial swing); rest lengths stay those of the nominal pose."""
        self.q[:3] = position
        if quat_xyzw is not None:
            quat = np.asarray(quat_xyzw, dtype=float)
            self.q[3:7] = quat / np.linalg.norm(quat)
        if twist_world is not None:
            rot = self._rotation()
            self.v[:3] = rot.T @ twist_world[:3]
            self.v[3:6] = rot.T @ twist_world[3:]

    def cable_tensions(
        self, q: FloatArray | None = None, v: FloatArray | None = None
    ) -> FloatArray:
        return self._cables(self.q if q is None else q, self.v if v is None else v)[1]

    # ------------------------------------------------------------------ forces

    def _cables(self, q: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Cable wrench at the platform origin (world axes) and tensions."""
        wrench, tensions = self._wrench_world(q, v, with_tensions=True)
        return np.array(wrench[:6]), np.array(tensions)

    def _wrench_world(
        self, q: FloatArray, v: FloatArray, with_tensions: bool = False
    ) -> tuple[list[float], list[float]]:
        """Cables + structural damping, world axes, plus the rotation (9) for the caller.

        Plain float arithmetic: for four cables it is ~6x faster than small-array numpy,
        and this runs four times per millisecond of simulated time.
        """
        px, py, pz, x, y, z, w = q[:7].tolist()
        r00 = 1 - 2 * (y * y + z * z)
        r01 = 2 * (x * y - z * w)
        r02 = 2 * (x * z + y * w)
        r10 = 2 * (x * y + z * w)
        r11 = 1 - 2 * (x * x + z * z)
        r12 = 2 * (y * z - x * w)
        r20 = 2 * (x * z - y * w)
        r21 = 2 * (y * z + x * w)
        r22 = 1 - 2 * (x * x + y * y)
        vx, vy, vz, wx, wy, wz = v[:6].tolist()
        vwx = r00 * vx + r01 * vy + r02 * vz
        vwy = r10 * vx + r11 * vy + r12 * vz
        vwz = r20 * vx + r21 * vy + r22 * vz
        owx = r00 * wx + r01 * wy + r02 * wz
        owy = r10 * wx + r11 * wy + r12 * wz
        owz = r20 * wx + r21 * wy + r22 * wz
        fx_sum = fy_sum = fz_sum = mx_sum = my_sum = mz_sum = 0.0
        tensions: list[float] = []
        if self.options.cables:
            k, c = self.stiffness, self.damping
            for (ax, ay, az), (bx, by, bz), rest in self._cable_geometry:
                ex = r00 * ax + r01 * ay + r02 * az
                ey = r10 * ax + r11 * ay + r12 * az
                ez = r20 * ax + r21 * ay + r22 * az
                dx = bx - px - ex
                dy = by - py - ey
                dz = bz - pz - ez
                length = math.sqrt(dx * dx + dy * dy + dz * dz)
                stretch = length - rest
                tension = 0.0
                if stretch > 0.0:
                    ux, uy, uz = dx / length, dy / length, dz / length
                    pvx = vwx + owy * ez - owz * ey
                    pvy = vwy + owz * ex - owx * ez
                    pvz = vwz + owx * ey - owy * ex
                    # dL/dt = -u . (attachment velocity); damping only while taut.
                    pull = k * stretch - c * (ux * pvx + uy * pvy + uz * pvz)
                    tension = pull if pull > 0.0 else 0.0  # as max(0.0, pull), without a call
                    fx, fy, fz = tension * ux, tension * uy, tension * uz
                    fx_sum += fx
                    fy_sum += fy
                    fz_sum += fz
                    mx_sum += ey * fz - ez * fy
                    my_sum += ez * fx - ex * fz
                    mz_sum += ex * fy - ey * fx
                if with_tensions:
                    tensions.append(tension)
        d0, d1, d2, d3, d4, d5 = self._structural
        wrench = [
            fx_sum - d0 * vwx,
            fy_sum - d1 * vwy,
            fz_sum - d2 * vwz,
            mx_sum - d3 * owx,
            my_sum - d4 * owy,
            mz_sum - d5 * owz,
            r00,
            r01,
            r02,
            r10,
            r11,
            r12,
            r20,
            r21,
            r22,
        ]
        return wrench, tensions

    def _external_local(self, q: FloatArray, v: FloatArray) -> FloatArray:
        """Cables and structural damping as a wrench in platform axes (what RNEA's rows use)."""
        fx, fy, fz, mx, my, mz, r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._wrench_world(
            q, v
        )[0]
        return np.array(
            [
                r00 * fx + r10 * fy + r20 * fz,
                r01 * fx + r11 * fy + r21 * fz,
                r02 * fx + r12 * fy + r22 * fz,
                r00 * mx + r10 * my + r20 * mz,
                r01 * mx + r11 * my + r21 * mz,
                r02 * mx + r12 * my + r22 * mz,
            ]
        )

    def _platform_accel(
        self, q: FloatArray, v: FloatArray, qdd_arms: FloatArray, m_pp: FloatArray | None
    ) -> FloatArray:
        self._accel[:6] = 0.0
        self._accel[6:] = qdd_arms
        bias = pin.rnea(self._model, self._data, q, v, self._accel)[:6]
        m_inv = self._m_pp_inverse(q) if m_pp is None else m_pp
        return m_inv @ (self._external_local(q, v) - bias)

    def _m_pp_inverse(self, q: FloatArray) -> FloatArray:
        """The inverse of the platform block of the mass matrix at ``q``.

        That block is the composite inertia of the whole cell about the platform joint, which
        crba leaves in ``Ycrb[1]``; a spatial inertia inverts in closed form (2 us against 20 us
        for crba's block through numpy's general inverse)."""
        pin.crba(self._model, self._data, q)
        return np.asarray(self._data.Ycrb[1].inverse())

    # ------------------------------------------------------------------ integration

    def _advance_platform(self, q: FloatArray, twist_dt: FloatArray) -> FloatArray:
        vfull = self._vfull  # the arms' entries stay zero: only the platform moves here
        vfull[:6] = twist_dt
        return np.asarray(pin.integrate(self._model, q, vfull))

    def begin_cycle(self) -> None:
        """A new interpolation cycle: a held mass matrix is evaluated afresh at the next step."""
        self._held_inverse = None

    def step(
        self, arm_q: FloatArray, arm_qd: FloatArray, arm_qdd: FloatArray, dt: float | None = None
    ) -> None:
        """Advance one substep; the arms start at (arm_q, arm_qd) and accelerate at arm_qdd.

        ``arm_q``/``arm_qd``/``arm_qdd``: master then slave, 12 each.
        """
        h = self.options.substep_s if dt is None else dt
        model, data, accel = self._model, self._data, self._accel
        q0 = self.q
        q0[7:] = arm_q
        accel[:6] = 0.0
        accel[6:] = arm_qdd
        # The arms at the RK4 stage times 0, h/2, h (constant acceleration over the substep).
        half = 0.5 * h
        arm_q_mid = arm_q + arm_qd * half + (0.5 * half * half) * arm_qdd
        arm_q_end = arm_q + arm_qd * h + (0.5 * h * h) * arm_qdd
        arm_qd_mid = arm_qd + half * arm_qdd
        arm_qd_end = arm_qd + h * arm_qdd
        hold = self.options.mass_matrix
        if hold == "cycle" and self._held_inverse is not None:
            m_inv: FloatArray | None = self._held_inverse
        elif hold == "stage":
            m_inv = None
        else:
            m_inv = self._m_pp_inverse(q0)
            if hold == "cycle":
                self._held_inverse = m_inv
        v = self._vfull_stage
        external = self._external_local

        def platform_accel(q: FloatArray, twist: FloatArray, qd_arms: FloatArray) -> FloatArray:
            v[:6] = twist
            v[6:] = qd_arms
            bias = pin.rnea(model, data, q, v, accel)[:6]
            inv = self._m_pp_inverse(q) if m_inv is None else m_inv
            return inv @ (external(q, v) - bias)

        # Classical RK4 on (pose, twist); the stage poses are body twists integrated on SE(3)
        # from the substep's start pose.
        t1 = self.v[:6].copy()
        a1 = platform_accel(q0, t1, arm_qd)
        t2 = t1 + half * a1
        q2 = self._advance_platform(q0, half * t1)
        q2[7:] = arm_q_mid
        a2 = platform_accel(q2, t2, arm_qd_mid)
        t3 = t1 + half * a2
        q3 = self._advance_platform(q0, half * t2)
        q3[7:] = arm_q_mid
        a3 = platform_accel(q3, t3, arm_qd_mid)
        t4 = t1 + h * a3
        q4 = self._advance_platform(q0, h * t3)
        q4[7:] = arm_q_end
        a4 = platform_accel(q4, t4, arm_qd_end)
        sixth = h / 6.0
        q_new = self._advance_platform(q0, sixth * (t1 + 2.0 * t2 + 2.0 * t3 + t4))
        q_new[7:] = arm_q_end
        self.q = q_new
        self.v[:6] = t1 + sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        self.v[6:] = arm_qd_end
        self.time_s += h

    # ------------------------------------------------------------------ diagnostics

    def energy(self) -> float:
        """Kinetic + gravity + cable potential energy (J); the zero is arbitrary."""
        m = pin.crba(self._model, self._data, self.q)
        m = np.triu(m) + np.triu(m, 1).T
        kinetic = 0.5 * float(self.v @ m @ self.v)
        mass = float(pin.computeTotalMass(self._model))
        com = np.array(pin.centerOfMass(self._model, self._data, self.q))
        g = self.config.gravity if self.options.gravity else 0.0
        potential = mass * g * float(com[2])
        if self.options.cables:
            rot = self._rotation()
            d = self.anchors - (self.q[:3] + self.attachments @ rot.T)
            stretch = np.linalg.norm(d, axis=1) - self.rest_lengths
            potential += 0.5 * self.stiffness * float(np.sum(np.maximum(stretch, 0.0) ** 2))
        return kinetic + potential

    def total_momentum(self) -> FloatArray:
        return self.cell.total_momentum(self.q, self.v)

    def total_mass(self) -> float:
        return float(pin.computeTotalMass(self._model))

    def yaw(self) -> float:
        rot = self._rotation()
        return math.atan2(rot[1, 0], rot[0, 0])
