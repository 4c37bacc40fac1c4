"""The master at rest: when it counts as resting, and the feedback's gain while it does.

Why a lower gain at rest.  With the master resting the platform has nothing to be damped from
but what comes from outside, and the camera's noise (0.3 mm / 0.2 mrad a frame in the bundled
cell) is larger than anything it sees: measured on the emulator at rest, the full feedback turned
that noise into 0.07 mm RMS of sway (0.002 mm without feedback) and into slave posture that
follows it, joint 6 most (1.5 deg RMS: the x/y feedback turns A1, and A6 cancels A1's yaw at
about ten times its angle).  The feedback's integral of a noise-only signal moves the slave and
the platform and damps nothing, so acting on it at full gain only costs.

``NoiseFloorGain``: per axis (x, y, yaw) a factor on the feedback's integration increments,
``rest_gain`` while the master rests and what the camera sees of the platform's motion is within
its noise floor, 1 otherwise.  The evidence is the platform's measured position about its slow
mean (``MEAN_S``, longer than the sway periods, so a swing stays in the deviation), squared and
averaged over ``WINDOW_S`` in units of the camera's noise variance: about 1 on noise alone, 1 +
A^2 / (2 sigma^2) with a sway of amplitude A on top.  The gain rises at once towards 1 between
``QUIET_BELOW`` and ``MOVING_ABOVE`` (a swing of about 1.4-2.5 sigma in amplitude: 0.4-0.7 mm,
0.3-0.5 mrad with the bundled camera) and falls back over ``FALL_S``.  Position and not velocity:
at the sway periods (2-3.5 s) a frame's velocity noise (its finite difference over 80 ms) is
many times larger than the velocity of such a swing, so the position sees it far sooner.

The factor scales increments, not the integral: the feedback's momentum never steps, and every
gain in (0, 1] is still a damper (Eq. 23 with a smaller, positive K_d), so the law stays passive.
When the master moves the gain is 1 at once: the task is what the feedback is there for.

Pure: the caller passes the camera estimate, whether the master rests and dt.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsi_controller.control.estimator import PlatformEstimate

FloatArray = NDArray[np.float64]

#: The master counts as resting below this commanded rate on every joint (rad/s) ...
MASTER_REST_RATE = 1e-4
#: ... for this long (s).
REST_DWELL_S = 1.0
#: Time constant of the platform's slow mean position (s): several sway periods.
MEAN_S = 10.0
#: Averaging time of the squared deviation (s): about one sway period.
WINDOW_S = 2.0
#: The squared deviation in noise variances: quiet below, moving above (the ramp between).
QUIET_BELOW = 2.0
MOVING_ABOVE = 4.0
#: Time constant (s) of the gain's return to ``rest_gain`` once the platform is quiet again.
FALL_S = 5.0


class MasterRest:
    """Whether the master has rested (commanded rates below ``MASTER_REST_RATE``) for
    ``REST_DWELL_S``; ``step`` once per slave cycle."""

    # What a step carries to the next (control/carry.py).
    STEP_STATE = ("rest_for_s",)
    NOT_STEP_STATE = ()

    def __init__(self) -> None:
        self.rest_for_s = 0.0

    def reset(self) -> None:
        self.rest_for_s = 0.0

    def step(self, master_rate: float, dt: float) -> bool:
        """``master_rate``: the largest commanded master joint rate this cycle (rad/s)."""
        self.rest_for_s = self.rest_for_s + dt if master_rate < MASTER_REST_RATE else 0.0
        return self.rest_for_s >= REST_DWELL_S


class NoiseFloorGain:
    """The feedback's per-axis gain factor at rest (module docstring)."""

    # What a step carries to the next, and what it does not (control/carry.py).
    STEP_STATE = ("gain", "evidence", "_mean", "_frame")
    NOT_STEP_STATE = ("rest_gain", "_inv_var")

    def __init__(self, rest_gain: float, camera_noise: ArrayLike) -> None:
        if not (0.0 < rest_gain <= 1.0):
            raise ValueError(f"rest_gain must be in (0, 1], got {rest_gain!r}")
        noise = np.asarray(camera_noise, dtype=float).reshape(3)
        if not (np.all(noise > 0) and np.all(np.isfinite(noise))):
            raise ValueError(f"camera_noise must be 3 finite values > 0, got {camera_noise!r}")
        self.rest_gain = float(rest_gain)
        self._inv_var = (1.0 / noise**2).tolist()
        self.gain = np.ones(3)
        self.evidence = np.ones(3)  # the squared deviation in noise variances (diagnostics)
        self._mean: list[float] | None = None
        self._frame = -1

    def reset(self) -> None:
        self.gain[:] = 1.0
        self.evidence[:] = 1.0
        self._mean = None
        self._frame = -1

    def step(self, estimate: PlatformEstimate | None, resting: bool, dt: float) -> FloatArray:
        """This cycle's gain factors (x, y, yaw); ``estimate`` None or invalid: no evidence."""
        if estimate is not None and estimate.valid and estimate.frame_count != self._frame:
            self._frame = estimate.frame_count
            self._observe(estimate)
        if not resting:
            self.gain[:] = 1.0
            return self.gain
        fall = dt / (FALL_S + dt)
        span = MOVING_ABOVE - QUIET_BELOW
        gains = self.gain.tolist()
        for i, e in enumerate(self.evidence.tolist()):
            share = min(max((e - QUIET_BELOW) / span, 0.0), 1.0)
            target = self.rest_gain + (1.0 - self.rest_gain) * share
            gains[i] = target if target >= gains[i] else gains[i] + fall * (target - gains[i])
        self.gain[:] = gains
        return self.gain

    def _observe(self, estimate: PlatformEstimate) -> None:
        pose = [float(estimate.position[0]), float(estimate.position[1]), estimate.yaw]
        if not all(math.isfinite(x) for x in pose):
            return
        if self._mean is None:
            self._mean = pose
            return
        span = estimate.frame_dt_s if estimate.frame_dt_s > 0.0 else 0.0
        to_mean = span / (MEAN_S + span)
        to_window = span / (WINDOW_S + span)
        evidence = self.evidence.tolist()
        for i, x in enumerate(pose):
            d = x - self._mean[i]
            if i == 2:
                d = math.remainder(d, math.tau)  # yaw wraps
            self._mean[i] += to_mean * d
            evidence[i] += to_window * (d * d * self._inv_var[i] - evidence[i])
        self.evidence[:] = evidence


__all__ = [
    "MASTER_REST_RATE",
    "REST_DWELL_S",
    "MasterRest",
    "NoiseFloorGain",
]
