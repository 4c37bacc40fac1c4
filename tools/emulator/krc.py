"""One emulated KRC running RSI: the IPOC clock, reply checks, corrections, the servo (sans-IO).

The core never touches a socket or a clock: the shell (``runner.py``) hands it the time and
the datagrams. One interpolation cycle, seen from here::

    packet = krc.begin_cycle(t)      # the <Rob> datagram of this cycle (None once RSI ended)
    krc.on_datagram(data, t_recv)    # every datagram that arrived for this KRC
    krc.end_cycle()                  # at the deadline: apply the reply (or HOLDON), count, limit
    krc.servo_step(dt) x N           # the drives follow the corrected setpoint

What a real KRC does and this one copies (docs/design.md section 3):

* a reply is accepted only if it parses, its root is ``Sen`` with Type == SENTYPE, every
  RECEIVE element is present with a plain finite decimal, and its IPOC is the IPOC of the
  packet of this cycle; anything else is *invalid* (malformed) or *late* (right form, not
  there by the deadline, or answering an older packet);
* a late or invalid cycle applies, per RECEIVE element, 0 (HOLDON=0) or the last value
  (HOLDON=1): relative mode with HOLDON=0 adds no increment, absolute with HOLDON=1 keeps
  the offset;
* ``Delay`` reports how many cycles were late or invalid since RSI_ON; when the count of
  late/invalid cycles reaches ``Timeout`` RSI breaks off with KSS29002 (RSITimeout when the
  last one was late, RSIBad when it was invalid), stops sending and the robot stops. Whether
  a real KRC counts them in total or only consecutively, and trips on reaching or on
  exceeding ``Timeout``, is not confirmed: the default assumes the worse, the total since
  RSI_ON, tripping on reaching (``timeout_counting="consecutive"`` is the lenient reading);
* corrections: relative (AK are per-cycle increments) or absolute (total offset from the
  pose at RSI_ON); AXISCORR caps the total; a request past AXISCORRMON breaks off; a
  corrected setpoint beyond a software limit switch stops the robot;
* ``Stop`` = 1 ends RSI_MOVECORR cleanly.

Servo model: the actual axes follow the corrected setpoint delayed by whole interpolation
cycles, fine-interpolated linearly inside the cycle, through a first-order lag, with the
drives' velocity and acceleration limits.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rsi_emulator.krc_files import KrcFiles
from rsi_emulator.wire import ReplyError, RobState, RobWriter, SenReader

log = logging.getLogger("rsi_emulator.krc")

FloatArray = NDArray[np.float64]
#: A programmed motion: time since RSI start (s) -> programmed axis angles (rad, 6).
Program = Callable[[float], FloatArray]
#: Forward kinematics: axis angles (rad) -> (x y z in m, A B C in rad) of the flange in ROBROOT.
Kinematics = Callable[[FloatArray], Sequence[float]]

RUNNING = "running"
BROKE_OFF = "broke_off"
STOPPED = "stopped"  # Stop=1 ended RSI_MOVECORR
LIMIT = "limit_stop"  # software limit switch


@dataclass(frozen=True)
class ServoSettings:
    delay_cycles: int = 1  # whole interpolation cycles between a setpoint and the drives
    lag_s: float = 0.012  # first-order lag of the position loop
    velocity_limit: tuple[float, ...] = (math.inf,) * 6  # rad/s
    acceleration_limit: tuple[float, ...] = (math.inf,) * 6  # rad/s^2


@dataclass(frozen=True)
class KrcSettings:
    name: str
    cycle_ms: int = 12
    ipoc_step_ms: int | None = None  # None: the cycle
    ipoc_start: int = 0
    correction_mode: str = "relative"
    timeout_counting: str = "total"  # the worse reading (see the module doc); or "consecutive"
    lower_limit: tuple[float, ...] = (-math.inf,) * 6  # rad, software limit switches
    upper_limit: tuple[float, ...] = (math.inf,) * 6
    decimals: int = 4
    first_packet_ipoc_only: bool = False  # RSI 2.x: the first packet holds only <IPOC>
    servo: ServoSettings = field(default_factory=ServoSettings)


@dataclass
class CycleRecord:
    """What this KRC saw and did in one cycle (ground truth for the recording)."""

    ipoc: int
    sent: bool
    reply: str  # "ok", "late", "invalid", "none" (no packet this cycle)
    reason: str
    correction_received_deg: tuple[float, ...]  # AK as received (or HOLDON substitute)
    correction_applied_rad: tuple[float, ...]  # the change of the total correction this cycle
    total_correction_rad: tuple[float, ...]
    setpoint_rad: tuple[float, ...]
    latency_s: float  # reply receive time - packet send time (nan if none)
    sent_at_s: float  # when the shell sent this cycle's packet (nan if none)


class KrcCore:
    def __init__(
        self,
        settings: KrcSettings,
        files: KrcFiles,
        start_pose: Sequence[float],
        kinematics: Kinematics,
        program: Program | None = None,
    ) -> None:
        self.settings = settings
        self.files = files
        eth = files.ethernet
        self.timeout_cycles = files.context.timeout_cycles
        self.writer = RobWriter(eth.send, decimals=settings.decimals)
        self.reader = SenReader(eth.receive, eth.sentype)
        self.receive = eth.receive
        self.axis_tags = [f"AK.A{i + 1}" for i in range(6)]
        self._holdon = {el.tag: el.holdon for el in eth.receive}
        self._last_values = {el.tag: 0.0 for el in eth.receive}
        self.kinematics = kinematics
        self.program = program
        self.start_pose = np.array(start_pose, dtype=float)
        self.programmed = self.start_pose.copy()
        self._programmed_cart_of = b""
        self._programmed_cart_value: tuple[float, ...] = ()
        self.total_correction = np.zeros(6)
        self.lower_corr = np.radians(files.context.axiscorr_lower_deg)
        self.upper_corr = np.radians(files.context.axiscorr_upper_deg)
        self.mon_max = np.radians(files.context.axiscorrmon_max_deg)
        self.lower_limit = np.array(settings.lower_limit, dtype=float)
        self.upper_limit = np.array(settings.upper_limit, dtype=float)
        self.ipoc = int(settings.ipoc_start)
        self.ipoc_step = int(settings.ipoc_step_ms or settings.cycle_ms)
        self.cycle_s = settings.cycle_ms / 1000.0
        self.state = RUNNING
        self.end_reason = ""
        self.cycle = 0
        self.time_s = 0.0
        # counters
        self.packets = 0
        self.replies = 0  # accepted replies
        self.late = 0
        self.invalid = 0
        self.stale = 0  # well-formed replies to an older packet
        self.duplicates = 0  # a second reply to the same packet
        self.delay_count = 0  # what <Delay D> reports
        self.run_count = 0  # consecutive late/invalid cycles
        self.latencies_s: list[float] = []
        # this cycle
        self._pending_ipoc: int | None = None
        self._sent_at = math.nan
        self._reply_values: dict[str, float] | None = None
        self._reply_latency = math.nan
        self._invalid_reason = ""
        self._answered: set[int] = set()
        # servo
        servo = settings.servo
        self.q_actual = self.start_pose.copy()
        self.qd_actual = np.zeros(6)
        self._setpoints: deque[FloatArray] = deque(
            [self.start_pose.copy()] * (servo.delay_cycles + 2), maxlen=servo.delay_cycles + 2
        )
        self._cycle_elapsed = 0.0
        self._vmax = np.array(servo.velocity_limit, dtype=float)
        self._amax = np.array(servo.acceleration_limit, dtype=float)
        self._vmax_list: list[float] = self._vmax.tolist()
        self._amax_list: list[float] = self._amax.tolist()
        self._halted = False

    # ------------------------------------------------------------------ cycle

    @property
    def active(self) -> bool:
        return self.state == RUNNING

    def setpoint(self) -> FloatArray:
        return self.programmed + self.total_correction

    def begin_cycle(self, t: float) -> bytes | None:
        """The packet of this cycle (sent at time t), or None once RSI has ended."""
        self.time_s = t
        self._reply_values = None
        self._reply_latency = math.nan
        self._invalid_reason = ""
        self._sent_at = math.nan
        if not self.active:
            self._pending_ipoc = None
            return None
        state = RobState(
            ipoc=self.ipoc,
            cart_actual=self.kinematics(self.q_actual),
            cart_setpoint=self._programmed_cart(),
            axis_actual=self.q_actual,
            axis_setpoint=self.programmed,
            delay=self.delay_count,
        )
        self._pending_ipoc = self.ipoc
        self._sent_at = t  # until the shell says when it really went out (mark_sent)
        self.packets += 1
        if self.packets == 1 and self.settings.first_packet_ipoc_only:
            return f'<Rob Type="KUKA"><IPOC>{self.ipoc}</IPOC></Rob>'.encode("ascii")
        return self.writer.build(state)

    def _programmed_cart(self) -> tuple[float, ...]:
        # The programmed pose holds still unless a program moves it: its forward kinematics
        # is kept for the next packet.
        key = self.programmed.tobytes()
        if key != self._programmed_cart_of:
            self._programmed_cart_value = tuple(self.kinematics(self.programmed))
            self._programmed_cart_of = key
        return self._programmed_cart_value

    def mark_sent(self, ipoc: int | None, t: float) -> None:
        """The shell's actual send time of this cycle's packet (latency reference)."""
        if ipoc is not None and ipoc == self._pending_ipoc:
            self._sent_at = t

    def on_datagram(self, data: bytes, t_recv: float) -> str:
        """Take one datagram from the sensor PC; returns what it was (for diagnostics)."""
        if not self.active or self._pending_ipoc is None:
            return "ignored"
        try:
            reply = self.reader.parse(data)
        except ReplyError as exc:
            if self._reply_values is None and not self._invalid_reason:
                self._invalid_reason = exc.reason
            return "invalid"
        if reply.ipoc != self._pending_ipoc:
            if reply.ipoc in self._answered or reply.ipoc < self._pending_ipoc:
                self.stale += 1
                return "stale"
            if self._reply_values is None and not self._invalid_reason:
                self._invalid_reason = (
                    f"IPOC {reply.ipoc} does not match the packet's {self._pending_ipoc}"
                )
            return "invalid"
        if self._reply_values is not None:
            self.duplicates += 1
            return "duplicate"
        self._reply_values = dict(reply.values)
        self._reply_latency = t_recv - self._sent_at
        self._invalid_reason = ""
        return "ok"

    def force_restart(self, ipoc_jump: int) -> None:
        """A KRC restart seen from the wire: the IPOC jumps (the session itself continues)."""
        self.ipoc += int(ipoc_jump)

    def end_cycle(self) -> CycleRecord:
        """The cycle's deadline: decide what is applied, count, check limits, advance the IPOC."""
        sent = self._pending_ipoc is not None
        ipoc = self.ipoc
        reason = ""
        if not sent or self.files.ethernet.only_send:
            # ONLYSEND=TRUE: the KRC only sends; nothing is expected back.
            outcome = "none"
            values = None
        elif self._reply_values is not None:
            outcome = "ok"
            values = self._reply_values
            self.replies += 1
            self.run_count = 0
            self.latencies_s.append(self._reply_latency)
            self._answered.add(ipoc)
            if len(self._answered) > 64:
                self._answered = {i for i in self._answered if i > ipoc - 64 * self.ipoc_step}
        else:
            values = None
            if self._invalid_reason:
                outcome, reason = "invalid", self._invalid_reason
                self.invalid += 1
            else:
                outcome, reason = "late", "no reply by the cycle deadline"
                self.late += 1
            self.delay_count += 1
            self.run_count += 1
        received = [0.0] * 6
        before = self.total_correction.copy()
        if sent:
            if values is None:
                values = {
                    tag: (self._last_values[tag] if self._holdon.get(tag, 0) else 0.0)
                    for tag in self._last_values
                }
            self._last_values.update(values)
            received = [values.get(tag, 0.0) for tag in self.axis_tags]
            self._apply(np.radians(received), outcome == "ok" and values.get("Stop", 0.0) >= 0.5)
            if self.active and outcome != "ok":
                count = (
                    self.run_count
                    if self.settings.timeout_counting == "consecutive"
                    else self.delay_count
                )
                if count >= self.timeout_cycles:
                    kind = "RSIBad" if outcome == "invalid" else "RSITimeout"
                    self._end(
                        BROKE_OFF,
                        f"KSS29002 Signal flow (running): Object ETHERNET1 "
                        f"returns error {kind}: {count} late/invalid cycles reached "
                        f"Timeout {self.timeout_cycles} (last: {reason})",
                    )
        if self.program is not None and self.active:
            self.programmed = np.asarray(self.program(self.time_s + self.cycle_s), dtype=float)
        self._setpoints.append(self.setpoint() if not self._halted else self._setpoints[-1])
        self._cycle_elapsed = 0.0
        self.cycle += 1
        if sent:
            self.ipoc += self.ipoc_step
        self._pending_ipoc = None
        return CycleRecord(
            ipoc=ipoc,
            sent=sent,
            reply=outcome,
            reason=reason,
            correction_received_deg=tuple(received),
            correction_applied_rad=tuple(self.total_correction - before),
            total_correction_rad=tuple(self.total_correction),
            setpoint_rad=tuple(self._setpoints[-1]),
            latency_s=self._reply_latency if outcome == "ok" else math.nan,
            sent_at_s=self._sent_at if sent else math.nan,
        )

    def _apply(self, ak: FloatArray, stop: bool) -> None:
        if not self.active:
            return
        requested = (
            self.total_correction + ak if self.settings.correction_mode == "relative" else ak
        )
        over = np.abs(requested) > self.mon_max
        if over.any():
            axis = int(np.argmax(over))
            self._end(
                BROKE_OFF,
                f"KSS29002 Signal flow (running): Object AXISCORRMON1 returns error: "
                f"A{axis + 1} correction {math.degrees(requested[axis]):.3f} deg exceeds Max "
                f"{math.degrees(self.mon_max[axis]):.3f} deg",
            )
            return
        total = np.clip(requested, self.lower_corr, self.upper_corr)
        target = self.programmed + total
        beyond = (target < self.lower_limit) | (target > self.upper_limit)
        if beyond.any():
            axis = int(np.argmax(beyond))
            side = "-" if target[axis] < self.lower_limit[axis] else "+"
            self._end(
                LIMIT,
                f"software limit switch {side}A{axis + 1}: setpoint "
                f"{math.degrees(target[axis]):.3f} deg outside "
                f"[{math.degrees(self.lower_limit[axis]):.3f}, "
                f"{math.degrees(self.upper_limit[axis]):.3f}] deg",
            )
            return
        self.total_correction = total
        if stop:
            self._end(STOPPED, "Stop=1 received: RSI_MOVECORR() ended")

    def _end(self, state: str, reason: str) -> None:
        self.state = state
        self.end_reason = reason
        if state == STOPPED:
            log.info("%s: %s", self.settings.name, reason)
        else:
            log.error("%s: %s", self.settings.name, reason)
            # A break-off or a limit stop brakes the robot where it is.
            self._halted = True

    # ------------------------------------------------------------------ servo

    def servo_advance(self, dt: float, steps: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``steps`` drive steps of ``dt``: (q, qd) at the start and the mean acceleration (the
        velocity change over all of them: the impulse the arm gives the platform)."""
        q0, qd0 = self.q_actual, self.qd_actual
        qdd = self._drive(dt, steps)
        if steps > 1:
            qdd = (self.qd_actual - qd0) * (1.0 / (steps * dt))
        return q0, qd0, qdd

    def servo_step(self, dt: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Advance the drives by dt; returns (q, qd) at the step's START and its acceleration."""
        q0, qd0 = self.q_actual, self.qd_actual
        return q0, qd0, self._drive(dt, 1)

    def _drive(self, dt: float, steps: int) -> FloatArray:
        """``steps`` steps of the drives' model; returns the last step's acceleration.

        Plain floats, axis by axis (six axes: far cheaper than numpy on six-element arrays, and
        this runs several times per cycle for each arm); ``lo if x < lo else x`` passes NaN
        through as ``np.maximum`` does."""
        servo = self.settings.servo
        q_l, qd_l = self.q_actual.tolist(), self.qd_actual.tolist()
        vmax_l, amax_l = self._vmax_list, self._amax_list
        inv_dt = 1.0 / dt
        half_dt2 = 0.5 * dt * dt
        qdd_l = [0.0] * len(q_l)
        for _ in range(steps):
            if self._halted:
                targets = None
            else:
                self._cycle_elapsed += dt
                frac = min(1.0, self._cycle_elapsed / self.cycle_s)
                # The setpoint adopted d cycles ago, fine-interpolated from the one before it.
                older = self._setpoints[-2 - servo.delay_cycles].tolist()
                newer = self._setpoints[-1 - servo.delay_cycles].tolist()
                targets = [o + (n - o) * frac for o, n in zip(older, newer, strict=True)]
            gain = 1.0 / (servo.lag_s + dt)
            for j, (q0, qd0, vm, am) in enumerate(zip(q_l, qd_l, vmax_l, amax_l, strict=True)):
                if targets is None:
                    # Ramp stop: the velocity goes to zero at the drives' acceleration limit.
                    a = -qd0 / dt
                else:
                    v = (targets[j] - q0) * gain
                    v = -vm if v < -vm else v
                    v = vm if v > vm else v
                    a = (v - qd0) * inv_dt
                a = -am if a < -am else a
                a = am if a > am else a
                qd1 = qd0 + a * dt
                qd1 = -vm if qd1 < -vm else qd1
                qd1 = vm if qd1 > vm else qd1
                a = (qd1 - qd0) * inv_dt
                q_l[j] = q0 + qd0 * dt + half_dt2 * a
                qd_l[j] = qd1
                qdd_l[j] = a
        self.q_actual = np.array(q_l)
        self.qd_actual = np.array(qd_l)
        return np.array(qdd_l)

    def summary(self) -> dict[str, object]:
        lat = np.array(self.latencies_s) * 1e6

        def pct(p):
            return float(np.percentile(lat, p)) if lat.size else None

        return {
            "packets": self.packets,
            "replies": self.replies,
            "late": self.late,
            "invalid": self.invalid,
            "stale": self.stale,
            "duplicates": self.duplicates,
            "delay": self.delay_count,
            "state": self.state,
            "broke_off": self.state in (BROKE_OFF, LIMIT),
            "reason": self.end_reason,
            "timeout_cycles": self.timeout_cycles,
            "latency_us": {
                "p50": pct(50),
                "p99": pct(99),
                "p999": pct(99.9),
                "max": float(lat.max()) if lat.size else None,
            },
            "ipoc_last": self.ipoc,
        }


def kuka_abc(rotation: FloatArray) -> tuple[float, float, float]:
    """KUKA A, B, C (rad) of a rotation matrix: R = Rz(A) Ry(B) Rx(C)."""
    r = rotation
    a = math.atan2(r[1, 0], r[0, 0])
    b = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    c = math.atan2(r[2, 1], r[2, 2])
    return a, b, c
