"""Whether the master's packets are coming, and the master motion the slave compensates if not.

**When a master packet is missing** is judged on the cycle clock, from the IPOCs: both KRCs
stamp their packets with their own millisecond clock, so at every slave packet the newest master
IPOC seen, less the slave's IPOC, is the two streams' offset. While both stream it only takes
the values the two clocks' phase and the packets' jitter allow (two KRCs in phase send their
packets of a cycle at about the same instant, so the master's comes just before or just after
the slave's: two values one cycle apart). The highest pairs a master cycle with a slave cycle.
A slave packet that finds the newest master IPOC further behind than the lowest (all the jitter
seen over ``OFFSET_WINDOW`` cycles) finds a master cycle overdue: its KRC applies no correction
for it. With the streams in phase the master packet paired with a slave packet may still be on
its way, so the I/O shell waits up to ``MASTER_WAIT_S`` for it before the slave's reply
(``master_due``); in vain, it is overdue too. A packet that comes after all was late, not lost:
its lateness joins the window, so the same lateness is not taken for a loss again. None of this
stops the session: only ``safety.link_silent_cycles`` of silence declares the link down. Until
the window holds ``MIN_OFFSETS`` offsets (or after an IPOC jump empties it), three slave
packets without a master packet count as a missing one.

**What the slave compensates then**: the braking the cell assumes, from the master's last
measured cycle, not from when the loss was noticed. A streamed master's KRC holds its last
setpoint and the drives bring the arm there within their rated acceleration (the servo model
of ``safety.servo_delay_cycles``, ``servo_lag_ms`` and ``limits.hard_master``), run ahead by the
servo's own delay, since the slave's setpoint leads its arm the same way; a KRL-driven master
runs on until RSI breaks off after Timeout late cycles, then brakes at
``safety.master_braking_fraction`` of its rated acceleration.

**What the slave missed is paid back** (streamed master): the slave's compensation is a
position ledger in the command frame. Every slave cycle adds the velocity it compensated; the
master's commanded position, or the last one plus the braking model's travel since, is what it
should have added up to. A cycle compensated as motion while the master was already braking,
or as braking while a late packet's reply was still applied, leaves a difference that the next
cycles pay back, a ``1 / PAYBACK_CYCLES`` share each, so the platform gets that momentum back
within a few cycles instead of swinging with it. While the master's packets come on time
nothing is owed and the master's state is its last known state.
"""

from __future__ import annotations

import copy
import math
from collections import Counter, deque

import numpy as np
from numpy.typing import NDArray

from rsi_controller.control.servo import ServoTracker
from rsi_controller.control.stops import braking_state

FloatArray = NDArray[np.float64]

#: A master braking after a link loss is taken as at rest below this joint speed (rad/s).
BRAKED_SPEED = 1e-4
#: Slave cycles of stream offsets the jitter allowance is taken from (30 s at 12 ms) ...
OFFSET_WINDOW = 2500
#: ... and how many it needs before it judges (until then: three slave packets in a row).
MIN_OFFSETS = 25
#: An offset this many master cycles outside the window's range is an IPOC jump (a restart of
#: RSI on either KRC), not jitter: the window starts again.
OFFSET_JUMP_CYCLES = 10
#: Missed master cycles the braking model is run through at most (a link gone for longer is
#: at rest by then; the model must not cost thousands of steps in one cycle).
MAX_MISSED = 500
#: Each slave cycle pays back this share of what the compensation owes: 4 (~50 ms at 12 ms)
#: is far inside the platform's sway periods (2-3.5 s) and spreads the extra velocity over
#: a few cycles of the slave's acceleration box.
PAYBACK_CYCLES = 4
#: Owed less than this (rad, every joint): settled.
PAYBACK_DONE_RAD = 1e-7
#: How long the slave's reply may wait for a master packet due at about the same instant
#: (the two KRCs in phase): far above a KRC's send jitter and a cell network's (tens of us),
#: and at most a twelfth of the cycle (a 4 ms cycle has less room), added to the slave's
#: latency only in the cycles it waits (see ``master_wait_s``).
MASTER_WAIT_S = 0.001


def master_wait_s(cycle_s: float) -> float:
    return min(MASTER_WAIT_S, cycle_s / 12.0)


class MasterWatch:
    def __init__(self) -> None:
        self.slave_cycles_since_master = 0
        self._master_ipoc: int | None = None
        self._master_step: int | None = None  # the master's IPOC step (ms), learned
        self._offsets: deque[int] = deque(maxlen=OFFSET_WINDOW)
        self._offset_counts: Counter[int] = Counter()
        self._missing = False  # this slave cycle finds a master packet overdue
        self._missed = 0  # master cycles not received since its last packet, this slave cycle
        self._worst_offset: int | None = None  # of a missing episode: its lateness if it ends
        self._braking: ServoTracker | None = None
        self._braked_cycles = 0  # missed master cycles the braking model has been run through
        self._braked_travel = np.zeros(6)  # what it moved the arm by in them (command frame)
        self._braked_q, self._braked_qd = np.zeros(6), np.zeros(6)
        # The ledger (streamed master): the position the compensation has added up to after
        # this slave cycle, and whether this cycle's entry is made (once per slave cycle).
        self._q_compensated: FloatArray | None = None
        self._owing = False
        self._fresh = False  # a master packet came since the previous slave packet
        self._entered = False
        self._given: tuple[FloatArray, FloatArray] | None = None
        self._slave_ipoc: int | None = None
        self._slave_step: int | None = None
        self.waited_for_master = False  # set by the I/O shell: it waited, MASTER_WAIT_S, in vain

    # ------------------------------------------------------------------ packets

    def on_packet(self, role: str, ipoc: int | None = None) -> None:
        if role == "master":
            self._master_step = _ipoc_step(self._master_step, self._master_ipoc, ipoc)
            late = ipoc is not None and self._master_step == ipoc - (self._master_ipoc or 0)
            if self._missing and self._worst_offset is not None and late:
                self._learn(self._worst_offset)  # late, not lost: that much jitter happens
            self._master_ipoc = ipoc if ipoc is not None else self._master_ipoc
            self.slave_cycles_since_master = 0
            self._missing, self._missed, self._worst_offset = False, 0, None
            self._braking = None
            self._fresh = True
            return
        self.slave_cycles_since_master += 1
        self._entered = False
        self._slave_step = _ipoc_step(self._slave_step, self._slave_ipoc, ipoc)
        self._slave_ipoc = ipoc if ipoc is not None else self._slave_ipoc
        self._judge(ipoc)
        self.waited_for_master = False

    def master_due(self) -> bool:
        """The master packet paired with the next slave packet is not in yet, and the two
        streams are so nearly in phase that it may still come: worth a short wait
        (MASTER_WAIT_S) before the slave's reply, rather than a cycle compensated wrongly."""
        if (
            self._missing
            or len(self._offsets) < MIN_OFFSETS
            or None in (self._master_ipoc, self._slave_ipoc, self._slave_step)
        ):
            return False
        assert self._master_ipoc is not None and self._slave_ipoc is not None
        assert self._slave_step is not None
        low, high = min(self._offset_counts), max(self._offset_counts)
        return low < high and self._master_ipoc < self._slave_ipoc + self._slave_step + high

    def _judge(self, slave_ipoc: int | None) -> None:
        """Whether this slave packet finds a master packet overdue, and how many."""
        counted = self.slave_cycles_since_master
        if slave_ipoc is None or self._master_ipoc is None or self._master_step is None:
            self._missing, self._missed = counted >= 3, max(0, counted - 1)
            return
        offset = self._master_ipoc - slave_ipoc
        step = self._master_step
        counts = self._offset_counts
        if counts:
            low, high = min(counts), max(counts)
            jump = OFFSET_JUMP_CYCLES * step
            if (offset < low - jump and not self._missing and counted < 3) or offset > high + jump:
                self._offsets.clear()
                counts.clear()
        if len(self._offsets) < MIN_OFFSETS:
            self._missing, self._missed = counted >= 3, max(0, counted - 1)
            if not self._missing:
                self._learn(offset)
            return
        low, high = min(counts), max(counts)
        # Behind all jitter seen; or behind the pairing after the shell waited for it.
        self._missing = offset < low or (self.waited_for_master and offset < high)
        if not self._missing:
            self._missed = 0
            self._learn(offset)
            return
        self._worst_offset = (
            offset if self._worst_offset is None else min(offset, self._worst_offset)
        )
        # Master cycles due by the one paired with this slave cycle, after the last received.
        self._missed = min(MAX_MISSED, max(1, (high - offset) // step))

    def _learn(self, offset: int) -> None:
        if len(self._offsets) == self._offsets.maxlen:
            old = self._offsets[0]
            self._offset_counts[old] -= 1
            if not self._offset_counts[old]:
                del self._offset_counts[old]
        self._offsets.append(offset)
        self._offset_counts[offset] += 1

    @property
    def master_streaming(self) -> bool:
        """The master's packets come and nothing is owed: its last known state is its state
        (``state`` is pure)."""
        return not self._missing and not self._owing

    # ------------------------------------------------------------------ state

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
        commanded position; ``tracker``: its servo model (None: not streamed, KRL drives it);
        ``cycle_s``: the master's cycle.
        """
        if tracker is None:
            if not self._missing:
                return q, qd
            return braking_state(q, qd, deceleration, self._missed * cycle_s, coast_s)
        if self._missing:
            model_q, ref_qd = self._braking_model(setpoint, tracker)
            # The ledger counts the braking from the last commanded position by the model's
            # velocities: its predicted axes, run ahead by the servo's delay, lie about a
            # cycle's travel behind the command frame and would read as a debt.
            ref_q = setpoint + self._braked_travel
        else:
            model_q, ref_q, ref_qd = q, q, qd
        if self._entered:
            # Asked again within one slave cycle (the step asks up to three times): the entry
            # stands, unless a master packet came meanwhile and nothing is owed.
            if self._given is not None and (self._owing or self._missing):
                return self._given
            return model_q, ref_qd
        self._entered = True
        fresh, self._fresh = self._fresh, False
        if not self._missing and not self._owing:
            base = self._q_compensated
            # Streaming: the ledger follows the commanded position once the master's packet
            # of the cycle is in; a packet still to come leaves this cycle's velocity added.
            self._q_compensated = ref_q.copy() if fresh or base is None else base + ref_qd * cycle_s
            self._given = None
            return model_q, ref_qd
        base = self._q_compensated if self._q_compensated is not None else ref_q
        owed = ref_q - (base + ref_qd * cycle_s)
        settled = float(np.max(np.abs(owed))) < PAYBACK_DONE_RAD
        # A missing cycle leaves the next one owing until it has checked: the master's packet
        # that ends the gap may show the KRC did (or did not) apply what the slave assumed.
        self._owing = self._missing or not settled
        if settled:
            self._q_compensated = ref_q.copy()
            self._given = None
            return model_q, ref_qd
        given_qd = ref_qd + owed / (PAYBACK_CYCLES * cycle_s)
        self._q_compensated = base + given_qd * cycle_s
        self._given = (model_q, given_qd)
        return self._given

    def _braking_model(
        self, setpoint: FloatArray, tracker: ServoTracker
    ) -> tuple[FloatArray, FloatArray]:
        """The braking model's (q, qd) for this slave cycle, and the travel since the last
        measured cycle (``_braked_travel``, in the command frame)."""
        missed = self._missed
        braking = self._braking
        model = tracker.model
        if braking is None:
            braking = self._braking = copy.deepcopy(tracker)
            # A setpoint sent now is the drives' target 1 + delay cycles on, reached a lag
            # later: the master's axes that far ahead are what the slave's setpoint must mirror.
            # The slave's drives follow their fine-interpolated setpoint through the same lag,
            # which puts their velocity about half a cycle further behind: the velocity
            # mirrored is the mean of the model's one lead and one cycle more ahead.
            lead = 1 + model.delay_cycles + math.ceil(model.lag_s / model.cycle_s)
            for _ in range(lead + 1):
                braking.advance(setpoint)
            self._braked_cycles = 0
            self._braked_travel = np.zeros(len(setpoint))
        # One model cycle per missed master cycle, however often the slave's step asks for the
        # master's state within one of its cycles (else the modelled braking runs too fast).
        while self._braked_cycles < missed:
            q_lead, qd_lead = braking.q, braking.qd
            braking.advance(setpoint)
            self._braked_cycles += 1
            qd = 0.5 * (qd_lead + braking.qd)
            # The position loop only approaches its setpoint: below this the arm is at rest.
            self._braked_qd = np.zeros(6) if float(np.max(np.abs(qd))) < BRAKED_SPEED else qd
            self._braked_q = q_lead
            self._braked_travel = self._braked_travel + self._braked_qd * model.cycle_s
        return self._braked_q, self._braked_qd


def _ipoc_step(step: int | None, last: int | None, ipoc: int | None) -> int | None:
    """A stream's IPOC step: the smallest forward step seen (a lost packet makes a multiple)."""
    if ipoc is None or last is None or ipoc <= last:
        return step
    return ipoc - last if step is None else min(step, ipoc - last)


__all__ = ["BRAKED_SPEED", "MASTER_WAIT_S", "PAYBACK_CYCLES", "MasterWatch", "master_wait_s"]
