"""Joint boxes -> per-cycle velocity bounds (paper Eq. 12-16), the increment cap and the last check.

The controller commands one velocity per cycle and the KRC integrates it (Eq. 15), so every joint
constraint becomes an interval on this cycle's velocity:

* velocity (Eq. 13): ``|qd| <= v_max`` and ``|qd| dt <= increment_cap``;
* acceleration (Eq. 14 with Eq. 16): ``|qd - qd_prev| <= a_max dt``;
* position (Eq. 12 with Eq. 15), strengthened so the joint can always still brake to a stop
  inside its range: after this cycle's step ``qd dt`` the remaining distance must hold the
  stopping distance ``qd^2 / (2 a_max)``.  Solving ``qd dt + qd^2/(2 a) <= d`` for the distance
  ``d`` to the limit gives :func:`braking_speed`.  A bound of that form is consistent from cycle
  to cycle: commanding exactly the braking speed leaves the next cycle's braking speed at least
  ``qd - a dt``, which the acceleration box still reaches, so the boxes never contradict each
  other for a command that respected them in the previous cycle.

When they do contradict (a state that did not come from this planner: a start outside the
range, a velocity above the box), the kinematic box (velocity and acceleration: what the KRC
itself enforces) wins and the bound collapses onto its edge nearest the position-safe side, so
the command still heads back inside.  The result is never an empty interval.

:func:`check_command` is the last gate a command passes: it lists every violation in words,
for the compensator's diagnostics and for the service's safety layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsi_controller.config import JointLimits

FloatArray = NDArray[np.float64]

#: Slack granted by :func:`check_command` for floating point (relative to each limit).
CHECK_RTOL = 1e-7


@dataclass(frozen=True)
class LimitArrays:
    """A :class:`JointLimits` as numpy arrays, built once (the per-cycle code reads these)."""

    lower: FloatArray
    upper: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    increment_cap: FloatArray

    def as_lists(self) -> tuple[list[float], list[float], list[float], list[float], list[float]]:
        """The boxes as Python lists (cached): the per-cycle scalar loops read these."""
        cached: tuple[list[float], ...] | None = self.__dict__.get("_lists")
        if cached is None:
            cached = tuple(
                a.tolist()
                for a in (
                    self.lower,
                    self.upper,
                    self.velocity,
                    self.acceleration,
                    self.increment_cap,
                )
            )
            object.__setattr__(self, "_lists", cached)
        return cached  # type: ignore[return-value]

    @classmethod
    def from_limits(cls, limits: JointLimits) -> LimitArrays:
        arrays = [
            np.asarray(x, dtype=float)
            for x in (
                limits.lower,
                limits.upper,
                limits.velocity,
                limits.acceleration,
                limits.increment_cap,
            )
        ]
        for a in arrays:
            a.setflags(write=False)
        lower, upper, velocity, acceleration, cap = arrays
        if (
            np.any(lower >= upper)
            or np.any(velocity <= 0)
            or np.any(acceleration <= 0)
            or np.any(cap <= 0)
        ):
            raise ValueError(
                "joint limits must have lower < upper and positive velocity, "
                "acceleration and increment cap"
            )
        return cls(lower, upper, velocity, acceleration, cap)


def as_arrays(limits: LimitArrays | JointLimits) -> LimitArrays:
    """The boxes as :class:`LimitArrays` (a :class:`JointLimits` is converted; build it once
    with :meth:`LimitArrays.from_limits` for per-cycle use)."""
    return limits if isinstance(limits, LimitArrays) else LimitArrays.from_limits(limits)


def braking_speed(distance: FloatArray, acceleration: FloatArray, dt: float) -> FloatArray:
    """Largest speed towards a limit ``distance`` away that can still stop before it.

    Solves ``v dt + v^2 / (2 a) = d`` for ``v >= 0``; a non-positive distance (at or beyond the
    limit) gives ``d / dt``: go back to the limit within one cycle, acceleration permitting.
    """
    d = np.maximum(distance, 0.0)
    a = acceleration
    v = a * (np.sqrt(dt * dt + 2.0 * d / a) - dt)
    return np.where(distance > 0.0, v, distance / dt)


@dataclass
class CycleBounds:
    """This cycle's velocity interval per joint and which constraint set each side."""

    lower: FloatArray
    upper: FloatArray
    #: per joint: the position (braking) bound is the tighter one on the lower/upper side
    position_lower: NDArray[np.bool_]
    position_upper: NDArray[np.bool_]
    #: per joint: position and kinematic boxes contradicted; the kinematic box won
    conflict: NDArray[np.bool_]


def velocity_bounds(
    q: ArrayLike, qd_prev: ArrayLike, limits: LimitArrays | JointLimits, dt: float
) -> CycleBounds:
    """The velocity interval of each joint for the next cycle (see the module docstring)."""
    limits = as_arrays(limits)
    if not dt > 0.0 or not math.isfinite(dt):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    # Six joints: plain float arithmetic is several times faster than numpy's per-call overhead
    # and this runs every cycle of both arms.
    qs = np.asarray(q, dtype=float).tolist()
    qd_prevs = np.asarray(qd_prev, dtype=float).tolist()
    lows, ups, vels, accs, caps = limits.as_lists()
    n = len(lows)
    if len(qs) != n or len(qd_prevs) != n:
        raise ValueError(f"q and qd_prev must have {n} entries, got {len(qs)} and {len(qd_prevs)}")
    lo_out = [0.0] * n
    hi_out = [0.0] * n
    pos_lo_flag = [False] * n
    pos_hi_flag = [False] * n
    conflict = [False] * n
    sqrt = math.sqrt
    # Conditional expressions pick what min/max would (ties included), without their calls.
    for i in range(n):
        qi = qs[i]
        qdp = qd_prevs[i]
        a = accs[i]
        vel, cap_rate = vels[i], caps[i] / dt
        v_max = cap_rate if cap_rate < vel else vel  # min(vel, cap_rate)
        dv = a * dt
        slower, faster = qdp - dv, qdp + dv
        kin_lo = slower if slower > -v_max else -v_max  # max(-v_max, slower)
        kin_hi = faster if faster < v_max else v_max  # min(v_max, faster)
        if kin_lo > kin_hi:
            # A previous velocity above the box: decelerate as hard as allowed.
            kin_lo = kin_hi = qdp - dv if qdp > 0.0 else qdp + dv
        d_up = ups[i] - qi
        pos_hi = a * (sqrt(dt * dt + 2.0 * d_up / a) - dt) if d_up > 0.0 else d_up / dt
        d_lo = qi - lows[i]
        pos_lo = -(a * (sqrt(dt * dt + 2.0 * d_lo / a) - dt)) if d_lo > 0.0 else -d_lo / dt
        lo = kin_lo if kin_lo > pos_lo else pos_lo
        hi = kin_hi if kin_hi < pos_hi else pos_hi
        if lo > hi:
            # Keep the kinematic box, take its edge nearest to the position-safe interval.
            conflict[i] = True
            lo = hi = kin_lo if pos_hi < kin_lo else kin_hi
        lo_out[i] = lo
        hi_out[i] = hi
        pos_lo_flag[i] = pos_lo >= kin_lo
        pos_hi_flag[i] = pos_hi <= kin_hi
    return CycleBounds(
        lower=np.array(lo_out),
        upper=np.array(hi_out),
        position_lower=np.array(pos_lo_flag),
        position_upper=np.array(pos_hi_flag),
        conflict=np.array(conflict),
    )


def clip_velocity(qd: ArrayLike, bounds: CycleBounds) -> FloatArray:
    """``qd`` clipped into this cycle's interval; NaN entries become the value nearest zero."""
    qd_arr = np.asarray(qd, dtype=float)
    safe = np.where(np.isfinite(qd_arr), qd_arr, 0.0)
    return np.minimum(np.maximum(safe, bounds.lower), bounds.upper)


def stopping_velocity(bounds: CycleBounds) -> FloatArray:
    """The admissible velocity nearest zero: the fallback command (decelerate, stay in limits)."""
    return np.minimum(np.maximum(0.0, bounds.lower), bounds.upper)


def clip_increment(increment: ArrayLike, limits: LimitArrays | JointLimits) -> FloatArray:
    """The per-cycle increment cap: the very last clip before a command leaves the controller."""
    limits = as_arrays(limits)
    inc = np.asarray(increment, dtype=float)
    inc = np.where(np.isfinite(inc), inc, 0.0)
    clipped: FloatArray = np.clip(inc, -limits.increment_cap, limits.increment_cap)
    return clipped


def finalize_velocity(
    qd_desired: ArrayLike, bounds: CycleBounds, limits: LimitArrays | JointLimits, dt: float
) -> tuple[FloatArray, FloatArray, float]:
    """Clip into this cycle's interval, then the increment cap: ``(qd, increment, max change)``.

    The same as :func:`clip_velocity` followed by :func:`clip_increment`, in one scalar loop
    (per-cycle hot path).  ``max change`` is the largest |qd - qd_desired| (NaN counts as inf).
    """
    limits = as_arrays(limits)
    desired = np.asarray(qd_desired, dtype=float).tolist()
    los = bounds.lower.tolist()
    his = bounds.upper.tolist()
    caps = limits.as_lists()[4]
    n = len(caps)
    qd_out = [0.0] * n
    inc_out = [0.0] * n
    change = 0.0
    # Conditional expressions instead of min/max calls: the same values (each picks what
    # min/max would, ties included), without twenty-four builtin calls per cycle.
    for i in range(n):
        want = desired[i]
        if not math.isfinite(want):
            change = math.inf
            want = 0.0
        lo, hi, cap = los[i], his[i], caps[i]
        v = lo if lo > want else want  # max(want, lo)
        v = hi if hi < v else v  # min(v, hi)
        step = v * dt
        step = -cap if -cap > step else step  # max(step, -cap)
        step = cap if cap < step else step  # min(step, cap)
        v = step / dt
        off = abs(v - want)
        change = off if off > change else change  # max(change, off)
        qd_out[i] = v
        inc_out[i] = step
    return np.array(qd_out), np.array(inc_out), change


def check_command(
    q: ArrayLike,
    increment: ArrayLike,
    qd_prev: ArrayLike,
    limits: LimitArrays | JointLimits,
    dt: float,
) -> list[str]:
    """Every way the increment breaks the joint boxes, in words (empty list: the command is fine).

    Checks: finite values, the increment cap, the velocity and acceleration boxes and the
    position range after the step.  A position outside the range is tolerated when the step
    goes back towards the range (recovering from a start outside it is allowed).
    """
    limits = as_arrays(limits)
    q_arr = np.asarray(q, dtype=float)
    inc = np.asarray(increment, dtype=float)
    qd_prev_arr = np.asarray(qd_prev, dtype=float)
    problems: list[str] = []
    if inc.shape != limits.lower.shape or q_arr.shape != inc.shape:
        return [
            f"shape mismatch: q {q_arr.shape}, increment {inc.shape}, limits {limits.lower.shape}"
        ]
    incs = inc.tolist()
    # One sum of plain floats catches NaN and infinity anywhere (they propagate).
    if not math.isfinite(sum(incs)):
        return ["increment is not finite"]
    tol = 1.0 + CHECK_RTOL
    lows, ups, vels, accs, caps = limits.as_lists()
    qs = q_arr.tolist()
    qd_prevs = qd_prev_arr.tolist()
    for i in range(len(incs)):
        axis = f"A{i + 1}"
        step = incs[i]
        qd = step / dt
        if abs(step) > caps[i] * tol:
            problems.append(
                f"{axis}: increment {math.degrees(step):.4f} deg above the cap "
                f"{math.degrees(caps[i]):.4f} deg"
            )
        if abs(qd) > vels[i] * tol:
            problems.append(
                f"{axis}: velocity {math.degrees(qd):.2f} deg/s above "
                f"{math.degrees(vels[i]):.2f} deg/s"
            )
        acc = (qd - qd_prevs[i]) / dt
        if abs(acc) > accs[i] * tol:
            problems.append(
                f"{axis}: acceleration {math.degrees(acc):.1f} deg/s^2 above "
                f"{math.degrees(accs[i]):.1f} deg/s^2"
            )
        after = qs[i] + step
        slack = CHECK_RTOL * (ups[i] - lows[i])
        if (after > ups[i] + slack and step > 0.0) or (after < lows[i] - slack and step < 0.0):
            problems.append(
                f"{axis}: position {math.degrees(after):.3f} deg outside "
                f"[{math.degrees(lows[i]):.3f}, {math.degrees(ups[i]):.3f}] deg"
            )
    return problems


def position_margins(q: ArrayLike, limits: LimitArrays | JointLimits) -> FloatArray:
    """Distance of each joint to its nearer position limit (rad; negative: outside)."""
    limits = as_arrays(limits)
    q_arr = np.asarray(q, dtype=float)
    margins: FloatArray = np.minimum(q_arr - limits.lower, limits.upper - q_arr)
    return margins


def velocity_margins(qd: ArrayLike, limits: LimitArrays | JointLimits) -> FloatArray:
    """Velocity headroom of each joint (rad/s; negative: above the box)."""
    limits = as_arrays(limits)
    headroom: FloatArray = limits.velocity - np.abs(np.asarray(qd, dtype=float))
    return headroom


__all__ = [
    "CHECK_RTOL",
    "CycleBounds",
    "LimitArrays",
    "as_arrays",
    "braking_speed",
    "check_command",
    "clip_increment",
    "clip_velocity",
    "finalize_velocity",
    "position_margins",
    "stopping_velocity",
    "velocity_bounds",
    "velocity_margins",
]
