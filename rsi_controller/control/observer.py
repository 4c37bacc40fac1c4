"""The platform's present sway from a late camera and the momentum the arms were commanded to.

The camera sees the platform 60 ms late (more on a loaded tracker), at 80 ms intervals, with
0.3 mm of noise; differentiating its poses (``control.estimator``) gives a velocity that is
both late and noisy.  But the controller knows the cause of most of the platform's motion: the
momentum it commanded the arms to carry.  This module is a Kalman filter on the linearised
sway (x, y, yaw), run every control cycle:

    state   s = (y, P, b)        y: sway (m, m, rad) from equilibrium, P: momentum of the whole
                                 system in the constrained rows (N s, N s, N m s), b: where the
                                 camera sees the equilibrium (slowly varying: static offsets)
    motion  y' = M^-1 (P - p_arms),  P' = -K y - C y' + w,  b' = w_b
    camera  z  = y + b + n       (at the frame's own, past, time)

``p_arms`` (input, per cycle) is the arms' momentum in the constrained rows from the model and
the commanded joint rates: ``M_pr1' qd1 + M_pr2' qd2``.  ``M`` is the system's inertia at the
start poses, ``K`` the cables' pendulum stiffness, ``C`` the platform's structural damping
(:func:`sway_inertia_stiffness`).  The process noise ``w`` on the momentum covers what the
model mispredicts (payload and link masses, cable stiffness); ``n`` is the camera noise.

Why a Kalman filter and not a fixed-gain observer: the camera's frames arrive at irregular
times (a lost frame, a late one), and the filter's gain follows from the two noise levels
instead of from a pole placement that would have to be redone for every cell.  Its state is
nine numbers; a cycle costs a few small matrix products.

Latency: each frame is fused at the time it was taken (``delay`` cycles in the past): the
filter keeps its last states, inputs and covariances, updates the past one and replays the
inputs since (at most ``HISTORY_S`` back), so the present estimate is the prediction from the
newest frame through everything the arms were commanded since.  The velocity out is that of the
present, not of the frame.

Why ``b`` and not the equilibrium at the camera's zero: the slave's homing, a payload's static
shift of the centre of mass and the camera's own calibration all move where the platform
hangs; without ``b`` the filter would read a static offset as a spring force and invent a
momentum.  Its velocity estimate comes from ``P`` alone, so camera noise that the filter sees as
offset does not reach the feedback (and through it the slave's posture).

Pure: the caller passes dt, the frames and the inputs.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

from rsi_controller.config import CellConfig
from rsi_controller.dynamics import CONSTRAINED_ROWS, CellModel

FloatArray = NDArray[np.float64]

#: The filter replays at most this far back (s); older frames are fused as if they were this old.
HISTORY_S = 0.6


def sway_inertia_stiffness(
    cell: CellConfig, model: CellModel | None = None
) -> tuple[FloatArray, FloatArray]:
    """The (x, y, yaw) block of the system's inertia at the start poses, and the suspension's
    small-angle restoring stiffness on (x, y, yaw): m g / L and m g r^2 / L for vertical cables
    of mean length L at mean radius r from the platform axis."""
    model = model if model is not None else CellModel(cell.model)
    q = model.neutral_q(cell.master.start_pose, cell.slave.start_pose)
    rows = list(CONSTRAINED_ROWS)
    inertia = model.momentum_blocks(q).M_p[np.ix_(rows, rows)]
    mass, _ = model.mass_properties(q)
    anchors = np.asarray(cell.model.cables.anchors, dtype=float)
    attach = np.asarray(cell.model.cables.attachments, dtype=float)
    length = float(np.mean(anchors[:, 2] - attach[:, 2]))
    r2 = float(np.mean(attach[:, 0] ** 2 + attach[:, 1] ** 2))
    g = cell.model.gravity
    return inertia, np.array([mass * g / length, mass * g / length, mass * g * r2 / length])


class SwayObserver:
    """Kalman filter of the module docstring, one ``predict`` per control cycle."""

    # What a step carries to the next, and what it does not (control/carry.py). The history's
    # arrays are replaced, never changed in place, so a copy of the deque saves it.
    STEP_STATE = ("_s", "_p", "_past", "_u", "initialised", "updates")
    NOT_STEP_STATE = ("dt", "_m_inv", "_phi", "_gamma", "_q", "_r", "_h", "_history")

    def __init__(
        self,
        inertia: ArrayLike,
        stiffness: ArrayLike,
        damping: ArrayLike,
        dt: float,
        camera_noise: ArrayLike,
        force_noise: ArrayLike,
        offset_noise: ArrayLike = (1e-5, 1e-5, 1e-5),
    ) -> None:
        m = np.asarray(inertia, dtype=float).reshape(3, 3)
        k = np.diag(np.asarray(stiffness, dtype=float).reshape(3))
        c = np.diag(np.asarray(damping, dtype=float).reshape(3))
        for name, v in (("camera_noise", camera_noise), ("force_noise", force_noise)):
            a = np.asarray(v, dtype=float)
            if a.shape != (3,) or np.any(a <= 0) or not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be three finite positive values, got {v!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        self.dt = float(dt)
        m_inv = np.linalg.inv(m)
        self._m_inv = m_inv
        z3, i3 = np.zeros((3, 3)), np.eye(3)
        # s' = A s + B u, s = (y, P, b), u = p_arms.
        a = np.block(
            [
                [z3, m_inv, z3],
                [-k, -c @ m_inv, z3],
                [z3, z3, z3],
            ]
        )
        b = np.vstack([-m_inv, c @ m_inv, z3])
        # Zero-order hold on the input: the exponential of the augmented matrix.
        aug = np.zeros((12, 12))
        aug[:9, :9] = a * dt
        aug[:9, 9:] = b * dt
        e = expm(aug)
        self._phi = e[:9, :9]
        self._gamma = e[:9, 9:]
        w = np.asarray(force_noise, dtype=float) ** 2 * dt
        wb = np.asarray(offset_noise, dtype=float) ** 2 * dt
        self._q = np.diag(np.concatenate([np.zeros(3), w, wb]))
        self._r = np.diag(np.asarray(camera_noise, dtype=float) ** 2)
        self._h = np.hstack([i3, z3, i3])
        self._history = max(1, round(HISTORY_S / dt))
        self._s = np.zeros(9)
        self._p = np.eye(9)
        # Per past cycle: (state, covariance, input applied from it).
        self._past: deque[tuple[FloatArray, FloatArray, FloatArray]] = deque(maxlen=self._history)
        self._u = np.zeros(3)
        self.initialised = False
        self.updates = 0

    def reset(self) -> None:
        self._past.clear()
        self.initialised = False

    def _start(self, z: FloatArray, p_arms: FloatArray) -> None:
        """At the first frame: at rest, the equilibrium where the camera sees the platform."""
        self._s = np.concatenate([np.zeros(3), p_arms, z])
        big_y = (10 * np.sqrt(np.diag(self._r))) ** 2
        self._p = np.diag(np.concatenate([big_y, np.full(3, 1.0), big_y]))
        self._past.clear()
        self._u = p_arms.copy()
        self.initialised = True

    def predict(self, p_arms: ArrayLike) -> None:
        """Advance one cycle; ``p_arms`` is the arms' momentum commanded for the cycle ahead."""
        u = np.asarray(p_arms, dtype=float)
        if not self.initialised or not math.isfinite(float(u @ u)):
            return
        self._past.append((self._s, self._p, u))
        self._s = self._phi @ self._s + self._gamma @ u
        self._p = self._phi @ self._p @ self._phi.T + self._q
        self._u = u

    def update(self, z: ArrayLike, delay_s: float, p_arms: ArrayLike) -> bool:
        """Fuse a camera pose (x, y, yaw) taken ``delay_s`` ago; False if it was not usable."""
        z = np.asarray(z, dtype=float)
        if z.shape != (3,) or not math.isfinite(float(z @ z)) or not math.isfinite(delay_s):
            return False
        if not self.initialised:
            self._start(z, np.asarray(p_arms, dtype=float))
            return True
        back = min(max(round(delay_s / self.dt), 0), len(self._past))
        if back == 0:
            s, p = self._s, self._p
            replay: list[FloatArray] = []
        else:
            s, p, _ = self._past[-back]
            replay = [entry[2] for entry in list(self._past)[-back:]]
        h = self._h
        innovation = z - h @ s
        # Yaw wraps: the innovation is an angle difference.
        innovation[2] = math.atan2(math.sin(innovation[2]), math.cos(innovation[2]))
        s_cov = h @ p @ h.T + self._r
        gain = np.linalg.solve(s_cov, h @ p).T
        s = s + gain @ innovation
        p = p - gain @ h @ p
        p = 0.5 * (p + p.T)
        # Replay the inputs from the frame's time to now, rewriting the history on the way.
        kept = list(self._past)[: len(self._past) - back]
        self._past.clear()
        self._past.extend(kept)
        for u in replay:
            self._past.append((s, p, u))
            s = self._phi @ s + self._gamma @ u
            p = self._phi @ p @ self._phi.T + self._q
        self._s, self._p = s, p
        self.updates += 1
        return True

    def velocity(self, p_arms: ArrayLike | None = None) -> FloatArray:
        """The platform's present (vx, vy, wz) with the arms carrying ``p_arms`` (default: the
        last input)."""
        u = self._u if p_arms is None else np.asarray(p_arms, dtype=float)
        return np.asarray(self._m_inv @ (self._s[3:6] - u))

    def velocity_change(self, back_s: float) -> FloatArray:
        """How much the platform's velocity changed over the last ``back_s`` seconds, by the
        filter's own trajectory (zero before it has that much history to look back on).

        A difference of the filter's velocities at two times: what the model adds to a late
        measurement to bring it to the present.  A constant error of the filter (a bias from
        what the model mispredicts) cancels in it, so the camera alone decides the mean.
        """
        if not self.initialised or not math.isfinite(back_s):
            return np.zeros(3)
        back = min(max(round(back_s / self.dt), 0), len(self._past))
        if back == 0:
            return np.zeros(3)
        s_then = self._past[-back][0]
        # The arms' momentum while the platform was in that state: the input that led there.
        u_then = self._past[-back - 1][2] if back < len(self._past) else self._past[-back][2]
        return np.asarray(self._m_inv @ ((self._s[3:6] - self._u) - (s_then[3:6] - u_then)))

    @property
    def sway(self) -> FloatArray:
        """Present displacement from equilibrium (x, y m; yaw rad)."""
        return self._s[:3].copy()

    @property
    def offset(self) -> FloatArray:
        return self._s[6:].copy()


__all__ = ["HISTORY_S", "SwayObserver", "sway_inertia_stiffness"]
