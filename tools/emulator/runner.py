"""The emulator's shell: sockets, the clock, the fault schedule, the recording.

``Emulator(cell, scenario, mode, seed).run(duration_s)`` runs two KRCs, the camera and the
plant against a controller listening on the cell's ports, and returns a :class:`Summary`.
``stop()`` (thread-safe) ends a run early; ``run`` can be called from a background thread
(lockstep) - for real time prefer a subprocess (``python -m rsi_emulator``), since the
real-time clock spins on ``perf_counter`` near each deadline and would hold the GIL.

Clock modes:

* ``realtime``: absolute deadlines t0 + k * cycle (no drift); the wait sleeps in ``select``
  to ~0.2 ms before each deadline, then spins. Replies are late if they arrive after the
  reply deadline (default: one cycle after the packet).
* ``lockstep``: emulated time; a cycle ends as soon as every packet sent in it has been
  answered (or a wall-clock timeout passed), the plant advances exactly one cycle. The
  controller is instantaneous in emulated time, so only injected delays make replies late.
  Same scenario + seed -> same results.
"""

from __future__ import annotations

import dataclasses
import gc
import heapq
import json
import logging
import math
import os
import select
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rsi_controller.config import CellConfig, load_cell
from rsi_emulator.camera import CameraCore, CameraSettings, quat_from_matrix, rpy_matrix
from rsi_emulator.channel import Channel, ipoc_of
from rsi_emulator.inject import Injector
from rsi_emulator.krc import KrcCore, KrcSettings, ServoSettings, kuka_abc
from rsi_emulator.krc_files import load_krc_files
from rsi_emulator.plant import ModelError, Plant, PlantOptions, true_model
from rsi_emulator.program import load_program
from rsi_emulator.scenario import Scenario, load_scenario
from rsi_emulator.truth import write_truth

log = logging.getLogger("rsi_emulator")

SPIN_S = 0.0002
#: The KRC drives' model (servo delay, lag, limits) steps at this, or at the plant's step if finer.
SERVO_STEP_S = 0.002
REPLY_CODES = {"ok": 0, "late": 1, "invalid": 2, "none": 3}


class EmulatorError(Exception):
    """The emulator cannot start (bad cell, scenario or deployed files, ports in use)."""


@dataclass
class Summary:
    mode: str
    seed: int
    scenario: str
    duration_s: float
    cycles: int
    wall_s: float
    plant_cpu_s: float  # the plant's integration, CPU time of the emulator's thread
    links: dict[str, dict[str, Any]]
    camera: dict[str, Any]
    platform: dict[str, float]
    faults: dict[str, int]
    record: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "seed": self.seed,
            "scenario": self.scenario,
            "duration_s": self.duration_s,
            "cycles": self.cycles,
            "wall_s": self.wall_s,
            "plant_cpu_s": self.plant_cpu_s,
            "links": self.links,
            "camera": self.camera,
            "platform": self.platform,
            "faults": self.faults,
            "record": self.record,
        }

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), indent=2, default=_json_default)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)


class Emulator:
    """Two KRCs, the camera and the plant; see the module docstring."""

    def __init__(
        self,
        cell: CellConfig | str | Path,
        scenario: Scenario | str | Path | None = None,
        mode: str = "lockstep",
        seed: int = 0,
        *,
        record: str | Path | None = None,
        krc_dirs: dict[str, Path] | None = None,
        plant_options: PlantOptions | None = None,
        spin_s: float = SPIN_S,
        rt_priority: int = 0,
    ) -> None:
        if mode not in ("lockstep", "realtime"):
            raise EmulatorError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
        self.cell = cell if isinstance(cell, CellConfig) else load_cell(cell)
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.mode = mode
        self.seed = int(seed)
        self.record_path = Path(record) if record else None
        self.spin_s = spin_s
        self.rt_priority = int(rt_priority)
        self._stop = threading.Event()
        self.running = threading.Event()
        sc = self.scenario
        cell_cfg = self.cell
        seeds = np.random.SeedSequence(self.seed).spawn(6)
        rng_ipoc = np.random.default_rng(seeds[0])
        self.model = true_model(
            cell_cfg.model,
            ModelError(
                payload_mass_scale_master=sc.master_payload_mass_scale,
                payload_mass_scale_slave=sc.slave_payload_mass_scale,
                platform_mass_scale=sc.platform_mass_scale,
                platform_com_offset=sc.platform_com_offset,
                cable_stiffness_scale=sc.cable_stiffness_scale,
            ),
        )
        master_source = sc.master_source or cell_cfg.task.source
        self.master_source = master_source
        program = None
        master_start = np.array(cell_cfg.master.start_pose)
        if master_source == "krc":
            task_file = sc.task_file or cell_cfg.task.file
            program, master_start = load_program(
                task_file, cell_cfg.task.rest_s, cell_cfg.limits.master
            )
        plant_options = plant_options or PlantOptions(
            substep_s=sc.plant_substep_s, mass_matrix=sc.plant_mass_matrix
        )
        cycle_s = cell_cfg.master.cycle_s
        if abs(cycle_s / plant_options.substep_s - round(cycle_s / plant_options.substep_s)) > 1e-9:
            raise EmulatorError(
                f"plant substep {plant_options.substep_s * 1000:g} ms must divide "
                f"the {cycle_s * 1000:g} ms cycle"
            )
        self.plant = Plant(
            self.model, master_start, np.array(cell_cfg.slave.start_pose), plant_options
        )
        rot0 = rpy_matrix(sc.initial_rpy)
        self.plant.set_platform(
            np.array(sc.initial_xyz),
            quat_from_matrix(rot0),
            np.concatenate([sc.initial_velocity, sc.initial_rate]),
        )
        self.cores: dict[str, KrcCore] = {}
        self.channels: dict[str, Channel] = {}
        for i, (role, link) in enumerate((("master", cell_cfg.master), ("slave", cell_cfg.slave))):
            files = load_krc_files(cell_cfg, role, (krc_dirs or {}).get(role))
            if sc.timeout_cycles is not None:
                files = dataclasses.replace(
                    files,
                    context=dataclasses.replace(files.context, timeout_cycles=sc.timeout_cycles),
                )
            hard = cell_cfg.limits.hard_master if role == "master" else cell_cfg.limits.hard_slave
            servo = ServoSettings(
                delay_cycles=sc.servo_delay_cycles,
                lag_s=sc.servo_lag_s,
                velocity_limit=tuple(v * sc.drive_limit_scale for v in hard.velocity),
                acceleration_limit=tuple(a * sc.drive_limit_scale for a in hard.acceleration),
            )
            ipoc_start = (
                sc.ipoc_start
                if sc.ipoc_start is not None
                else int(rng_ipoc.integers(10**9, 10**12)) * 4
            )
            settings = KrcSettings(
                name=role,
                cycle_ms=link.cycle_ms,
                ipoc_step_ms=sc.ipoc_step_ms,
                ipoc_start=ipoc_start + i * 4,
                correction_mode=link.correction_mode,
                timeout_counting=sc.timeout_counting,
                lower_limit=hard.lower,
                first_packet_ipoc_only=sc.first_packet_ipoc_only,
                upper_limit=hard.upper,
                servo=servo,
            )
            start = master_start if role == "master" else np.array(link.start_pose)
            core = KrcCore(
                settings,
                files,
                start,
                self._kinematics(role),
                program if role == "master" else None,
            )
            self.cores[role] = core
            self.channels[role] = Channel(
                role, core, files, sc.faults, np.random.default_rng(seeds[1 + i]), link.krc_ip
            )
        cam = cell_cfg.camera
        self.camera = CameraCore(
            CameraSettings(
                body_id=cam.body_id,
                body_to_platform=cam.body_to_platform,
                period_s=sc.camera_period_s or cam.period_s,
                latency_s=sc.camera_latency_s if sc.camera_latency_s is not None else cam.latency_s,
                noise_m=sc.camera_noise_m,
                noise_rad=sc.camera_noise_rad,
                start_time_of_day_s=float(rng_ipoc.uniform(20000.0, 60000.0)),
                restarts_at_s=tuple(f.end_s for f in sc.faults if f.kind == "camera_restart"),
            ),
            np.random.default_rng(seeds[3]),
        )
        self.camera_dest = (
            cam.listen_host if cam.listen_host != "0.0.0.0" else "127.0.0.1",
            cam.listen_port,
        )
        self.camera_faults = [
            f
            for f in sc.faults
            if f.kind in ("camera_dropout", "camera_frozen", "camera_restart")
            or (f.kind in ("loss", "delay") and f.link == "camera")
        ]
        self.injector = Injector(sc.faults, np.random.default_rng(seeds[5]))
        self.camera_rng = np.random.default_rng(seeds[4])
        self.cycle_s = cell_cfg.master.cycle_s
        self.reply_deadline_s = min(sc.reply_deadline_s or self.cycle_s, self.cycle_s)
        self.substeps = max(1, round(self.cycle_s / self.plant.options.substep_s))
        self.dt = self.cycle_s / self.substeps
        # The drives keep their fine step; a longer plant step sees their velocity change.
        self.servo_steps = max(1, round(self.dt / SERVO_STEP_S))
        self.servo_dt = self.dt / self.servo_steps
        self.camera_counts: dict[str, int] = {"sent": 0, "lost": 0, "delayed": 0}
        self._rec: dict[str, list[Any]] = {}
        self.plant_cpu_s = 0.0
        self._ran = False
        self._pending_record: tuple[float, dict[str, Any], dict[str, Any]] | None = None

    # ------------------------------------------------------------------ helpers

    def _kinematics(self, role: str):  # type: ignore[no-untyped-def]
        cell = self.plant.cell

        def fk(q: np.ndarray) -> tuple[float, ...]:
            pos, rot = cell.arm_frame_in_base(role, q, "flange")  # type: ignore[arg-type]
            return (float(pos[0]), float(pos[1]), float(pos[2]), *kuka_abc(rot))

        return fk

    def _raise_priority(self) -> tuple[int, int] | None:
        """SCHED_FIFO for the real-time loop if asked (needs CAP_SYS_NICE); the old policy."""
        if self.rt_priority <= 0 or not hasattr(os, "sched_setscheduler"):
            return None
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
        except (PermissionError, OSError) as exc:
            log.warning(
                "SCHED_FIFO %d refused (%s): running at normal priority", self.rt_priority, exc
            )
            return None
        return old

    def stop(self) -> None:
        """End the run at the next cycle boundary (thread-safe)."""
        self._stop.set()

    # ------------------------------------------------------------------ run

    def run(
        self, duration_s: float | None = None, summary_path: str | Path | None = None
    ) -> Summary:
        """Run until the duration, ``stop()``, or both KRCs have ended RSI; once per instance."""
        if self._ran:
            raise EmulatorError(
                "an Emulator runs once (its KRCs and plant carry the state); build a new one"
            )
        self._ran = True
        duration = self.scenario.duration_s if duration_s is None else float(duration_s)
        n_cycles = max(1, round(duration / self.cycle_s))
        cam_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for ch in self.channels.values():
            ch.open()
        # Real time: a full collection costs 15-26 ms on these machines (docs/design.md section 6),
        # more than a cycle; the loop makes no reference cycles worth collecting, so the
        # collector is off for the run (frozen start-up objects, re-enabled afterwards).
        # Done before the clock starts, or the first cycles would already be late.
        gc_was_enabled = gc.isenabled()
        old_policy = None
        if self.mode == "realtime":
            gc.collect()
            gc.freeze()
            gc.disable()
            old_policy = self._raise_priority()
        wall0 = time.perf_counter()
        self._t0 = wall0
        self._t0_ns = int(wall0 * 1e9)
        self._clock_offset_ns = time.time_ns() - time.perf_counter_ns()
        self.running.set()
        cycles = 0
        try:
            for k in range(n_cycles):
                rsi_over = not any(c.active for c in self.cores.values())
                if self._stop.is_set() or (rsi_over and not self.scenario.plant_run_on_after_rsi):
                    break
                self._cycle(k, cam_sock)
                cycles += 1
        finally:
            self._flush_record()
            if old_policy is not None:
                os.sched_setscheduler(0, old_policy[0], os.sched_param(old_policy[1]))
            if self.mode == "realtime":
                gc.unfreeze()
                if gc_was_enabled:
                    gc.enable()
            self.running.clear()
            for ch in self.channels.values():
                ch.close()
            cam_sock.close()
        wall = time.perf_counter() - wall0
        summary = self._summary(cycles, wall)
        if self.record_path is not None:
            self._save_record()
            summary.record = str(self.record_path)
        if summary_path is not None:
            Path(summary_path).write_text(summary.to_json() + "\n", encoding="utf-8")
        return summary

    def _now(self) -> float:
        return (time.perf_counter_ns() - self._t0_ns) * 1e-9

    def _cycle(self, k: int, cam_sock: socket.socket) -> None:
        t_k = k * self.cycle_s
        t_next = t_k + self.cycle_s
        deadline = t_k + self.reply_deadline_s
        realtime = self.mode == "realtime"
        wall_k = time.perf_counter()
        for f in self.scenario.faults:
            if f.kind == "krc_restart" and t_k <= f.start_s < t_next:
                for role, core in self.cores.items():
                    if f.link in (role, "both"):
                        core.force_restart(f.ipoc_jump)
                        self.channels[role]._count("krc_restart")
        if realtime:
            self._wait_until(t_k, cam_sock)
        # Packets of this cycle: the state at t_k.
        expected: dict[str, set[int]] = {}
        for role, core in self.cores.items():
            data = core.begin_cycle(t_k)
            ch = self.channels[role]
            if data is not None:
                ch.schedule("send", ch.route("from_krc", data, t_k), t_k)
            self.injector.send(role, data, t_k, t_next, ch.sock, ch.dest)
            expected[role] = set()
        self.injector.send("camera", None, t_k, t_next, cam_sock, self.camera_dest)
        if realtime:
            self._fire_timers(self._now(), cam_sock)
        state_row = self._snapshot(t_k)
        if not realtime:
            # The packets leave before the plant's work, so the controller computes meanwhile.
            self._lockstep_send(deadline, expected)
        self._flush_record()  # the previous cycle's row, now that the packets are out
        cpu0 = time.thread_time()
        self._integrate(t_k)
        self.plant_cpu_s += time.thread_time() - cpu0
        if realtime:
            self._wait_until(deadline, cam_sock)
        else:
            self._lockstep_wait(t_k, deadline, expected)
            if any(c.silent(t_k) for c in self.channels.values()):
                # The sensor PC notices a silent link on its wall clock, as in a real cell: those
                # cycles pass in real time, not as fast as the other link answers.
                time.sleep(max(0.0, wall_k + self.cycle_s - time.perf_counter()))
            # Frames due by the next cycle go out now, before the next packets: a sensor PC that
            # reads its camera socket before a KRC packet (rsi-controller does) sees them first.
            self._send_camera(t_next, cam_sock)
        outcomes = {role: core.end_cycle() for role, core in self.cores.items()}
        self._pending_record = (t_k, state_row, outcomes)

    def _flush_record(self) -> None:
        if self._pending_record is not None:
            self._record(*self._pending_record)
            self._pending_record = None

    # -- realtime ------------------------------------------------------------

    def _fire_timers(self, now: float, cam_sock: socket.socket) -> None:
        for _role, ch in self.channels.items():
            while ch.timers and ch.timers[0].release <= now:
                item = heapq.heappop(ch.timers)
                if item.kind == "send":
                    self._send(ch, item.data)
                else:
                    ch.core.on_datagram(item.data, now)
        self._send_camera(now, cam_sock)

    def _send(self, ch: Channel, data: bytes) -> None:
        assert ch.sock is not None
        # Stamped before sendto: on loopback the reply can be queued before sendto returns.
        ch.core.mark_sent(ipoc_of(data), self._now())
        try:
            ch.sock.sendto(data, ch.dest)
        except OSError as exc:  # e.g. ECONNREFUSED reported from an earlier ICMP
            ch._count("send_error")
            log.debug("%s: send failed: %s", ch.name, exc)

    def _receive_all(self) -> None:
        for ch in self.channels.values():
            while True:
                got = ch.recv(self._clock_offset_ns, self._t0_ns)
                if got is None:
                    break
                data, t = got
                for release, payload in ch.route("to_krc", data, t):
                    if release <= t:
                        ch.core.on_datagram(payload, t)
                    else:
                        ch.schedule("deliver", [(release, payload)], t)

    def _wait_until(self, target: float, cam_sock: socket.socket) -> None:
        socks = [ch.sock for ch in self.channels.values() if ch.sock is not None]
        while True:
            now = self._now()
            self._receive_all()
            self._fire_timers(now, cam_sock)
            now = self._now()
            if now >= target:
                return
            wake = min(
                [target, self.camera.next_release()]
                + [ch.next_timer() for ch in self.channels.values()]
            )
            remaining = wake - now
            if remaining > self.spin_s:
                select.select(socks, [], [], remaining - self.spin_s)
            elif remaining > 0:
                select.select(socks, [], [], 0)

    # -- lockstep ------------------------------------------------------------

    def _lockstep_send(self, deadline: float, expected: dict[str, set[int]]) -> None:
        # Sends whose (emulated) release falls before the deadline go out, in release order.
        for ch in self.channels.values():
            while ch.timers and ch.timers[0].release < deadline + 1e-12:
                item = heapq.heappop(ch.timers)
                if item.kind == "send":
                    ipoc = ipoc_of(item.data)
                    self._send(ch, item.data)
                    if ipoc is not None and not ch.core.files.ethernet.only_send:
                        expected[ch.name].add(ipoc)
                        ch.sent_times[ipoc] = item.release
                else:
                    ch.core.on_datagram(item.data, self._now())

    def _lockstep_wait(self, t_k: float, deadline: float, expected: dict[str, set[int]]) -> None:
        socks = {ch.sock: ch for ch in self.channels.values() if ch.sock is not None}
        wall_end = time.perf_counter() + self.scenario.lockstep_timeout_s
        while any(expected.values()):
            remaining = wall_end - time.perf_counter()
            if remaining <= 0:
                break
            ready, _, _ = select.select(list(socks), [], [], remaining)
            for sock in ready:
                self._lockstep_read(socks[sock], deadline, expected)
        # Late arrivals that are already queued (duplicates) are read now, not next cycle.
        ready, _, _ = select.select(list(socks), [], [], 0)
        for sock in ready:
            self._lockstep_read(socks[sock], deadline, expected)
        if len(self.channels["master"].sent_times) > 256:
            for ch in self.channels.values():
                ch.sent_times = {i: t for i, t in ch.sent_times.items() if t > t_k - 1.0}

    def _lockstep_read(self, ch: Channel, deadline: float, expected: dict[str, set[int]]) -> None:
        while True:
            got = ch.recv(self._clock_offset_ns, self._t0_ns)
            if got is None:
                return
            data, t_wall = got
            ipoc = ipoc_of(data)
            pending = expected[ch.name]
            if ipoc in pending:
                # Answering the newest packet settles the older ones: a sensor PC that catches
                # up after a stall answers only the newest (docs/design.md section 3).
                pending.difference_update([i for i in pending if i <= ipoc])
            elif pending:
                pending.discard(min(pending))  # a reply with a wrong IPOC still answers a packet
            # Emulated arrival: the controller is instantaneous, only injected delays count.
            sent_at = (
                ch.sent_times.get(ipoc, ch.core.time_s) if ipoc is not None else ch.core.time_s
            )
            for release, payload in ch.route("to_krc", data, sent_at):
                if release < deadline + 1e-12:
                    ch.core.on_datagram(payload, t_wall)
                else:
                    ch.schedule("deliver", [(release, payload)], sent_at)

    # ------------------------------------------------------------------ plant, camera

    def _integrate(self, t_k: float) -> None:
        master, slave = self.cores["master"], self.cores["slave"]
        plant = self.plant
        dt = self.dt
        plant.begin_cycle()
        for i in range(self.substeps):
            t = t_k + i * dt
            if t + 1e-9 >= self.camera.next_sample_s:
                # The frame of the pose at t (before this substep): frames at 0, 80, 160 ms ...
                dropout = any(
                    f.kind in ("camera_dropout", "camera_restart") and f.active(t)
                    for f in self.camera_faults
                )
                frozen = any(f.kind == "camera_frozen" and f.active(t) for f in self.camera_faults)
                extra = max(
                    [f.delay_s for f in self.camera_faults if f.kind == "delay" and f.active(t)],
                    default=0.0,
                )
                if extra:
                    self.camera_counts["delayed"] += 1
                self.camera.sample(
                    t,
                    plant.q[:3].copy(),
                    plant.platform_rotation,
                    dropout=dropout,
                    frozen=frozen,
                    extra_latency_s=extra,
                )
            qm, qdm, qddm = master.servo_advance(self.servo_dt, self.servo_steps)
            qs, qds, qdds = slave.servo_advance(self.servo_dt, self.servo_steps)
            plant.step(
                np.concatenate([qm, qs]),
                np.concatenate([qdm, qds]),
                np.concatenate([qddm, qdds]),
                dt,
            )

    def _send_camera(self, now: float, cam_sock: socket.socket) -> int:
        sent = 0
        for data in self.camera.due(now):
            faults = [
                f for f in self.camera_faults if f.kind in ("loss", "delay") and f.active(now)
            ]
            if any(f.kind == "loss" and self.camera_rng.random() < f.probability for f in faults):
                self.camera_counts["lost"] += 1
                continue
            try:
                cam_sock.sendto(data, self.camera_dest)
                self.camera_counts["sent"] += 1
                sent += 1
            except OSError:
                self.camera_counts["send_error"] = self.camera_counts.get("send_error", 0) + 1
        return sent

    # ------------------------------------------------------------------ recording

    def _snapshot(self, t: float) -> dict[str, Any]:
        p = self.plant
        return {
            "t": t,
            "platform_q": p.q[:7].copy(),
            "platform_twist_world": p.platform_twist_world(),
            "master_q": self.cores["master"].q_actual.copy(),
            "master_qd": self.cores["master"].qd_actual.copy(),
            "slave_q": self.cores["slave"].q_actual.copy(),
            "slave_qd": self.cores["slave"].qd_actual.copy(),
        }

    def _record(self, t: float, row: dict[str, Any], outcomes: dict[str, Any]) -> None:
        rec = self._rec
        for key, value in row.items():
            rec.setdefault(key, []).append(value)
        for role, o in outcomes.items():
            core = self.cores[role]
            for key, value in (
                ("ipoc", o.ipoc),
                ("reply", REPLY_CODES[o.reply]),
                ("ak_received_deg", o.correction_received_deg),
                ("correction_applied", o.correction_applied_rad),
                ("correction_total", o.total_correction_rad),
                ("setpoint", o.setpoint_rad),
                ("programmed", core.programmed.copy()),
                ("latency_s", o.latency_s),
                ("sent_at_s", o.sent_at_s),
                ("delay", core.delay_count),
                ("late", core.late),
                ("invalid", core.invalid),
                ("active", core.active),
            ):
                rec.setdefault(f"{role}_{key}", []).append(value)

    def _save_record(self) -> None:
        assert self.record_path is not None
        write_truth(self.record_path, self._rec, self.cycle_s)

    def _summary(self, cycles: int, wall: float) -> Summary:
        links = {role: core.summary() for role, core in self.cores.items()}
        for role, ch in self.channels.items():
            links[role]["faults"] = dict(ch.counts)
            links[role]["destination"] = f"{ch.dest[0]}:{ch.dest[1]}"
        platform: dict[str, float] = {}
        if self._rec.get("platform_q"):
            pq = np.asarray(self._rec["platform_q"])
            xy = np.hypot(pq[:, 0], pq[:, 1]) * 1000.0
            x, y, z, w = pq[:, 3], pq[:, 4], pq[:, 5], pq[:, 6]
            yaw = np.arctan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z)) * 1000.0
            platform = {
                "xy_rms_mm": float(np.sqrt(np.mean(xy**2))),
                "xy_peak_mm": float(xy.max()),
                "yaw_rms_mrad": float(np.sqrt(np.mean(yaw**2))),
                "yaw_peak_mrad": float(np.abs(yaw).max()),
            }
        fault_totals: dict[str, int] = {}
        for ch in self.channels.values():
            for k, v in ch.counts.items():
                fault_totals[k] = fault_totals.get(k, 0) + v
        camera = {
            "frames": self.camera.frames_sampled,
            "dropped": self.camera.frames_dropped,
            "frozen": self.camera.frames_frozen,
            "restarts": self.camera.restarts,
            **self.camera_counts,
        }
        return Summary(
            mode=self.mode,
            seed=self.seed,
            scenario=self.scenario.name,
            duration_s=cycles * self.cycle_s,
            cycles=cycles,
            wall_s=wall,
            plant_cpu_s=self.plant_cpu_s,
            links=links,
            camera=camera,
            platform=platform,
            faults={**fault_totals, **self.injector.counts},
        )
