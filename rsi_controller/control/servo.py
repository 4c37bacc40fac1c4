"""What the KRC's drives do with the setpoints they are given: the servo model of the cell.

A KRC applies a correction at the end of the interpolation cycle it answers; the drives see that
setpoint ``delay_cycles`` cycles after the next one, fine-interpolated linearly across the cycle
(a reply to cycle k is the drives' target over cycle k + 1 + delay_cycles), and follow
it through a position loop of time constant ``lag_s``, within the arm's rated velocity and
acceleration. The actual axes (AIPos) therefore trail the commanded ones by about
``v ((1 + delay_cycles) cycle + lag)``, more where a drive is at its acceleration limit (a cycle
the KRC did not apply is a velocity step the drives take at that limit). :class:`ServoTracker`
runs that model on the setpoints the service believes the KRC applied and predicts the next
AIPos: a reading far from the prediction means the KRC did not apply what it was sent.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Integration steps per interpolation cycle (2 ms at 12 ms: the drives' limits bind inside it).
SUBSTEPS = 6


@dataclass(frozen=True)
class ServoModel:
    cycle_s: float
    delay_cycles: int = 1
    lag_s: float = 0.012
    velocity_limit: tuple[float, ...] = field(default=(math.inf,) * 6)  # rad/s
    acceleration_limit: tuple[float, ...] = field(default=(math.inf,) * 6)  # rad/s^2

    def __post_init__(self) -> None:
        if not self.cycle_s > 0 or self.delay_cycles < 0 or self.lag_s < 0:
            raise ValueError(f"invalid servo model {self!r}")


class ServoTracker:
    """The predicted actual axes of one arm, one cycle at a time."""

    def __init__(self, model: ServoModel, q0: ArrayLike) -> None:
        self.model = model
        q = np.array(q0, dtype=float)
        n = model.delay_cycles + 3
        self._setpoints: deque[FloatArray] = deque([q.copy() for _ in range(n)], maxlen=n)
        self.q = q.copy()  # predicted actual axes at the next packet
        self.qd = np.zeros_like(q)
        self._vmax = np.asarray(model.velocity_limit, dtype=float)
        self._amax = np.asarray(model.acceleration_limit, dtype=float)

    def advance(self, setpoint: ArrayLike) -> FloatArray:
        """One KRC cycle ended with ``setpoint`` in force; returns the predicted next AIPos."""
        m = self.model
        self._setpoints.append(np.array(setpoint, dtype=float))
        # The cycle that just ended moved the drives towards the setpoint adopted 1 + delay
        # cycles before it ended (the newest, adopted now, is theirs 1 + delay cycles later).
        older = self._setpoints[-3 - m.delay_cycles]
        newer = self._setpoints[-2 - m.delay_cycles]
        h = m.cycle_s / SUBSTEPS
        gain = 1.0 / (m.lag_s + h)
        q, qd = self.q, self.qd
        vmax, amax = self._vmax, self._amax
        for i in range(1, SUBSTEPS + 1):
            target = older + (newer - older) * (i / SUBSTEPS)
            v_want = np.clip((target - q) * gain, -vmax, vmax)
            qd1 = np.clip(qd + np.clip((v_want - qd) / h, -amax, amax) * h, -vmax, vmax)
            q = q + 0.5 * (qd + qd1) * h
            qd = qd1
        self.q, self.qd = q, qd
        return q

    def lead(self, q_cmd: ArrayLike) -> FloatArray:
        """How far the commanded axes are ahead of the predicted actual ones (what lag explains)."""
        lead: FloatArray = np.asarray(q_cmd, dtype=float) - self.q
        return lead


__all__ = ["SUBSTEPS", "ServoModel", "ServoTracker"]
