"""Whether the master's packets are coming, and the master motion the slave compensates if not.

No master packet for two slave cycles means that KRC applied no correction (or the link is
gone), so its arm brakes from its last motion. The slave compensates the braking the cell
assumes, not a master that carries on at its last velocity: a streamed master's KRC holds its
last setpoint and the drives bring the arm there (the servo model, run ahead by the servo's own
delay, since the slave's setpoint leads its arm the same way); a KRL-driven master runs on until
RSI breaks off after Timeout late cycles, then brakes at ``master_braking_fraction`` of its
rated acceleration.
"""

from __future__ import annotations

import copy
import math

import numpy as np
from numpy.typing import NDArray

from rsi_controller.control.servo import ServoTracker
from rsi_controller.control.stops import braking_state

FloatArray = NDArray[np.float64]

#: A master braking after a link loss is taken as at rest below this joint speed (rad/s).
BRAKED_SPEED = 1e-4


class MasterWatch:
    def __init__(self) -> None:
        self.slave_cycles_since_master = 0
        self._braking: ServoTracker | None = None
        self._braked_cycles = 0  # missed master cycles the braking model has been run through

    def on_packet(self, role: str) -> None:
        if role == "master":
            self.slave_cycles_since_master = 0
            self._braking = None
        else:
            self.slave_cycles_since_master += 1

    @property
    def master_streaming(self) -> bool:
        """The master's packets come: its last known state is its state (``state`` is pure)."""
        # Two slave packets between two master packets are ordinary jitter between the two
        # KRCs' clocks; a third means the master's packet of a cycle is missing.
        return self.slave_cycles_since_master < 3

    def state(
        self,
        q: FloatArray,
        qd: FloatArray,
        setpoint: FloatArray,
        tracker: ServoTracker | None,
        cycle_s: float,
        coast_s: float,
        deceleration: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """(q, qd) of the master as the slave must compensate it this cycle.

        ``q``, ``qd``: its last known state (setpoint when streamed); ``setpoint``: the last
        commanded position; ``tracker``: its servo model (None: not streamed, KRL drives it).
        """
        if self.master_streaming:
            return q, qd
        missed = self.slave_cycles_since_master - 1
        if tracker is None:
            return braking_state(q, qd, deceleration, missed * cycle_s, coast_s)
        braking = self._braking
        if braking is None:
            braking = self._braking = copy.deepcopy(tracker)
            model = braking.model
            # A setpoint sent now is the drives' target 1 + delay cycles on, reached a lag later.
            lead = 1 + model.delay_cycles + math.ceil(model.lag_s / model.cycle_s)
            for _ in range(missed - 1 + lead):
                braking.advance(setpoint)
            self._braked_cycles = missed - 1
        # One model cycle per missed master cycle, however often the slave's step asks for the
        # master's state within one of its cycles (else the modelled braking runs too fast).
        while self._braked_cycles < missed:
            braking.advance(setpoint)
            self._braked_cycles += 1
        # The position loop only approaches its setpoint: below this the arm is at rest.
        at_rest = float(np.max(np.abs(braking.qd))) < BRAKED_SPEED
        return braking.q, (np.zeros(6) if at_rest else braking.qd)


__all__ = ["BRAKED_SPEED", "MasterWatch"]
