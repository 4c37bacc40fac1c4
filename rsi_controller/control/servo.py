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
        self._setpoints: deque[list[float]] = deque([q.tolist() for _ in range(n)], maxlen=n)
        self._q: list[float] = q.tolist()  # predicted actual axes at the next packet
        self._qd: list[float] = [0.0] * q.size
        self._vmax: list[float] = [float(v) for v in model.velocity_limit]
        self._amax: list[float] = [float(a) for a in model.acceleration_limit]
        if len(self._vmax) != q.size or len(self._amax) != q.size:
            raise ValueError(f"servo model limits for {q.size} axes expected, got {model!r}")
        self._fractions = [i / SUBSTEPS for i in range(1, SUBSTEPS + 1)]
        self._prepared: tuple[list[float], list[float]] | None = None  # see prepare()

    @property
    def q(self) -> FloatArray:
        """Predicted actual axes at the next packet (rad)."""
        return np.array(self._q)

    @property
    def qd(self) -> FloatArray:
        """Their predicted velocity (rad/s)."""
        return np.array(self._qd)

    def prepare(self) -> None:
        """Compute the next :meth:`advance`'s prediction now (off the reply path).

        The cycle that ends next moves the drives towards setpoints adopted before it, never
        towards the one that cycle's own advance adds: the prediction is known a cycle early.
        It stands until the next :meth:`advance`, the only thing that changes the model."""
        q, qd = self._integrate(self._q.copy(), self._qd.copy(), shift=1)
        self._prepared = (q, qd)

    def advance(self, setpoint: ArrayLike) -> FloatArray:
        """One KRC cycle ended with ``setpoint`` in force; returns the predicted next AIPos."""
        prepared, self._prepared = self._prepared, None
        self._setpoints.append(np.asarray(setpoint, dtype=float).tolist())
        if prepared is not None:
            self._q, self._qd = prepared
        else:
            self._integrate(self._q, self._qd, shift=0)
        return np.array(self._q)

    def _integrate(
        self, q_out: list[float], qd_out: list[float], shift: int
    ) -> tuple[list[float], list[float]]:
        """The drives over one cycle, ``q_out``/``qd_out`` updated in place; ``shift`` 1: the
        cycle after the newest setpoint is added (taken one place earlier in the queue).

        Plain floats, axis by axis: six axes and six substeps are hundreds of tiny operations,
        several times cheaper than as many numpy calls (this runs for every packet of a
        streamed arm).  The arithmetic is the array form's, in the same order."""
        m = self.model
        # The cycle that just ended moved the drives towards the setpoint adopted 1 + delay
        # cycles before it ended (the newest, adopted now, is theirs 1 + delay cycles later).
        older = self._setpoints[-3 - m.delay_cycles + shift]
        newer = self._setpoints[-2 - m.delay_cycles + shift]
        h = m.cycle_s / SUBSTEPS
        gain = 1.0 / (m.lag_s + h)
        fractions = self._fractions
        for j, (o, d, vm, am) in enumerate(
            zip(older, [n - o for n, o in zip(newer, older, strict=True)], self._vmax, self._amax,
                strict=True)
        ):  # fmt: skip
            q, qd = q_out[j], qd_out[j]
            for f in fractions:
                # np.clip(x, lo, hi) = min(max(x, lo), hi), NaN passing through.
                v = ((o + d * f) - q) * gain
                v = -vm if v < -vm else v
                v = vm if v > vm else v
                a = (v - qd) / h
                a = -am if a < -am else a
                a = am if a > am else a
                qd1 = qd + a * h
                qd1 = -vm if qd1 < -vm else qd1
                qd1 = vm if qd1 > vm else qd1
                q = q + 0.5 * (qd + qd1) * h
                qd = qd1
            q_out[j], qd_out[j] = q, qd
        return q_out, qd_out

    def lead(self, q_cmd: ArrayLike) -> FloatArray:
        """How far the commanded axes are ahead of the predicted actual ones (what lag explains)."""
        lead: FloatArray = np.asarray(q_cmd, dtype=float) - np.array(self._q)
        return lead


__all__ = ["SUBSTEPS", "ServoModel", "ServoTracker"]
