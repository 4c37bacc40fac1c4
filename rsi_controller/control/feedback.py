"""Passivity-based damping of the platform's sway (paper III-C, Eq. 20-28).

The slave damps the platform by pushing on it with ``v = -K_d y_dot`` (Eq. 22), which makes the
platform's energy fall as ``H_dot = -y_dot' K_d y_dot`` (Eq. 23).  The push is the reaction of
the slave's momentum change (Eq. 24), so the slave's momentum in the constrained rows must grow
as ``d/dt (M_pr2' qd2) = K_d y_dot``.  Integrated, that is Eq. 28::

    M_pr2' qd2_fb = p_fb,    p_fb = integral of K_d (vx, vy, wz)_measured dt

This module integrates the feedback *momentum* ``p_fb`` (N s for x, y; N m s for yaw) and leaves
the mapping to joint rates to the caller: through the variant's slave coupling at the current
configuration (``min_energy_solution``: the decoupled equivalent of ``M_pr2^-1`` for the
decoupled variant), or as an extra target in the feedforward QP (combine mode ``qp``).  Keeping
the integrator in momentum space makes the two combine modes the same law, and keeps the state
meaningful while the coupling matrix changes with the slave's posture.

Timing: the camera delivers a pose every 80 ms, 60 ms late; the estimator differentiates and
low-pass filters it (``control.estimator``).  The controller runs every 12 ms and integrates
the *latest* estimate each cycle (zero-order hold): between frames the same velocity is
integrated about seven times, which is what a continuous integrator fed by a held signal does.
The lag this adds (about half a camera period on top of latency and filter) is a few tens of
degrees of phase at the 3.5 s sway and 2 s yaw periods: the damping stays positive.

Held samples are integrated over the tracker's time, not the controller's: a sample is held for
a whole number of 12 ms cycles (six or seven per 80 ms frame, by arrival jitter), so the held
integral of a velocity noise sample is off by up to a cycle's worth, and these errors add up as
a random walk of ``p_fb`` that the slave's posture integrates once more (with the master at
rest, tens of degrees of joint 6 in a minute).  Each sample is integrated for
exactly ``dt_k``, the interval its finite difference spans: not beyond it when its successor
is late (a stalled tracker), and the rest of it in the cycle its successor arrives when that is
early. The integral of the differenced velocities then telescopes to the displacement seen by
the camera, whose noise does not accumulate, and no late correction makes a momentum step.

Additions to the paper's law, each for a reason:

* leak ``feedback_leak_per_s``: ``p_fb`` decays with this rate, so a bias in the measured
  velocity (camera calibration, a slow drift) cannot make the slave walk off to its limits;
* anti-windup (conditional integration): when the last command could not deliver the momentum
  asked for (the slave saturated), components of the increment that would ask for even more in
  the unmet direction are not integrated;
* increment gain (0..1 per axis, ``control/rest.py``): lower while the master rests and the
  camera sees nothing above its noise floor, where the full law only turns noise into motion;
* gain scale (0..1, from the service): ramps the feedback out when the camera is lost.  Without
  a valid estimate nothing is integrated; at scale 0 the integrator is cleared so a later
  re-engagement starts from rest.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class PassivityFeedback:
    """The integrator of Eq. 28 in momentum space (x, y, rz), with leak and anti-windup."""

    # What a step carries to the next, and what it does not (control/carry.py).
    STEP_STATE = (
        "momentum",
        "_output",
        "frozen_components",
        "_held_frame",
        "_held_velocity",
        "_held_span_s",
        "_held_for_s",
    )
    NOT_STEP_STATE = ("kd", "leak_per_s", "_kd_list", "anti_windup")

    def __init__(self, kd: ArrayLike, leak_per_s: float = 0.0, anti_windup: bool = True) -> None:
        self.kd = np.asarray(kd, dtype=float).reshape(3)
        if np.any(self.kd < 0) or not np.all(np.isfinite(self.kd)):
            raise ValueError(f"kd must be three finite non-negative gains, got {kd!r}")
        if not (leak_per_s >= 0 and math.isfinite(leak_per_s)):
            raise ValueError(f"leak_per_s must be finite and >= 0, got {leak_per_s!r}")
        self.leak_per_s = float(leak_per_s)
        self._kd_list: list[float] = self.kd.tolist()
        self.anti_windup = anti_windup
        self.momentum = np.zeros(3)  # p_fb: the integral of K_d * velocity
        self._output = np.zeros(3)
        self.frozen_components = 0  # cycles x components skipped by anti-windup (diagnostics)
        # The held sample: its frame count, velocity, the interval it spans, time integrated.
        self._held_frame: int | None = None
        self._held_velocity = [0.0, 0.0, 0.0]
        self._held_span_s = 0.0
        self._held_for_s = 0.0

    @property
    def target(self) -> FloatArray:
        """The last step's momentum target ``scale * p_fb`` (a copy)."""
        return self._output.copy()

    def reset(self) -> None:
        self.momentum[:] = 0.0
        self._output[:] = 0.0
        self._held_frame = None
        self._held_for_s = 0.0

    def step(
        self,
        velocity: FloatArray | None,
        dt: float,
        gain_scale: float = 1.0,
        unmet_last: FloatArray | None = None,
        frame: int | None = None,
        frame_span_s: float = 0.0,
        extra_velocity: FloatArray | None = None,
        increment_gain: FloatArray | None = None,
    ) -> FloatArray:
        """Advance one control cycle; returns the feedback momentum target ``scale * p_fb``.

        ``velocity``: the latest platform velocity (vx, vy, wz), or None without a valid
        estimate.  ``unmet_last``: momentum the previous command failed to deliver (target minus
        achieved, including this feedback's own share), for anti-windup.  ``frame``,
        ``frame_span_s``: the sample's frame count and the tracker time it spans; with them, a
        sample's integral is corrected to its span when the next one arrives (module docstring).
        ``extra_velocity``: a per-cycle addition to the held sample (the observer's prediction
        of what changed since the sample was taken), integrated over this cycle only.
        ``increment_gain``: per-axis factors (0..1) on this cycle's increment (the gain at rest,
        ``control/rest.py``); the integral itself is not scaled, so it never steps.
        """
        scale = min(max(float(gain_scale), 0.0), 1.0)
        if scale == 0.0:
            self.reset()
            return self._output
        # Three components: plain float arithmetic (per-cycle hot path).
        decay = math.exp(-self.leak_per_s * dt) if self.leak_per_s > 0.0 else 1.0
        p = [m * decay for m in self.momentum.tolist()]
        if velocity is None:
            self._held_frame = None
        else:
            v_now = np.asarray(velocity).tolist()
            weight = dt  # how long this cycle integrates the held sample
            catch_up = 0.0  # the rest of the previous sample's span, when it ended early
            if frame is not None:
                if frame != self._held_frame:
                    if self._held_frame is not None and self._held_span_s > 0.0:
                        catch_up = max(self._held_span_s - self._held_for_s, 0.0)
                    self._held_frame = frame
                    self._held_velocity, previous = v_now, self._held_velocity
                    self._held_span_s = frame_span_s if math.isfinite(frame_span_s) else 0.0
                    self._held_for_s = 0.0
                else:
                    previous = self._held_velocity
                if self._held_span_s > 0.0:
                    # A sample stands for its span: a late successor does not extend it.
                    weight = min(dt, max(self._held_span_s - self._held_for_s, 0.0))
                self._held_for_s += dt
            else:
                previous = v_now
            increment = [
                k * (v * weight + p * catch_up)
                for k, v, p in zip(self._kd_list, v_now, previous, strict=True)
            ]
            if extra_velocity is not None:
                increment = [
                    a + k * e * dt
                    for a, k, e in zip(
                        increment, self._kd_list, extra_velocity.tolist(), strict=True
                    )
                ]
            if increment_gain is not None:
                increment = [a * g for a, g in zip(increment, increment_gain.tolist(), strict=True)]
            if all(math.isfinite(x) for x in increment):
                if self.anti_windup and unmet_last is not None:
                    # The slave could not follow the target: keep the integrator from asking
                    # for more in the direction it already fails to deliver.
                    for i, u in enumerate(unmet_last.tolist()):
                        if increment[i] * u > 0.0:
                            increment[i] = 0.0
                            self.frozen_components += 1
                p = [a + b for a, b in zip(p, increment, strict=True)]
        self.momentum[:] = p
        self._output[:] = [x * scale for x in p]
        return self._output


__all__ = ["PassivityFeedback"]
