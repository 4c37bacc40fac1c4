"""Online identification of the arms' inertial parameters from the platform's measured motion.

The feedforward cancels the arms' momentum as the model predicts it; what the model gets wrong
moves the platform, and the camera sees that. With the parameter set of
``dynamics/regressor.py`` the arms' true momentum in the constrained rows (x, y, yaw) is

    p_arms(t) = p_nominal(t) + H(t) theta          (linear in theta, exactly)

and the whole system's momentum ``P`` in those rows changes only by what the cables and the
structural damping apply (the linearised sway of ``control/observer.py``):

    y' = M^-1 (P - p_arms),   P' = -K y - C y',   camera: z = y + b + noise

(y: platform sway (x, y, yaw); M the system's sway inertia, K the cables' pendulum stiffness,
C the damping: ``control.observer.sway_inertia_stiffness``; b where the camera sees the
equilibrium). Because ``theta`` enters linearly, the sway and the parameters together are one
linear (time-varying) system, and a Kalman filter on the joint state ``(y, P, b, theta)`` is the
exact estimator: it uses the camera's poses as they are (no differentiated noise), weighs each
frame by how much it can say about ``theta`` through the arms' motion since the last one, and
gives the parameters' covariance with it. The filter lives on the camera's time axis: each frame
is processed at its capture time (``latency`` plus its age back), with the arms' joint angles and
commanded rates of that interval (the last second is kept; one servo delay earlier, since that is
when the drives moved); ``p_nominal`` and ``H`` are evaluated once per frame and interpolated
in between.

The parameters are a random walk: the prior is the nominal model with the cell's plausible
ranges (a quarter of the range as one standard deviation), so a combination the task never
excites stays where the model put it; the covariance grows back towards the prior, never past
it. Safeguards, each counted in ``summary()``:

* bounds: every parameter is clipped to its range after each update;
* excitation: when a frame would remove less than ``min_excitation`` of the parameters' prior
  variance (the master resting, a tiny task), the parameters are held out of its update (a
  Schmidt "consider" update: the sway is corrected, the parameters and their covariance are not),
  so noise and unmodelled motion cannot pull them;
* consistency: a frame whose normalised innovation exceeds ``gate`` (chi-square, 3 degrees of
  freedom) is not used for the parameters; when more than half of the last ``CONSISTENCY_FRAMES``
  were inconsistent, the estimator freezes (holds its estimate) until they are consistent again;
* the camera: an invalid or stale estimate, or a gap between frames longer than
  ``max_frame_gap_s``, restarts the sway part of the filter (the parameters are kept), and the
  parameters wait until the sway has settled again.

What the feedforward gets is not the estimate itself but ``applied``: the estimate in the
combinations the data determined (``determined``: those whose standard deviation the data at
least halved; the rest stays nominal), followed at most ``rate_limit_per_s`` of each parameter's
range per second and only once the estimator has used ``MIN_FRAMES`` frames, so the slave's
command never jumps; the compensator writes it into
its model's inertias (``MomentumRegressor.apply``: a dozen small assignments, read by the next
mass matrix). Which combinations the data determined: ``seen_directions``.

Off the reply path: a frame's update (one regressor evaluation, one filter step: several
hundred microseconds) changes nothing of the command of the cycle that brought the frame, only
the ``applied`` estimate the following cycles use, which moves by a rate-limited step anyway.
So the compensator hands the cycle's view of the camera over with ``defer`` and the update runs
in ``take_deferred``: right after the reply is sent (``service/ahead.py``), or at the start of the
next step if nothing took it before. Either way the result is the same; the feedforward uses a
frame's estimate one cycle later than it could.

Pure: time is the sum of the ``dt`` the caller passes; the caller passes the frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsi_controller.config import CellConfig, IdentificationConfig
from rsi_controller.control.estimator import PlatformEstimate
from rsi_controller.control.observer import sway_inertia_stiffness
from rsi_controller.dynamics import CellModel
from rsi_controller.dynamics.regressor import InertialDirection, MomentumRegressor, parameter_set

FloatArray = NDArray[np.float64]

#: Arm history kept to look up the state at a frame's capture time (s).
HISTORY_S = 1.0
#: After a (re)start the sway states settle this long before the parameters use frames (s).
SETTLE_S = 3.0
#: Frames used before the applied estimate may move at all.
MIN_FRAMES = 25
#: Information (relative to the prior's) a combination needs before the feedforward uses it.
DETERMINED = 4.0
#: The determined combinations are worked out again after this many used frames (an
#: eigendecomposition: the applied estimate moves slowly, it need not be every frame).
RETARGET_FRAMES = 6
#: Window of the consistency check (frames).
CONSISTENCY_FRAMES = 25
#: Where the camera sees the equilibrium drifts this much (m, m, rad per sqrt(s)).
OFFSET_NOISE = (1e-5, 1e-5, 1e-5)
_NS = 9  # sway states: y, P, b


@dataclass(frozen=True)
class IdentifierState:
    """What ``restore`` needs to bring the identifier back to this point (compute ahead)."""

    theta: FloatArray
    covariance: FloatArray
    applied: FloatArray
    counters: tuple[int, ...]


class ModelIdentifier:
    """The estimator of the module docstring. Per cycle: ``observe`` (the camera, before the
    command) or ``defer`` (the camera, for ``take_deferred`` after the reply), then ``record``
    (the command); ``applied`` is what the feedforward should use."""

    # What a step carries to the next (control/carry.py).
    STEP_STATE = (
        "x",
        "cov",
        "applied",
        "t",
        "_count",
        "_rows",
        "used",
        "rejected",
        "low_excitation",
        "restarts",
        "_recent",
        "frozen",
        "version",
        "_target",
        "_target_at",
        "_sway_started",
        "_last_frame",
        "_last_capture",
        "_settle_until",
        "_last_inputs",
        "_deferred",
    )
    # Settings and matrices fixed at construction; the regressor's Pinocchio data is scratch
    # (written by every evaluation before it is read).
    NOT_STEP_STATE = (
        "config",
        "directions",
        "n",
        "regressor",
        "lower",
        "upper",
        "prior_std",
        "_p0",
        "_a",
        "_b",
        "_modes",
        "_servo_delay",
        "_latency",
        "_r",
        "_force_var",
        "_offset_var",
        "_meas",
        "_history",
    )

    def __init__(self, cell: CellConfig, nominal: CellModel | None = None) -> None:
        cfg: IdentificationConfig = cell.controller.identification
        self.config = cfg
        nominal = nominal if nominal is not None else CellModel(cell.model)
        self.directions: tuple[InertialDirection, ...] = parameter_set(
            cell.model,
            nominal,
            cfg.payload_mass_range,
            cfg.payload_com_range_m,
            cfg.link_mass_range,
        )
        n = self.n = len(self.directions)
        if n == 0:
            raise ValueError("identification: no parameter to identify (every range is 0)")
        self.regressor = MomentumRegressor(nominal, self.directions)
        self.lower = np.array([d.lower for d in self.directions])
        self.upper = np.array([d.upper for d in self.directions])
        self.prior_std = 0.25 * (self.upper - self.lower)
        self._p0 = np.diag(self.prior_std**2)
        inertia, stiffness = sway_inertia_stiffness(cell, nominal)
        m_inv = np.linalg.inv(inertia)
        damping = np.diag(np.asarray(cell.model.structural_damping)[[0, 1, 5]])
        z3 = np.zeros((3, 3))
        # (y, P)' = A (y, P) + B p_arms
        self._a = np.block([[z3, m_inv], [-np.diag(stiffness), -damping @ m_inv]])
        self._b = np.vstack([-m_inv, damping @ m_inv])
        lam, vec = np.linalg.eig(self._a)
        if np.min(np.abs(lam)) < 1e-9 or np.linalg.cond(vec) > 1e8:
            raise ValueError("identification: the sway model has a mode it cannot integrate")
        vec_inv = np.linalg.inv(vec)
        self._modes = (lam, vec, vec_inv, vec_inv @ self._b)
        self._servo_delay = cell.safety.servo_delay_cycles * cell.slave.cycle_s + (
            cell.safety.servo_lag_s
        )
        self._latency = cell.camera.latency_s
        self._r = np.diag(np.asarray(cfg.camera_noise, dtype=float) ** 2)
        self._force_var = np.asarray(cfg.force_noise, dtype=float) ** 2
        self._offset_var = np.asarray(OFFSET_NOISE) ** 2
        self._meas = np.hstack([np.eye(3), z3, np.eye(3), np.zeros((3, n))])
        self._history = max(8, math.ceil(HISTORY_S / cell.slave.cycle_s) + 2)
        self._rows = np.zeros((self._history, 25))  # t, q_m, qd_m, q_s, qd_s
        self.version = 0  # bumped whenever ``applied`` changes, and by reset: never reused
        self.reset()

    # ------------------------------------------------------------------ set-up

    def _step_matrices(self, h: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(Phi, Gamma0, Gamma1) of the sway over ``h`` with the arms' momentum linear in time
        (first-order hold): ``s1 = Phi s0 + Gamma0 u0 + Gamma1 (u1 - u0)``. From the modes of
        the constant sway matrix: any interval, no cache (a step leaves nothing behind that a
        step computed ahead would have to put back)."""
        lam, vec, vec_inv, vec_inv_b = self._modes
        e = np.exp(lam * h)
        phi = (vec * e) @ vec_inv
        g0 = (vec * ((e - 1.0) / lam)) @ vec_inv_b
        g1 = (vec * ((e - 1.0 - lam * h) / (lam * lam * h))) @ vec_inv_b
        return np.real(phi), np.real(g0), np.real(g1)

    def reset(self) -> None:
        """Back to the nominal model (a new RSI session)."""
        n = self.n
        self.x = np.zeros(_NS + n)
        self.cov = np.zeros((_NS + n, _NS + n))
        self.cov[_NS:, _NS:] = self._p0
        self.applied = np.zeros(n)
        self.t = 0.0
        self._count = 0
        self.used = 0
        self.rejected = 0
        self.low_excitation = 0
        self.restarts = 0
        self._recent: list[bool] = []
        self.frozen = False
        self.version += 1
        self._target: FloatArray | None = None
        self._target_at = 0
        self._deferred: tuple[PlatformEstimate | None, float] | None = None
        self._restart()

    def _restart(self) -> None:
        """Forget the sway (camera gap, restore); the parameters and their covariance stay."""
        self._sway_started = False
        self._last_frame = -1
        self._last_capture = -math.inf
        self._settle_until = math.inf
        self._last_inputs: tuple[FloatArray, FloatArray] | None = None
        keep = self.cov[_NS:, _NS:].copy()
        self.cov[:] = 0.0
        self.cov[_NS:, _NS:] = keep

    @property
    def theta(self) -> FloatArray:
        return self.x[_NS:]

    @property
    def covariance(self) -> FloatArray:
        return self.cov[_NS:, _NS:]

    # ------------------------------------------------------------------ per cycle

    def record(
        self,
        dt: float,
        q_master: ArrayLike,
        qd_master: ArrayLike,
        q_slave: ArrayLike,
        qd_slave: ArrayLike,
    ) -> None:
        """The arms' state and commanded rates of the cycle that just ended; advances time."""
        if not (dt > 0 and math.isfinite(dt)):
            return
        self.t += dt
        # axis=None: each part flattened, in one call (a fifth of the per-cycle cost of ravels).
        row = np.concatenate(([self.t], q_master, qd_master, q_slave, qd_slave), axis=None)
        if row.shape != (25,) or not math.isfinite(float(row @ row)):
            self._restart()
            return
        self._rows[self._count % self._history] = row
        self._count += 1

    def _arms_at(self, t: float) -> FloatArray | None:
        """The recorded row interpolated at time ``t`` (None: outside the kept history)."""
        n = min(self._count, self._history)
        if n < 2:
            return None
        rows = self._rows[:n]
        order = np.argsort(rows[:, 0])
        times = rows[order, 0]
        if not (times[0] <= t <= times[-1]):
            return None
        i = max(int(np.searchsorted(times, t)), 1)
        a, b = rows[order[i - 1]], rows[order[i]]
        w = (t - a[0]) / max(b[0] - a[0], 1e-12)
        return np.asarray(a + w * (b - a))

    def defer(self, est: PlatformEstimate | None) -> None:
        """Keep this cycle's view of the camera for :meth:`take_deferred` (before ``record``:
        the frame's capture time is reckoned from now)."""
        if self._deferred is not None:
            self.take_deferred()  # never dropped: the frames are used in order
        self._deferred = (est, self.t)

    @property
    def deferred(self) -> bool:
        return self._deferred is not None

    def take_deferred(self) -> bool:
        """Run :meth:`observe` on the deferred view as of the cycle it came with; True when
        ``applied`` changed."""
        if self._deferred is None:
            return False
        est, at = self._deferred
        self._deferred = None
        return self.observe(est, at)

    def observe(self, est: PlatformEstimate | None, at: float | None = None) -> bool:
        """Use the camera's newest frame if it is new, seen at time ``at`` (default: now);
        True when ``applied`` changed."""
        if est is None or not est.valid:
            if self._sway_started:
                self.restarts += 1
            self._restart()
            return False
        if est.frame_count == self._last_frame:
            return False
        capture = (self.t if at is None else at) - est.age_s - self._latency
        arms = self._arms_at(capture - self._servo_delay)
        # The tracker's own clock spans the frame interval without the arrival jitter; when a
        # frame was skipped here, only the arrival times span the interval.
        one_on = est.frame_count == self._last_frame + 1 and est.frame_dt_s > 0.0
        gap = est.frame_dt_s if one_on else capture - self._last_capture
        self._last_frame = est.frame_count
        if arms is None:
            self._restart()
            return False
        z = np.array([est.position[0], est.position[1], est.yaw], dtype=float)
        p_nom, h = self.regressor.evaluate(arms[1:7], arms[7:13], arms[13:19], arms[19:25])
        if not math.isfinite(float(z @ z) + float(p_nom @ p_nom) + float(np.sum(h * h))):
            self._restart()
            return False
        if not self._sway_started or gap > self.config.max_frame_gap_s or gap <= 0.0:
            if self._sway_started:
                self.restarts += 1
            self._start_sway(z, p_nom, h, capture)
            return False
        self._predict(gap, p_nom, h)
        self._last_capture = capture
        self._update(z, use_parameters=capture >= self._settle_until)
        return self._advance_applied(gap)

    # ------------------------------------------------------------------ the filter

    def _start_sway(self, z: FloatArray, p_nom: FloatArray, h: FloatArray, capture: float) -> None:
        """At rest where the camera sees it: P carries the arms' momentum, b = the pose."""
        x = self.x
        x[0:3] = 0.0
        x[3:6] = p_nom + h @ self.theta
        x[6:9] = z
        sigma = np.sqrt(np.diag(self._r))
        self.cov[:_NS, :] = 0.0
        self.cov[:, :_NS] = 0.0
        self.cov[0:3, 0:3] = np.diag((10.0 * sigma) ** 2)
        self.cov[3:6, 3:6] = np.diag(np.full(3, 1.0))
        self.cov[6:9, 6:9] = np.diag((10.0 * sigma) ** 2)
        self._sway_started = True
        self._last_capture = capture
        self._last_inputs = (p_nom, h)
        self._settle_until = capture + SETTLE_S

    def _predict(self, gap: float, p_nom: FloatArray, h: FloatArray) -> None:
        """Across the frame interval, the arms' momentum linear between the two frames'."""
        assert self._last_inputs is not None
        p0, h0 = self._last_inputs
        phi, g0, g1 = self._step_matrices(gap)
        n = self.n
        theta = self.theta
        # d sway / d theta over the interval: the same hold applied to H's columns.
        sens = g0 @ h0 + g1 @ (h - h0)
        self.x[:6] = phi @ self.x[:6] + g0 @ p0 + g1 @ (p_nom - p0) + sens @ theta
        f = np.eye(_NS + n)
        f[:6, :6] = phi
        f[:6, _NS:] = sens
        cov = f @ self.cov @ f.T
        cov[3:6, 3:6] += np.diag(self._force_var * gap)
        cov[6:9, 6:9] += np.diag(self._offset_var * gap)
        # Random walk of the parameters: back towards the prior, never past it.
        p_theta = cov[_NS:, _NS:] + np.diag((self.config.drift_per_s * self.prior_std) ** 2 * gap)
        cov[_NS:, _NS:] = p_theta
        scale = np.ones(_NS + n)
        scale[_NS:] = np.minimum(1.0, np.sqrt(np.diag(self._p0) / np.diag(p_theta)))
        self.cov = cov * np.outer(scale, scale)
        self._last_inputs = (p_nom, h)

    def _update(self, z: FloatArray, use_parameters: bool) -> None:
        cfg = self.config
        hm = self._meas
        cov = self.cov
        innovation = z - hm @ self.x
        s = hm @ cov @ hm.T + self._r
        gain = np.linalg.solve(s, hm @ cov).T
        nis = float(innovation @ np.linalg.solve(s, innovation))
        consistent = nis <= cfg.gate
        gain_theta = gain[_NS:]
        removed = np.diag(gain_theta @ s @ gain_theta.T) / np.diag(self._p0)
        excited = float(np.sum(removed)) >= cfg.min_excitation
        learn = use_parameters and excited and consistent
        if use_parameters and excited:
            self._recent.append(consistent)
            if len(self._recent) > CONSISTENCY_FRAMES:
                self._recent.pop(0)
            share = self._recent.count(False) / len(self._recent)
            self.frozen = len(self._recent) >= CONSISTENCY_FRAMES // 2 and share > 0.5
            if not consistent:
                self.rejected += 1
        elif use_parameters:
            self.low_excitation += 1
        if not learn or self.frozen:
            gain = gain.copy()
            gain[_NS:] = 0.0  # Schmidt: the parameters are considered, not estimated
        self.x = self.x + gain @ innovation
        self.x[_NS:] = np.clip(self.x[_NS:], self.lower, self.upper)
        # Joseph form: valid for any gain, so also for the Schmidt one.
        i_kh = np.eye(cov.shape[0]) - gain @ hm
        cov = i_kh @ cov @ i_kh.T + gain @ self._r @ gain.T
        self.cov = 0.5 * (cov + cov.T)
        if learn and not self.frozen:
            self.used += 1

    def _advance_applied(self, dt: float) -> bool:
        """Move ``applied`` towards the estimate within the rate limit (frozen: hold)."""
        if dt <= 0.0 or self.frozen or self.used < MIN_FRAMES:
            return False
        step = self.config.rate_limit_per_s * (self.upper - self.lower) * dt
        if self._target is None or self.used - self._target_at >= RETARGET_FRAMES:
            self._target, self._target_at = self.determined(), self.used
        new = self.applied + np.clip(self._target - self.applied, -step, step)
        if np.array_equal(new, self.applied):
            return False
        self.applied = new
        self.version += 1
        return True

    # ------------------------------------------------------------------ reporting

    def apply(self, model: CellModel) -> None:
        """Write ``applied`` into ``model`` (the compensator's feedforward model)."""
        self.regressor.apply(model, self.applied)

    def determined(self) -> FloatArray:
        """The estimate in the combinations the data determined (information at least
        ``DETERMINED`` times the prior's, i.e. the standard deviation halved), nominal in the
        rest: a combination the task barely excited is not handed to the feedforward."""
        values, vectors = self.seen_directions()
        keep = vectors[:, values >= DETERMINED]
        scaled = self.theta / self.prior_std
        target = self.prior_std * (keep @ (keep.T @ scaled))
        return np.asarray(np.clip(target, self.lower, self.upper))

    def seen_directions(self) -> tuple[FloatArray, FloatArray]:
        """Eigenvalues (descending) and eigenvectors of the parameters' information, relative to
        the prior's (``P0^1/2 P^-1 P0^1/2``): 1 is what the prior knew, 4 a combination whose
        standard deviation the data halved, and so on."""
        sqrt_p0 = np.diag(self.prior_std)
        info = sqrt_p0 @ np.linalg.inv(self.covariance) @ sqrt_p0
        values, vectors = np.linalg.eigh(0.5 * (info + info.T))
        order = np.argsort(values)[::-1]
        return values[order], vectors[:, order]

    def summary(self) -> dict[str, Any]:
        values, _ = self.seen_directions()
        std = np.sqrt(np.diag(self.covariance))
        return {
            "applied": {
                d.name: round(float(a), 5)
                for d, a in zip(self.directions, self.applied, strict=True)
            },
            "estimate": {
                d.name: round(float(a), 5) for d, a in zip(self.directions, self.theta, strict=True)
            },
            "std": {d.name: round(float(s), 5) for d, s in zip(self.directions, std, strict=True)},
            "used_frames": self.used,
            "rejected_frames": self.rejected,
            "low_excitation_frames": self.low_excitation,
            "restarts": self.restarts,
            "frozen": self.frozen,
            "seen_combinations": int(np.sum(values >= DETERMINED)),
        }

    def state(self) -> IdentifierState:
        return IdentifierState(
            self.theta.copy(),
            self.covariance.copy(),
            self.applied.copy(),
            (self.used, self.rejected, self.low_excitation, self.version),
        )

    def restore(self, state: IdentifierState) -> None:
        """Back to ``state`` (the sway restarts: a restore is a discontinuity in time)."""
        self.x[_NS:] = state.theta
        self.cov[_NS:, _NS:] = state.covariance
        self.applied = state.applied.copy()
        self.used, self.rejected, self.low_excitation, self.version = state.counters
        self._target = None
        self._deferred = None
        self._restart()


__all__ = ["IdentifierState", "ModelIdentifier"]
