"""The service's decisions, without sockets: datagram in, reply bytes out, time as an argument.

``ServiceCore`` owns one channel per KRC (codec, link monitor, guard), the camera estimator, the
master task, the compensator and the safety machine. ``runtime.py`` feeds it from the sockets;
tests can feed it directly. Per KRC packet: parse -> link state -> task step (master) or
compensator step (slave) -> guard -> reply. Every reply passes through the guard.
"""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rsi_controller.config import CellConfig, LinkConfig
from rsi_controller.control.compensator import Compensator, SlaveCommand, SlaveInputs
from rsi_controller.control.estimator import PlatformEstimator
from rsi_controller.control.preconditions import start_pose_problem
from rsi_controller.control.stops import StopPlan, ramp_feedback
from rsi_controller.control.task import MasterTask
from rsi_controller.protocol.camera import CameraCodec, CameraError
from rsi_controller.protocol.rsi import (
    IPOC_MAX,
    KrcPacket,
    RsiCodec,
    RsiError,
    RsiLayout,
    SensorReply,
)
from rsi_controller.service.ahead import Ahead, AheadCounts, after_reply, replan_slave, use_ahead
from rsi_controller.service.guard import CommandGuard
from rsi_controller.service.link import CameraSequence, KrcClock, LinkEvent, LinkMonitor
from rsi_controller.service.master_watch import MasterWatch
from rsi_controller.service.recorder import LINKS, Recorder
from rsi_controller.service.replan import replanner_for
from rsi_controller.service.safety import Event, SafetyMachine, State
from rsi_controller.service.summary import core_summary
from rsi_controller.service.sync import CommandSync, adopt_held_offset, servo_model
from rsi_controller.task_file import load_task

FloatArray = NDArray[np.float64]
MasterState = tuple[FloatArray, FloatArray]  # q, qd
ZERO6 = (0.0,) * 6

#: After a loss, the camera must stay healthy this long before the feedback comes back.
CAMERA_BACK_AFTER_S = 0.5
#: RSI 2.x opens with one packet that carries only the IPOC. A KRC that keeps sending packets
#: without any configured SEND element for this many cycles has another SEND list: refused.
SEND_MISMATCH_GRACE_CYCLES = 50

Log = Callable[..., None]


@dataclass
class Channel:
    """One KRC link."""

    link: LinkConfig
    codec: RsiCodec
    monitor: LinkMonitor
    guard: CommandGuard
    has_stop: bool
    last_packet: KrcPacket | None = None
    q_actual: FloatArray = field(default_factory=lambda: np.zeros(6))
    sync: CommandSync | None = None  # commanded vs measured, from RSI start on
    stop_cycles: int = 0  # cycles spent ramping in a stop
    ahead: Ahead | None = None  # the next command, computed ahead (service/ahead.py)
    ahead_counts: AheadCounts = field(default_factory=AheadCounts)


class ServiceCore:
    def __init__(
        self,
        cell: CellConfig,
        *,
        compensator: Compensator | None = None,
        task: MasterTask | None = None,
        log: Log | None = None,
        recorder: Recorder | None = None,
    ) -> None:
        self.cell = cell
        self.log: Log = log or (lambda event, **kw: None)
        self.recorder = recorder
        self.safety = SafetyMachine()
        # Camera freshness and link silence are judged on the slave KRC's clock (see KrcClock).
        self.krc_clock = KrcClock(cell.slave.cycle_s)
        self.channels: dict[str, Channel] = {}
        for link, limits in ((cell.master, cell.limits.master), (cell.slave, cell.limits.slave)):
            self.channels[link.name] = Channel(
                link=link,
                codec=RsiCodec(RsiLayout.from_link(link)),
                monitor=LinkMonitor.for_link(link, cell.safety.link_silent_cycles, self.krc_clock),
                guard=CommandGuard(limits, link.cycle_s),
                has_stop=any(f.tag == "Stop" for f in link.receive),
            )
        cam = cell.camera
        self.camera_codec = CameraCodec(cam.body_id, cam.body_to_platform)
        self.estimator = PlatformEstimator(
            cam.velocity_filter_tau_s, cam.stale_after_s, cam.frozen_after_frames
        )
        self.camera_invalid = 0
        self.camera_sequence = CameraSequence()
        self._running_since_s = 0.0
        self._healthy_since_s: float | None = None
        self._camera_was_lost = False
        self.camera_ok = False
        self.feedback_scale = 0.0
        self.uses_feedback = cell.controller.mode in ("fb", "ff+fb")
        self.task = task or load_task(cell.task.file, cell.task.rest_s, cell.limits.master)
        self.compensator = compensator or Compensator(cell)
        self.stream_master = cell.task.source == "stream"
        self.compensator.plan_preview(self.task, streamed=self.stream_master)  # off reply path
        self.replanner = replanner_for(self)  # the preview re-planned in a process of its own
        self.task_t = 0.0
        self.task_done = False
        self.master_qd_estimate = np.zeros(6)
        self.solver_failures = 0
        self.guard_problems = 0
        self.last_diag: Any = None
        self.unmet_sq_sum = 0.0
        self.unmet_n = 0
        self.saturated_cycles = 0
        self.fallback_cycles = 0
        self.stop_sent = {name: False for name in self.channels}
        self._ipoc_only_packets = {name: 0 for name in self.channels}
        self._master_prev_actual: FloatArray | None = None
        self.master_watch = MasterWatch()
        self._compensator_failed = False
        self._not_following: set[str] = set()  # links whose KRC was caught not following
        self._stop: StopPlan | None = None  # planned when a stop begins
        # What each link's last reply did, recorded once it is sent: the row needs the reply's
        # latency, and filling it must not delay the reply.
        self._unrecorded: dict[str, tuple[KrcPacket, float, FloatArray, str]] = {}
        self._latency_s: dict[str, float] = {}

    # ------------------------------------------------------------------ datagrams

    def on_krc_datagram(self, name: str, data: bytes, now_s: float) -> bytes | None:
        """Reply bytes for one KRC datagram, or None when it cannot be answered (no IPOC)."""
        ch = self.channels[name]
        try:
            packet = ch.codec.parse(data)
        except RsiError as exc:
            ch.monitor.on_invalid()
            self.log(
                "krc_packet_invalid",
                link=name,
                reason=exc.reason,
                level="warning",
                rate_key=f"invalid-{name}",
            )
            return None
        verdict = ch.monitor.classify(packet.ipoc, packet.delay)
        if verdict != "new":
            if verdict == "duplicate":
                ch.monitor.duplicates += 1
            elif verdict == "stale":
                ch.monitor.reordered += 1
            self.log(
                f"{verdict}_packet_dropped",
                link=name,
                ipoc=packet.ipoc,
                delay=packet.delay,
                last=ch.monitor.last_ipoc,
                level="warning",
                rate_key=f"{verdict}-{name}",
            )
            return None
        try:
            for ev in ch.monitor.on_packet(packet.ipoc, packet.delay, now_s):
                self._on_link_event(name, ev)
            ch.last_packet = packet
            if ch.link.role == "slave":
                self.krc_clock.advance(packet.ipoc)
            if packet.axis_actual is not None:
                ch.q_actual = np.asarray(packet.axis_actual, dtype=float)
            refused = self._refuse_send_mismatch(ch, packet)
            increment, stop = refused if refused else self._decide(ch, packet, now_s)
        except Exception as exc:
            self._fault(
                "internal_error",
                f"{type(exc).__name__}: {exc}",
                traceback=traceback.format_exc(limit=5),
            )
            increment, stop = self._safe_increment(ch), False
        # Relative mode (#RELATIVE): AK is this cycle's increment. Absolute mode: AK is the total
        # offset from the pose at RSI start, so "nothing moving" is the offset already reached.
        absolute = ch.link.correction_mode == "absolute"
        correction = ch.guard.total_correction() if absolute else increment
        # Python floats: the encoder's arithmetic and formatting on numpy scalars cost more.
        reply = SensorReply(ipoc=packet.ipoc, axis_correction=tuple(correction.tolist()), stop=stop)
        try:
            return ch.codec.build(reply)
        except RsiError as exc:  # a non-finite slipped through: send nothing moving
            self._fault("internal_error", f"reply not encodable: {exc.reason}")
            hold = tuple(ch.guard.total_correction()) if absolute else ZERO6
            return ch.codec.build(SensorReply(ipoc=packet.ipoc, axis_correction=hold, stop=False))

    def on_reply_sent(self, name: str, latency_s: float) -> None:
        self.channels[name].monitor.on_reply(latency_s)
        self._latency_s[name] = latency_s

    def after_reply(self, name: str) -> None:
        """Once every queued packet is answered: the link's recording row, its next command."""
        latency_s = self._latency_s.get(name, 0.0)
        if (pending := self._unrecorded.pop(name, None)) is not None:
            self._write_row(self.channels[name], *pending, latency_us=latency_s * 1e6)
        after_reply(self, name, latency_s)

    def on_camera_datagram(self, data: bytes, now_s: float) -> None:
        try:
            frame = self.camera_codec.parse(data)
        except CameraError as exc:
            self.camera_invalid += 1
            self.log(
                "camera_packet_invalid",
                reason=exc.reason,
                level="warning",
                rate_key="camera-invalid",
            )
            return
        verdict = self.camera_sequence.classify(frame.frame, frame.timestamp_s)
        if verdict == "implausible":
            self.log(
                "camera_frame_implausible",
                frame=frame.frame,
                timestamp_s=frame.timestamp_s,
                last=self.camera_sequence.last,
                level="warning",
                rate_key="camera-implausible",
            )
            return
        if verdict == "restart":
            # The tracker started again: its counter and clock begin anew, so the old frames
            # are no reference; the estimator primes again and health returns with it.
            self.estimator.reset()
            self.log(
                "camera_restart",
                frame=frame.frame,
                timestamp_s=frame.timestamp_s,
                restarts=self.camera_sequence.restarts,
                level="warning",
            )
        if frame.body_found:
            self.estimator.update(
                frame.frame,
                frame.timestamp_s,
                np.asarray(frame.position),
                np.asarray(frame.rotation).reshape(3, 3),
                self.krc_clock.now_s,
            )

    def after_camera(self) -> None:
        """New tracking frames were taken with no KRC packet waiting: the slave's command
        computed ahead is computed again from them (they change it)."""
        replan_slave(self)

    def tick(self, now_s: float) -> None:
        """Periodic checks between packets: silent links, camera health."""
        for name, ch in self.channels.items():
            ev = ch.monitor.check_silent(now_s)
            if ev is not None:
                self._on_link_event(name, ev)
        self._update_camera(self.krc_clock.now_s)

    def request_stop(self, reason: str) -> None:
        self._transition(Event.STOP_REQUESTED, reason)

    # ------------------------------------------------------------------ SEND layout

    def _refuse_send_mismatch(
        self, ch: Channel, packet: KrcPacket
    ) -> tuple[FloatArray, bool] | None:
        """Zeros and Stop=1 for a KRC whose packets never carry the configured SEND elements.

        Such packets look like the RSI 2.x IPOC-only opening packet; after a short grace the
        link is named (what was expected, what arrived) and the session refused, so it does not
        sit answered with zeros forever, "up" and silent.
        """
        name = ch.link.name
        if ch.guard.started or not packet.ipoc_only or not ch.codec.expected_elements:
            self._ipoc_only_packets[name] = 0
            return None
        self._ipoc_only_packets[name] += 1
        if self._ipoc_only_packets[name] < SEND_MISMATCH_GRACE_CYCLES:
            return None
        if self._ipoc_only_packets[name] == SEND_MISMATCH_GRACE_CYCLES:
            expected = list(ch.codec.expected_elements)
            arrived = list(packet.other_elements)
            self.log(
                "krc_send_mismatch",
                link=name,
                expected=expected,
                arrived=arrived,
                packets=SEND_MISMATCH_GRACE_CYCLES,
                hint=f"the KRC's Ethernet config SEND list differs from links.{name}.send",
                level="error",
            )
            self._fault(
                "send_layout_mismatch",
                f"{name}: {SEND_MISMATCH_GRACE_CYCLES} packets without any configured SEND "
                f"element: expected {', '.join(expected)}; arrived "
                f"{', '.join(arrived) if arrived else 'only IPOC'}",
            )
        if ch.has_stop and not self.stop_sent[name]:
            self.stop_sent[name] = True
            self.log("stop_sent", link=name)
        return np.zeros(6), ch.has_stop

    # ------------------------------------------------------------------ loop errors

    def internal_error(self, reason: str) -> None:
        """The I/O shell caught an exception it did not expect: fault, so both arms ramp down."""
        self._fault("internal_error", reason)

    def emergency_reply(self, name: str, ipoc: int) -> bytes | None:
        """A reply for a packet whose normal path raised: one ramp step, Stop=1 once at rest.

        Uses only the guard and the reply template, so it works when parsing or deciding does
        not. None when the IPOC is unknown (nothing can be answered) or even this fails.
        """
        if not 0 <= ipoc <= IPOC_MAX:
            return None
        ch = self.channels[name]
        try:
            started = ch.guard.started
            increment = self._safe_increment(ch) if started else np.zeros(6)
            at_rest = ch.guard.at_rest if started else True
            absolute = ch.link.correction_mode == "absolute"
            correction = ch.guard.total_correction() if absolute and started else increment
            stop = ch.has_stop and at_rest
            if stop and not self.stop_sent[name]:
                self.stop_sent[name] = True
                self.log("stop_sent", link=name)
            return ch.codec.build(
                SensorReply(ipoc=ipoc, axis_correction=tuple(correction), stop=stop)
            )
        except Exception as exc:
            self.log("emergency_reply_failed", link=name, error=repr(exc), level="error")
            return None

    # ------------------------------------------------------------------ decisions

    def _decide(self, ch: Channel, packet: KrcPacket, now_s: float) -> tuple[FloatArray, bool]:
        guard, ahead, ch.ahead = ch.guard, ch.ahead, None
        self.master_watch.on_packet(ch.link.role, packet.ipoc)
        if not guard.started:
            if packet.axis_actual is None:  # RSI 2.x first packet carries only the IPOC
                return np.zeros(6), False
            self._start_link(ch, packet)
        else:
            self._account_cycle(ch, packet)
        if self.safety.state == State.WAITING and all(
            c.guard.started and c.monitor.up for c in self.channels.values()
        ):
            self._transition(Event.LINKS_UP, "both KRCs streaming")
        state = self.safety.state
        if state == State.WAITING:
            # Nothing moves before the session runs: not even the guard's way back inside a
            # limit (a start pose outside the soft limits is refused in _start_link instead).
            self._record_later(ch, packet, now_s, np.zeros(6))
            return np.zeros(6), False
        if state == State.STOPPED or (state == State.FAULT and self._stop_finished(ch)):
            return self._stop_reply(ch)
        if self.safety.ramping:
            increment = self._stop_step(ch, now_s)
            self._after_ramp_step()
            self._record_later(ch, packet, now_s, increment)
            return increment, False
        # Every check above ran on this packet; only the computation below may come from ahead.
        result = use_ahead(self, ch, ahead, packet)
        if result is None:
            qd = self._master_velocity(ch) if ch.link.role == "master" else self._slave_velocity(ch)
            result = guard.apply(qd)
        if result.non_finite:
            self._transition(Event.LIMIT_VIOLATION, f"{ch.link.name}: non-finite command")
        if result.problems:
            self.guard_problems += 1
            self.log(
                "guard_check_failed",
                link=ch.link.name,
                problems=result.problems[:3],
                level="warning",
                rate_key=f"guard-{ch.link.name}",
            )
        if ch.link.role == "master" and not self.stream_master:
            result.increment[:] = 0.0  # the KRL program moves the master; RSI only observes
        self._record_later(ch, packet, now_s, result.increment)
        return result.increment, False

    # ------------------------------------------------------------------ commanded vs measured

    def _start_link(self, ch: Channel, packet: KrcPacket) -> None:
        """RSI started on this link: take the start pose, then check it may be moved from."""
        guard, streamed = ch.guard, ch.link.role == "slave" or self.stream_master
        guard.start(ch.q_actual)
        if ch.link.correction_mode == "absolute" and streamed:
            held = adopt_held_offset(guard, packet.axis_setpoint)
            if held is not None:
                self.log(
                    "absolute_offset_adopted",
                    link=ch.link.name,
                    offset_deg=[round(math.degrees(a), 4) for a in held],
                    level="warning",
                )
        model = servo_model(self.cell, ch.link) if streamed else None
        ch.sync = CommandSync(model, guard, packet.ipoc, packet.delay)
        self._check_start_pose(ch)

    def _account_cycle(self, ch: Channel, packet: KrcPacket) -> None:
        """Keep the commanded position where the KRC really is; fault if it does not follow."""
        sync = ch.sync
        assert sync is not None
        seen = sync.seen_ipoc
        taken_back = sync.account(
            ch.guard,
            packet.ipoc,
            packet.delay,
            ch.monitor.ipoc_step or ch.link.cycle_ms,
            ch.link.correction_mode == "relative",
        )
        if taken_back is not None:
            self.log(
                "correction_not_applied",
                link=ch.link.name,
                ipoc=seen,
                increment_deg=[round(math.degrees(a), 5) for a in taken_back],
                level="warning",
                rate_key=f"unapplied-{ch.link.name}",
            )
        if packet.axis_actual is None or self.safety.terminal:
            return
        finding = sync.following(ch.guard, ch.q_actual, self.cell.safety.following_margin)
        if finding is not None:
            # That KRC does not do what it is sent: a stop only ramps its command plainly.
            self._not_following.add(ch.link.name)
            self._transition(Event.LIMIT_VIOLATION, finding.describe(ch.link.name))

    # ------------------------------------------------------------------ motion

    def _master_velocity(self, ch: Channel) -> FloatArray:
        dt = ch.link.cycle_s
        if not self.stream_master:
            prev = self._master_prev_actual if self._master_prev_actual is not None else ch.q_actual
            raw = (ch.q_actual - prev) / dt
            self._master_prev_actual = ch.q_actual.copy()
            self.master_qd_estimate += 0.5 * (raw - self.master_qd_estimate)
            return np.zeros(6)
        if self.task_done:
            return np.zeros(6)
        self.task_t += dt
        if self.task_t >= self.task.duration_s:
            self.task_done = True
            self.log("task_finished", t_s=round(self.task_t, 3))
        q_next, _, _ = self.task.sample(self.task_t)
        return (np.asarray(q_next) - ch.guard.q_cmd) / dt

    def _master_state(self) -> tuple[FloatArray, FloatArray]:
        """The master's motion as the slave must compensate it (see master_watch.py)."""
        m = self.channels[self.cell.master.name]
        if self.stream_master:
            q, qd = m.guard.q_cmd, m.guard.qd_cmd
        else:
            q, qd = m.q_actual, self.master_qd_estimate
        tracker = m.sync.tracker if m.sync is not None else None
        decel = np.asarray(self.cell.limits.hard_master.acceleration)
        return self.master_watch.state(
            q,
            qd,
            m.guard.q_cmd,
            tracker,
            self.cell.slave.cycle_s,
            m.link.timeout_cycles * m.link.cycle_s,
            decel * self.cell.safety.master_braking_fraction,
        )

    def _slave_velocity(self, ch: Channel) -> FloatArray:
        master = self._master_state()
        now_s = self.krc_clock.now_s
        self._update_camera(now_s)
        self.feedback_scale = self._next_feedback_scale(ch.link.cycle_s)
        try:
            task_t = self.task_t if self.stream_master else None
            cmd = self._slave_step(ch, master, now_s, self.feedback_scale, task_t)
        except Exception:
            self._compensator_failed = True  # a stop then ramps the slave without it
            raise
        self._take_slave_diagnostics(cmd)
        return np.asarray(cmd.qd, dtype=float)

    def _next_feedback_scale(self, dt: float) -> float:
        """The feedback's gain scale this cycle: one ramp step towards on or off."""
        allowed = self.safety.feedback_allowed or self._stop_feedback_allowed()
        target = 1.0 if (self.camera_ok and allowed and self.uses_feedback) else 0.0
        return ramp_feedback(self.feedback_scale, target, dt, self.safety.ramping)

    def _slave_step(
        self, ch: Channel, master: MasterState, now_s: float, scale: float, task_t: float | None
    ) -> SlaveCommand:
        """The compensator's step; its diagnostics are taken separately (compute ahead)."""
        inputs = SlaveInputs(
            q_master=master[0],
            qd_master=master[1],
            q_slave=ch.guard.q_cmd,
            qd_slave_prev=ch.guard.qd_cmd,
            platform=self.estimator.estimate(now_s) if scale > 0 else None,
            feedback_gain_scale=scale,
            task_t_s=task_t,
        )
        return self.compensator.step(inputs, ch.link.cycle_s)

    def _take_slave_diagnostics(self, cmd: SlaveCommand) -> None:
        diag = cmd.diagnostics
        self.last_diag = diag
        self.unmet_sq_sum += float(diag.unmet_norm) ** 2
        self.unmet_n += 1
        self.saturated_cycles += int(bool(diag.saturated))
        if diag.fallback:
            self.fallback_cycles += 1
            self.solver_failures += 1
            if self.solver_failures >= self.cell.safety.max_solver_failures:
                self._compensator_failed = True
                self._fault(
                    "internal_error",
                    f"{self.solver_failures} solver failures in a row ({diag.status})",
                )
        else:
            self.solver_failures = 0

    def _update_camera(self, now_s: float) -> None:
        if not self.uses_feedback:
            return
        healthy = self.estimator.healthy(now_s)
        if not healthy:
            self._healthy_since_s = None
        elif self._healthy_since_s is None:
            self._healthy_since_s = now_s
        healthy_for = 0.0 if self._healthy_since_s is None else now_s - self._healthy_since_s
        if (
            healthy
            and not self.camera_ok
            and self._camera_was_lost
            and healthy_for < CAMERA_BACK_AFTER_S
        ):
            return  # hysteresis: a flickering tracker must not toggle the feedback
        if healthy != self.camera_ok:
            self.camera_ok = healthy
            self._camera_was_lost |= not healthy
            if healthy:
                self.log("camera_up", frames=self.estimator.frames)
                self._transition(Event.CAMERA_BACK, "tracking fresh again")
            else:
                why = "frozen" if self.estimator.frozen() else "stale"
                self.log("camera_down", reason=why, level="warning")
                self._transition(Event.CAMERA_LOST, f"tracking {why}")
        elif (
            not healthy
            and self.safety.state == State.RUNNING
            and now_s - self._running_since_s > self.cell.camera.stale_after_s
        ):
            # Never healthy since the start: the camera gets one stale time to deliver.
            self._camera_was_lost = True
            self.log("camera_down", reason="no usable tracking since start", level="warning")
            self._transition(Event.CAMERA_LOST, "no usable tracking since start")

    # ------------------------------------------------------------------ stops

    def _stop_step(self, ch: Channel, now_s: float) -> FloatArray:
        """One cycle of a stop (stopping or fault): the master ramps, the slave compensates it.

        A streamed master ramps over a length the slave's acceleration box can follow; the slave
        compensates whatever the master does (ramp, braking after a link loss, KRL motion), its
        feedback damping on (control/stops.py), then ramps its remainder to exactly zero. A
        failed compensator, or a KRC caught not following, leaves that arm the plain ramp.
        """
        guard = ch.guard
        ch.stop_cycles += 1
        plan = self._stop or self._plan_stop()
        if ch.link.role == "master":
            if not self.stream_master:
                self._master_velocity(ch)  # keep observing the KRL motion
                return np.zeros(6)
            guard.begin_ramp(plan.master_ramp_cycles)
            return guard.apply(guard.ramp_target()).increment
        compensating = not self._compensator_failed and ch.link.name not in self._not_following
        if compensating and not self._slave_settled(guard):
            if not np.any(self._master_state()[1]):
                plan.master_rest_cycles += 1
            qd = self._slave_velocity(ch)
            if not self._compensator_failed:
                return guard.apply(qd).increment
        guard.begin_ramp(self.cell.safety.ramp_down_cycles)
        return guard.apply(guard.ramp_target()).increment

    def _plan_stop(self) -> StopPlan:
        slave = self.channels[self.cell.slave.name]
        ramp = self.cell.safety.ramp_down_cycles
        plan = self._stop = StopPlan.plan(
            slave.guard.qd_cmd, slave.guard.limits.acceleration, self.cell.slave.cycle_s, ramp
        )
        if plan.master_ramp_cycles > ramp:
            self.log("stop_ramp_stretched", cycles=plan.master_ramp_cycles, configured=ramp)
        return plan

    def _stop_feedback_allowed(self) -> bool:
        """In a stop the feedback damps on until the master has rested for STOP_SETTLE_S."""
        ok = self.safety.ramping and not self._compensator_failed
        return ok and (self._stop is None or self._stop.feedback_on)

    def _slave_settled(self, guard: CommandGuard) -> bool:
        """The master is at rest and the feedback is out: the slave has nothing left to follow."""
        if guard.ramping:
            return True
        _, qd_master = self._master_state()
        return not np.any(qd_master) and self.feedback_scale == 0.0

    def _stop_finished(self, ch: Channel, report: bool = True) -> bool:
        if ch.link.role == "master" and not self.stream_master:
            # RSI only observes a KRL-driven master: keep observing until the slave is done.
            return self._stop_finished(self.channels[self.cell.slave.name], report)
        if ch.guard.at_rest:
            return True
        if self._stop is not None and ch.stop_cycles >= self._stop.bound_cycles:
            if not report:
                return True
            self.log(
                "stop_bound_reached",
                link=ch.link.name,
                cycles=ch.stop_cycles,
                residual_deg_s=[round(math.degrees(v), 6) for v in ch.guard.qd_cmd],
                level="warning",
                rate_key=f"stop-bound-{ch.link.name}",
            )
            return True
        return False

    @property
    def stop_ramps_over(self) -> bool:
        """Every live link has finished its stop (Stop=1 is due): how long a shell waits."""
        if self.safety.state == State.STOPPED:
            return True
        return all(
            self._stop_finished(c, report=False) or not c.monitor.up for c in self.channels.values()
        )

    def _after_ramp_step(self) -> None:
        if self.safety.state == State.STOPPING and all(
            self._stop_finished(c) or not c.monitor.up for c in self.channels.values()
        ):
            self._transition(Event.RAMP_DONE, "both arms at rest")

    def _stop_reply(self, ch: Channel) -> tuple[FloatArray, bool]:
        # Terminal: no more motion, whatever the guard last let through (the KRC holds).
        ch.guard.qd_cmd = np.zeros(6)
        if ch.has_stop and not self.stop_sent[ch.link.name]:
            self.stop_sent[ch.link.name] = True
            self.log("stop_sent", link=ch.link.name)
        return np.zeros(6), ch.has_stop

    def _safe_increment(self, ch: Channel) -> FloatArray:
        try:
            ch.guard.begin_ramp(self.cell.safety.ramp_down_cycles)
            return ch.guard.apply(ch.guard.ramp_target()).increment
        except Exception:
            return np.zeros(6)

    def _check_start_pose(self, ch: Channel) -> None:
        """Refuse a start pose the session must not move from; nothing has moved yet."""
        q0, name = ch.q_actual, ch.link.name
        self.log("rsi_started", link=name, start_pose_deg=[round(math.degrees(a), 3) for a in q0])
        task_start = np.asarray(self.task.start) if self.stream_master else None
        decoupled = self.cell.controller.variant == "decoupled"
        problem = start_pose_problem(name, ch.link.role, q0, ch.guard.limits, task_start, decoupled)
        if problem is not None:
            self._refuse(problem)
        if ch.link.role == "slave":
            self.compensator.reset(q0)

    def _refuse(self, reason: str) -> None:
        self.log("start_pose_refused", reason=reason, level="error")
        self._transition(Event.PRECONDITION_FAILED, reason)

    # ------------------------------------------------------------------ events

    def _on_link_event(self, name: str, ev: LinkEvent) -> None:
        # Each Timeout threshold (50/80/90 %) is its own warning, never rate-limited away.
        key = f"{ev.name}-{name}-{ev.fields.get('fraction', '')}"
        self.log(ev.name, link=name, level=ev.level, rate_key=key, **ev.fields)
        if ev.name == "link_down" and self.safety.state != State.WAITING:
            role = self.channels[name].link.role
            self._transition(
                Event.MASTER_LINK_LOST if role == "master" else Event.SLAVE_LINK_LOST,
                f"{name} silent",
            )
            self._after_ramp_step()
        elif ev.name == "ipoc_restart" and self.safety.active:
            self._fault(
                "internal_error",
                f"{name}: KRC restarted RSI (IPOC jumped from {ev.fields.get('previous')} to "
                f"{ev.fields.get('ipoc')})",
            )
        elif ev.name == "ipoc_restart" and self.safety.state == State.WAITING:
            # RSI restarted before the session began: its start pose is the new origin of the
            # total correction (AXISCORR counts from there).
            self.channels[name].guard.q_start = None

    def _transition(self, event: Event, reason: str) -> None:
        step = self.safety.handle(event, reason)
        if step is not None:
            if step.before == State.WAITING and step.after == State.RUNNING:
                self._running_since_s = self.krc_clock.now_s
            level = (
                "error"
                if step.after == State.FAULT
                else ("warning" if step.after in (State.DEGRADED, State.STOPPING) else "info")
            )
            self.log(
                "safety_state",
                before=step.before.value,
                after=step.after.value,
                trigger=event.value,
                reason=reason,
                level=level,
            )

    def _fault(self, event: str, reason: str, **fields: Any) -> None:
        self.log("fault", kind=event, reason=reason, level="error", **fields)
        self._transition(Event.INTERNAL_ERROR, reason)

    # ------------------------------------------------------------------ recording

    def _record_later(
        self, ch: Channel, packet: KrcPacket, now_s: float, increment: FloatArray
    ) -> None:
        if self.recorder is not None:
            state = self.safety.state.value  # as decided, not when the row is written
            self._unrecorded[ch.link.name] = (packet, now_s, increment.copy(), state)

    def _write_row(
        self,
        ch: Channel,
        packet: KrcPacket,
        now_s: float,
        increment: FloatArray,
        state: str,
        latency_us: float,
    ) -> None:
        if self.recorder is None:
            return
        row = self.recorder.row()
        if row is None:
            return
        row["t_s"] = now_s
        row["link"] = LINKS.index(ch.link.role)
        row["ipoc"] = packet.ipoc
        row["latency_us"] = latency_us
        row["state"] = state
        row["delay"] = packet.delay if packet.delay is not None else -1
        row["q_actual"] = ch.q_actual
        row["q_cmd"] = ch.guard.q_cmd
        row["qd_cmd"] = ch.guard.qd_cmd
        row["increment"] = increment
        diag = self.last_diag if ch.link.role == "slave" else None
        if diag is not None:
            row["qd_feedback"] = diag.feedback_qd
            row["unmet"] = diag.unmet_momentum
            row["solver_status"] = str(diag.status)[:16]
            row["solver_iterations"] = diag.iterations
            row["solve_us"] = diag.solve_time_s * 1e6
            row["saturated"] = diag.saturated
            row["fallback"] = diag.fallback
        else:
            row["qd_feedback"] = 0.0
            row["unmet"] = 0.0
            row["solver_status"] = ""
            row["solver_iterations"] = 0
            row["solve_us"] = 0.0
            row["saturated"] = False
            row["fallback"] = False
        est = self.estimator.estimate(self.krc_clock.now_s)
        row["camera_valid"] = est.valid
        row["camera_velocity"] = est.velocity
        row["camera_position"] = est.position
        row["camera_yaw"] = est.yaw

    # ------------------------------------------------------------------ summaries

    def summary(self) -> dict[str, Any]:
        return core_summary(self)
