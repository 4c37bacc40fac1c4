"""The last check before a correction leaves for a KRC.

Whatever computed the desired velocity (the task, the compensator, a ramp), the guard turns it
into the increment that is sent, inside every box at once (``control.limits``): acceleration,
velocity, per-cycle increment cap and the soft joint limits with room to brake before them.
The KRC's AXISCORR box is derived from the same soft limits and the start pose, so staying in
the soft limits keeps the total correction inside AXISCORR. A non-finite input never leaves: it becomes a
braking command and is reported, so the safety machine can fault.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rsi_controller.config import JointLimits
from rsi_controller.control.limits import (
    LimitArrays,
    check_command,
    clip_increment,
    clip_velocity,
    velocity_bounds,
)

FloatArray = NDArray[np.float64]


@dataclass
class GuardResult:
    increment: FloatArray  # rad, this cycle
    qd: FloatArray  # rad/s, increment / dt
    clipped: bool  # some box changed the desired command
    non_finite: bool  # the desired command had NaN/Inf
    problems: list[str]  # what check_command still finds (a start outside the limits, ...)


@dataclass(frozen=True)
class Proposal:
    """A guarded command not yet let through: the result and the state it leads to."""

    result: GuardResult
    from_q_cmd: FloatArray  # the commanded position it was computed from (identity checked)
    q_cmd: FloatArray
    qd_cmd: FloatArray


class CommandGuard:
    """Per-arm guard; holds the commanded position and velocity it has let through."""

    def __init__(self, limits: JointLimits, dt: float) -> None:
        self.dt = dt
        self.limits = LimitArrays.from_limits(limits)
        self.q_start: FloatArray | None = None
        self.q_cmd = np.zeros(6)
        self.qd_cmd = np.zeros(6)
        self._ramp_from: FloatArray | None = None
        self._ramp_cycles = 1

    def start(self, q_actual: FloatArray) -> None:
        """Take the KRC's pose at RSI start as the origin of the total correction."""
        self.q_start = np.array(q_actual, dtype=float)
        self.q_cmd = self.q_start.copy()
        self.qd_cmd = np.zeros(6)

    @property
    def started(self) -> bool:
        return self.q_start is not None

    @property
    def at_rest(self) -> bool:
        return not np.any(self.qd_cmd)

    @property
    def ramping(self) -> bool:
        return self._ramp_from is not None

    def total_correction(self) -> FloatArray:
        return self.q_cmd - (self.q_start if self.q_start is not None else self.q_cmd)

    def begin_ramp(self, cycles: int) -> None:
        if self._ramp_from is None:
            self._ramp_from = self.qd_cmd.copy()
            self._ramp_cycles = max(1, cycles)

    def ramp_target(self) -> FloatArray:
        """The next velocity of a linear ramp to rest (the acceleration box may stretch it)."""
        if self._ramp_from is None:
            return np.zeros(6)
        # The 1e-9 keeps rounding from leaving a residue after the last ramp cycle.
        step = np.abs(self._ramp_from) / self._ramp_cycles * (1.0 + 1e-9)
        return np.sign(self.qd_cmd) * np.maximum(np.abs(self.qd_cmd) - step, 0.0)

    def apply(self, qd_desired: FloatArray) -> GuardResult:
        """Clip ``qd_desired`` into every box; advances the commanded state."""
        return self.commit(self.propose(qd_desired))

    def propose(self, qd_desired: FloatArray) -> Proposal:
        """What :meth:`apply` would let through from the current state, without advancing it
        (the service computes a command ahead and commits it when its packet comes)."""
        dt = self.dt
        desired = np.asarray(qd_desired, dtype=float)
        non_finite = not bool(np.all(np.isfinite(desired)))
        bounds = velocity_bounds(self.q_cmd, self.qd_cmd, self.limits, dt)
        inc = clip_increment(clip_velocity(desired, bounds) * dt, self.limits)
        problems = check_command(self.q_cmd, inc, self.qd_cmd, self.limits, dt)
        q_cmd = self.q_cmd + inc
        qd_cmd = inc / dt
        clipped = non_finite or float(np.max(np.abs(qd_cmd - desired))) > 1e-9
        result = GuardResult(
            increment=inc,
            qd=qd_cmd.copy(),
            clipped=clipped,
            non_finite=non_finite,
            problems=problems,
        )
        return Proposal(result=result, from_q_cmd=self.q_cmd, q_cmd=q_cmd, qd_cmd=qd_cmd)

    def commit(self, proposal: Proposal) -> GuardResult:
        """Advance to a proposal made from the current state (see :meth:`propose`)."""
        if proposal.from_q_cmd is not self.q_cmd:
            raise ValueError("the proposal was made from another commanded state")
        self.q_cmd = proposal.q_cmd
        self.qd_cmd = proposal.qd_cmd
        return proposal.result
