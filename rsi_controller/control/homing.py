"""Slow return of the slave to its start pose (paper Eq. 17), below the camera's noise floor.

Why: the start pose is the one with the best-conditioned coupling and room on every joint.  The
feedback (Eq. 28) moves the slave to damp the platform, the feedforward to cancel the master,
and neither ever brings it back: over hours of idling (camera noise through the feedback) and
over many repetitions of a task (the feedback working against model error), the posture walks,
and a joint that reaches a soft limit loses that direction of compensation.

How: a homing velocity is added to the compensator's command, in the variant's coordinates
``z`` (so the decoupled slave keeps its joint 6 vertical)::

    z_want = -(z - z_home) / time_constant          rate-capped per joint (MAX_RATE)

and split by the coupling ``A = M_pr2' S`` of this cycle into

* its null-space part (``A z = 0``): moves the slave without any platform momentum, so it is
  free and passes in full;
* the rest, which pushes the platform: scaled down so that its momentum stays inside
  ``momentum_limit`` (x, y in N s, yaw in N m s), per component.

The cell sets that limit from what the camera cannot see: the platform's mass times a fraction
of the estimator's velocity noise (a 1 t platform, 0.3 mm / 80 ms noise: ~0.3 N s).  The result
is low-passed with ``SMOOTHING_S`` (longer than the platform's sway periods of 2-3.5 s), so the
momentum changes too slowly to excite a swing, and the limit is applied again after the filter.
Quasi-static momentum of this size moves the cable-hung platform by far less than the camera
noise: the cables take it.

In full only while the master rests (``control/rest.py``: its commanded rates below
``MASTER_REST_RATE`` for ``REST_DWELL_S``): during a task the posture error changes at the task's
own pace (strokes of a few seconds, near the platform's sway periods), and a homing rate that
follows it would push the platform at that pace; at rest it is a slow, smooth return.  Between
cars, and in every pause of a task, the slave unwinds; when the master starts again the part that
pushes the platform fades out with ``SMOOTHING_S``.  With ``while_moving`` the null-space part
keeps running during the task: it pushes nothing, so the task's pace does not matter to it, and
it undoes the walk where the walk happens (during the strokes).

Pure: the caller passes the configuration, the coupling, whether the master rests and dt.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsi_controller.control.rest import MASTER_REST_RATE, REST_DWELL_S, MasterRest

FloatArray = NDArray[np.float64]

#: Largest homing rate of any joint (rad/s): 0.5 deg/s, far below any task's rates.
MAX_RATE = math.radians(0.5)
#: Time constant of the low-pass on the homing velocity (s): several sway periods.
SMOOTHING_S = 5.0


class PostureHoming:
    """The homing velocity of one cycle (module docstring); ``reset`` sets the home pose."""

    # What a step carries to the next, and what it does not (control/carry.py).
    STEP_STATE = ("_z_rate", "_home", "_rest", "_share", "last_momentum")
    NOT_STEP_STATE = (
        "selection",
        "_to_z",
        "time_constant_s",
        "momentum_limit",
        "max_rate",
        "smoothing_s",
        "while_moving",
    )

    def __init__(
        self,
        selection: ArrayLike,
        time_constant_s: float,
        momentum_limit: ArrayLike,
        *,
        max_rate: float = MAX_RATE,
        smoothing_s: float = SMOOTHING_S,
        while_moving: bool = False,
    ) -> None:
        if not (time_constant_s > 0 and math.isfinite(time_constant_s)):
            raise ValueError(f"time_constant_s must be finite and > 0, got {time_constant_s!r}")
        limit = np.asarray(momentum_limit, dtype=float).reshape(3)
        if np.any(limit < 0) or not np.all(np.isfinite(limit)):
            raise ValueError(f"momentum_limit must be 3 finite values >= 0, got {momentum_limit!r}")
        self.selection = np.asarray(selection, dtype=float)
        self._to_z = np.linalg.pinv(self.selection)
        self.time_constant_s = float(time_constant_s)
        self.momentum_limit = limit
        self.max_rate = float(max_rate)
        self.smoothing_s = float(smoothing_s)
        self.while_moving = bool(while_moving)
        n = self.selection.shape[1]
        self._z_rate = np.zeros(n)
        self._home: FloatArray | None = None
        self._rest = MasterRest()
        self._share = 1.0
        self.last_momentum = np.zeros(3)  # momentum of the last homing velocity (diagnostics)

    @property
    def home(self) -> FloatArray | None:
        return None if self._home is None else self._home.copy()

    def reset(self, q_home: ArrayLike) -> None:
        q = np.asarray(q_home, dtype=float).reshape(6)
        if not np.all(np.isfinite(q)):
            raise ValueError(f"home pose must be 6 finite joint angles, got {q_home!r}")
        self._home = q.copy()
        self._z_rate[:] = 0.0
        self._rest.reset()
        self._share = 1.0
        self.last_momentum = np.zeros(3)

    def step(
        self,
        q_slave: FloatArray,
        m_pr2_rows: FloatArray,
        dt: float,
        master_rate: float = 0.0,
    ) -> FloatArray | None:
        """Joint rates (6) of this cycle's homing, and its momentum in ``last_momentum``; None
        when there is none (no home pose yet, or the master moves and the homing has faded out).

        ``master_rate``: the largest commanded master joint rate this cycle (rad/s).
        """
        if self._home is None:
            return None
        resting = self._rest.step(master_rate, dt)
        if not resting and not self.while_moving and not np.any(np.abs(self._z_rate) > 1e-12):
            # The master moves and the homing has faded out: nothing to compute.
            self._z_rate[:] = 0.0
            self.last_momentum = np.zeros(3)
            return None
        coupling = m_pr2_rows @ self.selection
        if resting or self.while_moving:
            error = self._to_z @ (q_slave - self._home)
            want = np.clip(-error / self.time_constant_s, -self.max_rate, self.max_rate)
            want = self._within_limit(want, coupling, 1.0 if resting else 0.0)
        else:
            want = np.zeros_like(self._z_rate)
        alpha = dt / (self.smoothing_s + dt)
        # The share of the momentum limit the rate may use: all of it at rest, fading out with
        # the rate itself once the master moves (what stays then is the null-space part).
        self._share = 1.0 if resting else self._share * (1.0 - alpha)
        self._z_rate += alpha * (want - self._z_rate)
        self._z_rate[:] = self._within_limit(self._z_rate, coupling, self._share)
        self.last_momentum = coupling @ self._z_rate
        return np.asarray(self.selection @ self._z_rate)

    def _within_limit(
        self, z_rate: FloatArray, coupling: FloatArray, share: float = 1.0
    ) -> FloatArray:
        """Keep the null-space part of ``z_rate``; scale the rest into ``share`` of the
        momentum limit (0: the null-space part alone)."""
        try:
            gram = coupling @ coupling.T
            range_part = coupling.T @ np.linalg.solve(gram, coupling @ z_rate)
        except np.linalg.LinAlgError:
            range_part = z_rate  # a singular coupling: treat all of it as momentum-carrying
        free = z_rate - range_part
        momentum = coupling @ range_part
        scale = 1.0
        for m, lim in zip(np.abs(momentum).tolist(), self.momentum_limit.tolist(), strict=True):
            if m > share * lim:
                scale = min(scale, share * lim / m)
        out = free + scale * range_part
        return out if math.isfinite(float(out @ out)) else np.zeros_like(z_rate)


__all__ = ["MASTER_REST_RATE", "MAX_RATE", "REST_DWELL_S", "SMOOTHING_S", "PostureHoming"]
