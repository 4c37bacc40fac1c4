"""End to end over loopback UDP: the service against the emulator (lockstep, short manoeuvres).

The emulator runs as its own process, validates every reply like a KRC (IPOC echoed, layout,
numbers) and breaks off after Timeout bad cycles, so "no late, no invalid, no break-off" here
is the KRC's verdict, not the controller's opinion of itself.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import REPO, write_cell, write_scenario

from rsi_controller.analysis.metrics import load_truth, platform_metrics
from rsi_controller.service.recorder import LINKS, read_recording
from rsi_controller.service.session import RunResult, RunSpec, run_session

NOISE = "camera: {noise_mm: 0.3, noise_mrad: 0.2}\n"


def run(
    tmp: Path, name: str, duration_s: float, scenario_text: str | None = None, **cell_kw: object
) -> tuple[RunResult, object]:
    cell = write_cell(tmp, **cell_kw)  # type: ignore[arg-type]
    scenario = write_scenario(tmp, scenario_text) if scenario_text else None
    result = run_session(
        RunSpec(
            name=name,
            cell=cell,
            out_dir=tmp / "out",
            duration_s=duration_s,
            seed=3,
            scenario=scenario,
        )
    )
    return result, cell


def events(result: RunResult) -> list[dict[str, object]]:
    return [json.loads(line) for line in result.log.read_text().splitlines() if line.strip()]


def states(result: RunResult) -> list[str]:
    return [str(e["after"]) for e in events(result) if e["event"] == "safety_state"]


def rows(result: RunResult, link: str) -> np.ndarray:
    _, r = read_recording(result.recording)
    return r[r["link"] == LINKS.index(link)]


def assert_krc_content(result: RunResult) -> None:
    for role in ("master", "slave"):
        link = result.emulator["links"][role]
        assert link["invalid"] == 0, (role, link)
        assert link["late"] == 0, (role, link)
        assert not link["broke_off"], (role, link["reason"])
        assert link["replies"] == link["packets"], (role, link)


def test_clean_short_manoeuvre(tmp_path: Path):
    result, _ = run(tmp_path, "clean", 7.0, NOISE)
    assert_krc_content(result)
    assert result.controller["state"] == "stopped"
    assert states(result)[0] == "running"
    master = rows(result, "master")
    # The master really performed the stroke: A2 went out by ~8 deg and came back.
    a2 = np.degrees(master["q_cmd"][:, 1] - master["q_cmd"][0, 1])
    assert a2.max() == pytest.approx(8.0, abs=0.3)
    assert abs(a2[-1]) < 0.2
    slave = rows(result, "slave")
    assert np.any(np.abs(slave["qd_cmd"]).max(axis=0) > 1e-3), "the slave compensated"
    assert result.controller["links"]["slave"]["invalid"] == 0


def test_absolute_correction_mode(tmp_path: Path):
    # AK is then the total offset from the RSI start pose (HOLDON=1), not a per-cycle increment.
    # Feedforward only: the camera's frame timing in lockstep may differ by a cycle between two
    # runs on a loaded machine, and the comparison is about the wire, not the feedback.
    (tmp_path / "rel").mkdir()
    relative, _ = run(tmp_path / "rel", "relative", 7.0, NOISE, controller={"mode": "ff"})
    absolute, _ = run(
        tmp_path, "absolute", 7.0, NOISE, correction_mode="absolute", controller={"mode": "ff"}
    )
    assert_krc_content(absolute)
    assert absolute.controller["state"] == "stopped"
    a = load_truth(absolute.truth)
    r = load_truth(relative.truth)
    # The same commands reach the drives in both modes: the arms move the same way, up to the
    # wire's 1e-6 deg rounding (accumulated over the increments in relative mode, and amplified
    # where the drives' acceleration limit binds). A mode mix-up would be off by degrees.
    np.testing.assert_allclose(a.master_q, r.master_q, atol=1e-4)
    np.testing.assert_allclose(a.slave_q, r.slave_q, atol=1e-3)
    stroke = np.degrees(np.ptp(a.master_q[:, 1]))
    assert stroke == pytest.approx(8.0, abs=0.3)


def test_camera_dropout_degrades_then_recovers(tmp_path: Path):
    scenario = NOISE + "faults:\n  - {kind: camera_dropout, start_s: 3.0, end_s: 4.5}\n"
    result, _ = run(tmp_path, "dropout", 7.0, scenario)
    assert_krc_content(result)
    seq = states(result)
    assert seq[:3] == ["running", "degraded", "running"], seq
    slave = rows(result, "slave")
    degraded = slave[slave["state"] == "degraded"]
    assert degraded.size > 50
    # Feedforward continued while the camera was away: the slave kept moving with the master.
    assert np.abs(degraded["qd_cmd"]).max() > 1e-3


def test_network_faults_are_ridden_through(tmp_path: Path):
    # Lockstep waits for every reply of a cycle; a reordered packet is (rightly) never answered,
    # so keep that wait short of the service's 300 ms silence detection.
    scenario = NOISE + (
        "krc: {lockstep_timeout_ms: 150}\n"
        "faults:\n"
        "  - {kind: loss, link: both, direction: both, start_s: 1.5, end_s: 2.5, probability: 0.1}\n"
        "  - {kind: delay, link: slave, direction: to_krc, start_s: 2.6, end_s: 2.7, delay_ms: 30}\n"
        "  - {kind: duplicate, link: both, direction: from_krc, start_s: 3.0, end_s: 4.0,"
        " probability: 0.3}\n"
        "  - {kind: reorder, link: master, direction: from_krc, start_s: 4.0, end_s: 5.0,"
        " probability: 0.2}\n"
    )
    result, _ = run(tmp_path, "faults", 7.0, scenario)
    for role in ("master", "slave"):
        assert not result.emulator["links"][role]["broke_off"], result.emulator["links"][role]
    assert result.controller["state"] == "stopped", result.controller["cause"]
    assert result.controller["cause"].startswith("stop_requested")
    links = result.controller["links"]
    # Both copies of a duplicated datagram usually arrive in one read: the newer is answered and
    # the other skipped; a copy arriving after its twin was answered is dropped as a duplicate.
    dropped = sum(links[r]["duplicates"] + links[r]["skipped_stale"] for r in ("master", "slave"))
    assert dropped > 10
    assert links["master"]["reordered"] + links["master"]["skipped_stale"] > 0
    assert links["master"]["ipoc_restarts"] == links["slave"]["ipoc_restarts"] == 0
    # No packet was answered twice: the KRC counts a second reply for the same packet.
    for role in ("master", "slave"):
        assert result.emulator["links"][role]["duplicates"] == 0


def test_slave_link_loss_brings_the_master_to_rest(tmp_path: Path):
    # Silence is judged on the wall clock (300 ms) while lockstep runs several times faster
    # than real time: the loss is noticed seconds later in emulated time, so the stroke is
    # long and the emulator runs on long enough to see the stop arrive.
    scenario = NOISE + "faults:\n  - {kind: silent, link: slave, start_s: 2.0, end_s: 1000}\n"
    result, cell = run(
        tmp_path,
        "slave-lost",
        16.0,
        scenario,
        safety={"link_silent_cycles": 25},
        stroke_half_s=5.0,  # still moving when the loss is noticed, however fast lockstep runs
    )
    seq = states(result)
    assert seq[:2] == ["running", "stopping"], seq
    master = rows(result, "master")
    first = np.flatnonzero(master["state"] == "stopping")[0]
    speed = np.abs(master["qd_cmd"]).max(axis=1)
    assert speed[first - 1] > 1e-3, "the master was moving when the slave went silent"
    ramp = cell.safety.ramp_down_cycles
    assert np.all(speed[first + ramp + 2 :] == 0.0), "master at rest within the ramp"
    assert result.emulator["links"]["master"]["state"] == "stopped", "Stop=1 reached the master"
    assert result.controller["cause"].startswith("slave_link_lost")


def test_master_link_loss_makes_the_slave_hold(tmp_path: Path):
    # Silence is judged on the wall clock (300 ms) while lockstep runs several times faster
    # than real time: the loss is noticed seconds later in emulated time, so the stroke is
    # long and the emulator runs on long enough to see the stop arrive.
    scenario = NOISE + "faults:\n  - {kind: silent, link: master, start_s: 2.0, end_s: 1000}\n"
    result, _ = run(
        tmp_path,
        "master-lost",
        16.0,
        scenario,
        safety={"link_silent_cycles": 25},
        stroke_half_s=5.0,  # still moving when the loss is noticed, however fast lockstep runs
    )
    assert states(result)[:2] == ["running", "stopping"]
    slave = rows(result, "slave")
    first = np.flatnonzero(slave["state"] == "stopping")[0]
    assert np.abs(slave["qd_cmd"][first - 1]).max() > 1e-4, "the slave was compensating"
    # The slave compensates the master's braking, lets its feedback ramp out, then ramps its
    # own remainder to exactly zero; Stop=1 ends its RSI.
    speed = np.abs(slave["qd_cmd"]).max(axis=1)
    assert speed[-1] == 0.0
    assert result.emulator["links"]["slave"]["state"] == "stopped"


def test_master_running_its_own_krl_motion_is_compensated(tmp_path: Path):
    scenario = NOISE + "master_source: krc\n"
    result, _ = run(tmp_path, "krc-master", 7.0, scenario, task_source="krc")
    assert_krc_content(result)
    master = rows(result, "master")
    assert not np.any(master["increment"]), "RSI only observes the master"
    moved = np.degrees(np.ptp(master["q_actual"][:, 1]))
    assert moved == pytest.approx(8.0, abs=0.5), "the KRC ran the stroke itself"
    slave = rows(result, "slave")
    assert np.abs(slave["qd_cmd"]).max() > 1e-3, "the slave compensated the observed motion"
    (tmp_path / "none").mkdir()
    none, _ = run(
        tmp_path / "none", "krc-none", 7.0, scenario, task_source="krc", controller={"mode": "none"}
    )
    comp_rms = platform_metrics(load_truth(result.truth))["rms_xy_mm"]
    none_rms = platform_metrics(load_truth(none.truth))["rms_xy_mm"]
    assert comp_rms < 0.5 * none_rms, (comp_rms, none_rms)


class Injector(threading.Thread):
    """Sends datagrams at a KRC port from a given source address while a run goes on."""

    def __init__(self, source_ip: str, port: int, payload: bytes, count: int, period_s: float):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((source_ip, 0))
        self.port, self.payload, self.count, self.period_s = port, payload, count, period_s
        self.sent = 0

    def run(self) -> None:
        time.sleep(0.5)
        for _ in range(self.count):
            self.sock.sendto(self.payload, ("127.0.0.1", self.port))
            self.sent += 1
            time.sleep(self.period_s)
        self.sock.close()


def _run_with_injector(tmp: Path, name: str, source_ip: str, payloads: list[bytes]) -> RunResult:
    cell = write_cell(tmp)
    injectors = [Injector(source_ip, cell.slave.listen_port, p, 40, 0.01) for p in payloads]
    for inj in injectors:
        inj.start()
    # A datagram lost on loopback under the burst would otherwise hold lockstep for its 1 s reply
    # wait, longer than the service's silence time: keep the wait short of it.
    scenario = write_scenario(tmp, NOISE + "krc: {lockstep_timeout_ms: 150}\n")
    spec = RunSpec(
        name=name, cell=cell, out_dir=tmp / "out", duration_s=6.0, seed=3, scenario=scenario
    )
    result = run_session(spec)
    for inj in injectors:
        inj.join(5)
        assert inj.sent == 40
    return result


def test_datagrams_from_a_foreign_address_are_ignored(tmp_path: Path):
    # A well-formed packet with a plausible IPOC, but from an address that is not the KRC.
    forged = (
        b'<Rob Type="KUKA"><AIPos A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>123</IPOC></Rob>'
    )
    result = _run_with_injector(tmp_path, "foreign", "127.0.0.2", [forged])
    assert_krc_content(result)
    slave = result.controller["links"]["slave"]
    assert slave["foreign"] == 40
    assert slave["invalid"] == 0
    assert any(
        e["event"] == "foreign_datagram_dropped" and e["source"] == "127.0.0.2"
        for e in events(result)
    )


def test_malformed_burst_does_not_stop_valid_replies(tmp_path: Path):
    junk = [
        b"<Rob><IPOC>12",
        b"\xff\xfe garbage",
        b"<!DOCTYPE x [<!ENTITY a 'b'>]><Rob/>",
        b"<Rob>" + b"x" * 20000,  # oversized for RSI (the 64 KiB cap is the codec tests' job)
    ]
    result = _run_with_injector(tmp_path, "malformed", "127.0.0.1", junk)
    assert result.controller["state"] == "stopped", result.controller["cause"]
    assert_krc_content(result)
    slave = result.controller["links"]["slave"]
    # Each junk datagram the service read is accounted for: parsed and rejected when it came
    # alone (invalid), else left unparsed behind the valid packet answered in the same wake-up
    # (skipped_no_ipoc: none of these datagrams has a whole IPOC element). Which of the two
    # depends on whether the service was idle when it landed: in lockstep with an emulator that
    # keeps the service busy every cycle, all 160 can come queued. The kernel may drop what
    # overflows the receive buffer, so at most 160, and at least one must have been read.
    seen = slave["invalid"] + slave["skipped_no_ipoc"] + slave["skipped_stale"]
    assert 1 <= seen <= 4 * 40, slave
    assert result.controller["state"] == "stopped"


#: SCHED_FIFO for the realtime run, where permitted (without, both run time-shared, as before):
#: the KRCs are machines of their own, above the service, and the service runs as deployed.
#: Time-shared on a loaded 2-core machine both waited milliseconds for a CPU (the service's
#: reply thread 2-7 ms per cycle on the run queue) and the KRCs counted up to 99 of their
#: Timeout of 100 late replies in one run, the poll window on or off; with both SCHED_FIFO, none
#: in 20 runs beside a busy loop (docs/design.md section 6).
SERVICE_FIFO, KRC_FIFO = 70, 72


def test_sigterm_ramps_down_and_sends_stop(tmp_path: Path):
    # The poll window configured as in the bundled cells: it runs where SCHED_FIFO is granted.
    realtime = {"sched_fifo_priority": SERVICE_FIFO, "poll_lead_ms": 0.3}
    cell = write_cell(tmp_path, rest_s=0.5, realtime=realtime)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    controller = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rsi_controller.cli",
            "run",
            str(cell.source),
            "--log-format",
            "json",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    early: list[str] = []
    try:
        # Listening before the KRCs start, as on the cell; a signal before the service has
        # bound its sockets and installed its handlers is not what this test is about.
        assert controller.stderr is not None
        for line in iter(controller.stderr.readline, ""):
            early.append(line)
            if '"event": "listening"' in line:
                break
        summary = tmp_path / "emu.json"
        emulator = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rsi_emulator",
                str(cell.source),
                "--realtime",
                # An upper bound: the KRCs end RSI at Stop=1, and a stop lets the slave damp the
                # platform for a few seconds after the master is at rest.
                "--duration",
                "20",
                "--summary",
                str(summary),
                "--rt-priority",
                str(KRC_FIFO),
            ],
            cwd=REPO,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(2.5)  # mid-stroke
        controller.send_signal(signal.SIGTERM)
        _, rest = controller.communicate(timeout=20)
        log = "".join(early) + rest
        emulator.communicate(timeout=20)
    finally:
        for proc in (controller,):
            if proc.poll() is None:
                proc.kill()
    assert controller.returncode == 0, log[-2000:]
    emu = json.loads(summary.read_text())
    for role in ("master", "slave"):
        assert emu["links"][role]["state"] == "stopped", emu["links"][role]
        assert not emu["links"][role]["broke_off"]
    lines = [json.loads(x) for x in log.splitlines() if x.startswith("{")]
    names = [e["event"] for e in lines]
    assert "stop_requested" in names and names.count("stop_sent") == 2
    assert lines[-1]["event"] == "stopped" and lines[-1]["state"] == "stopped"


def test_session_ends_when_the_service_outlives_the_emulator_by_seconds(tmp_path: Path):
    # A long-run cell tolerates many seconds of link silence, so after the emulator has gone
    # the service still sees both links up and waits; the session's second stop request must
    # end it and return its summary (not cancel it and lose the run).
    # The grace before the second request is short here: waiting it out is not the point.
    cell = write_cell(tmp_path, safety={"link_silent_cycles": 1500})
    spec = RunSpec(
        name="silent-tail",
        cell=cell,
        out_dir=tmp_path / "out",
        duration_s=1.0,
        seed=3,
        scenario=write_scenario(tmp_path, NOISE),
        stop_grace_s=1.0,
    )
    result = run_session(spec)
    assert result.controller["state"] in ("stopping", "stopped")
    # A lockstep session is time-shared with its emulator: no poll window spins there.
    assert "poll_window" not in result.controller
    assert result.recording.is_file() and result.truth.is_file()
    assert int(result.emulator["cycles"]) > 0
