"""How a stop unfolds, so the slave can compensate it: the master's braking and the ramp length.

Two facts drive every stop of the cell:

* a master whose link is lost is braked by its own KRC (no correction arrives, so the RSI part
  of its setpoint holds, or its KRL motion runs on until RSI breaks off after ``Timeout``
  cycles); the service only knows its last motion and the braking profile it assumes, a
  constant deceleration per joint (:func:`braking_state`);
* a master the service ramps down must not decelerate faster than the slave can follow with
  its own acceleration box, or the slave falls behind and the platform takes the difference
  (:func:`ramp_cycles_for_slave`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def braking_state(
    q0: ArrayLike,
    qd0: ArrayLike,
    deceleration: ArrayLike,
    elapsed_s: float,
    coast_s: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """Position and velocity ``elapsed_s`` after the last known state (``q0``, ``qd0``).

    The arm keeps ``qd0`` for ``coast_s`` (a KRL motion until RSI breaks off), then every joint
    decelerates at its ``deceleration`` (> 0) to rest and stays there.
    """
    q0a = np.asarray(q0, dtype=float)
    v0 = np.asarray(qd0, dtype=float)
    a = np.asarray(deceleration, dtype=float)
    t = max(0.0, float(elapsed_s))
    coast = min(t, max(0.0, coast_s))
    tb = t - coast
    speed = np.abs(v0)
    t_stop = speed / a
    tb_eff = np.minimum(tb, t_stop)
    travelled = speed * tb_eff - 0.5 * a * tb_eff * tb_eff
    sign = np.sign(v0)
    q = q0a + v0 * coast + sign * travelled
    qd = sign * np.maximum(speed - a * tb, 0.0)
    return q, qd


def ramp_cycles_for_slave(
    qd_slave: ArrayLike, slave_acceleration: ArrayLike, dt: float, minimum: int
) -> int:
    """Cycles a linear master ramp to rest needs so the slave's compensation can follow it.

    The slave's compensating velocity scales with the master's; shedding ``qd_slave`` in ``n``
    cycles asks ``|qd_slave| / (n dt)`` of each slave joint. Twice the bare minimum leaves room
    for the posture changing under the ramp and for the feedback's share.
    """
    need = np.abs(np.asarray(qd_slave, dtype=float)) / (np.asarray(slave_acceleration) * dt)
    return max(int(minimum), math.ceil(2.0 * float(np.max(need, initial=0.0))))


#: A stop that has not brought an arm exactly to rest after this many cycles beyond its planned
#: length ends anyway (Stop=1): a compensation that never settles to exactly zero must not hold
#: the session open.
STOP_SLACK_CYCLES = 100
#: Once the master is at rest in a stop, the feedback keeps damping the platform this long
#: before it ramps out, so the stop does not leave the platform swinging with what the task had
#: put into it ...
STOP_SETTLE_S = 2.0
#: ... and then ramps out over this long (in a stop, and whenever the camera is lost). Ramping
#: the gain out unwinds the feedback momentum p_fb: the slave hands it back to the platform.
#: Handed back over a time T, a sway mode of period P takes |sin(x) / x|, x = pi T / P, of the
#: kick an instant hand-back would give: 0.87 of it over 1 s for the 3.5 s sway, 0.12 over 4 s
#: (and nearly nothing of the 2 s yaw). Noise-driven sway also scales with the gain, so a slow
#: ramp leaves the free platform with less energy than switching the damping off.
STOP_FEEDBACK_RAMP_S = 4.0
#: The feedback comes back in over this long: its integrator starts from zero, so there is
#: nothing to give back and the damping returns within a sway period.
FEEDBACK_RAMP_IN_S = 1.0


def ramp_feedback(scale: float, target: float, dt: float, stopping: bool) -> float:
    """The feedback's gain scale one cycle on towards ``target`` (0 or 1).

    Out (camera lost, or a stop's settling over) always over STOP_FEEDBACK_RAMP_S; in over
    FEEDBACK_RAMP_IN_S, except in a stop, which does everything slowly.
    """
    if target > scale:
        return min(target, scale + dt / (STOP_FEEDBACK_RAMP_S if stopping else FEEDBACK_RAMP_IN_S))
    return max(target, scale - dt / STOP_FEEDBACK_RAMP_S)


@dataclass
class StopPlan:
    """One stop, in cycles: the master's ramp, the feedback's settling, the bound on it all."""

    master_ramp_cycles: int
    settle_cycles: int
    bound_cycles: int
    master_rest_cycles: int = 0  # slave cycles of the stop with the master at rest

    @classmethod
    def plan(
        cls, qd_slave: ArrayLike, slave_acceleration: ArrayLike, dt: float, ramp_cycles: int
    ) -> StopPlan:
        master = ramp_cycles_for_slave(qd_slave, slave_acceleration, dt, ramp_cycles)
        feedback = math.ceil((STOP_SETTLE_S + STOP_FEEDBACK_RAMP_S) / dt)
        return cls(
            master_ramp_cycles=master,
            settle_cycles=math.ceil(STOP_SETTLE_S / dt),
            bound_cycles=master + feedback + ramp_cycles + STOP_SLACK_CYCLES,
        )

    @property
    def feedback_on(self) -> bool:
        return self.master_rest_cycles < self.settle_cycles


__all__ = [
    "FEEDBACK_RAMP_IN_S",
    "STOP_FEEDBACK_RAMP_S",
    "STOP_SETTLE_S",
    "STOP_SLACK_CYCLES",
    "StopPlan",
    "braking_state",
    "ramp_cycles_for_slave",
    "ramp_feedback",
]
