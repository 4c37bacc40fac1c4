"""Commands computed ahead are exactly the full path's, and used when nothing changed meanwhile."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from state_walk import object_differences
from test_service_core import packet, parse_reply

from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, CompensatorState
from rsi_controller.service.ahead import replan
from rsi_controller.service.core import ServiceCore

DT = 0.012


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    base = load_cell(default_cell_path())
    return dataclasses.replace(base, task=dataclasses.replace(base.task, rest_s=0.5))


def camera_frame(n: int, t: float) -> bytes:
    x = 2.0 * math.sin(1.8 * t)  # mm: a sway, so the feedback has work to do
    y = 1.5 * math.cos(2.3 * t)
    return (
        f"fr {n}\r\nts {t:.6f}\r\n6d 1 [1 1.000][{x:.3f} {y:.3f} 0.000]"
        "[1.000000 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000 0.000000 1.000000]\r\n"
    ).encode()


@dataclasses.dataclass(frozen=True)
class Faults:
    """What goes wrong in a drive, by cycle (the same in the full and the compute-ahead run)."""

    lost: frozenset[int] = frozenset()  # the slave's packet never arrives (Delay counts it)
    late: frozenset[int] = frozenset()  # the slave KRC finds the reply late: not applied, Delay+1
    ignoring_from: int | None = None  # the slave KRC stops applying its corrections
    master_silent_from: int | None = None  # the master's packets stop (link loss)
    stop_at: int | None = None  # a stop request (SIGTERM) mid-stroke


def rob(ipoc: int, axes_deg: np.ndarray, delay: int) -> bytes:
    return packet(ipoc, tuple(axes_deg)).replace(
        b'<Delay D="0"/>', f'<Delay D="{delay}"/>'.encode()
    )


def drive(
    core: ServiceCore,
    cell: CellConfig,
    cycles: int,
    ahead: bool,
    order: str,
    faults: Faults = Faults(),
    used_at: dict[int, tuple[int, str]] | None = None,
) -> list[bytes]:
    """Both KRCs and the tracker, cycle by cycle; ``ahead``: as the runtime, compute ahead.

    ``used_at``: filled with the slave's count of commands used from ahead and the state after
    each cycle."""
    q = {"master": np.degrees(cell.master.start_pose), "slave": np.degrees(cell.slave.start_pose)}
    ipoc = {"master": 10_000_000, "slave": 20_000_000}
    delay = {"master": 0, "slave": 0}
    out: list[bytes] = []
    frame = 0
    for k in range(cycles):
        t = k * DT
        if k == faults.stop_at:
            core.request_stop("SIGTERM")
        names = ["master", "slave"]
        if order == "slave_first" or (order == "mixed" and k % 3 == 0):
            names.reverse()
        if faults.master_silent_from is not None and k >= faults.master_silent_from:
            names.remove("master")
        # A camera frame every ~80 ms: before the packets on some cycles, between them on others.
        frame_due = k % 7 == 0
        answered = []
        for i, name in enumerate(names):
            if frame_due and i == k % 2:
                frame += 1
                core.on_camera_datagram(camera_frame(frame, t), t)
                if ahead:
                    core.after_camera()  # as the runtime, for a frame with no packet waiting
            ipoc[name] += 12
            if name == "slave" and k in faults.lost:
                delay[name] += 1  # no packet, no reply: the KRC counts the cycle
                continue
            reply = core.on_krc_datagram(name, rob(ipoc[name], q[name], delay[name]), t)
            assert reply is not None
            out.append(reply)
            answered.append(name)
            core.on_reply_sent(name, 1e-4)
            if name == "slave" and k in faults.late:
                delay[name] += 1  # too late for its cycle: the KRC applies nothing
            elif name == "master" or faults.ignoring_from is None or k < faults.ignoring_from:
                q[name] = q[name] + parse_reply(reply)[1]  # relative mode: the KRC follows
        core.tick(t)
        if ahead:
            for name in answered:
                core.after_reply(name)
        if used_at is not None:
            used_at[k] = (core.channels["slave"].ahead_counts.used, core.safety.state.value)
    return out


@pytest.mark.parametrize("order", ["master_first", "slave_first", "mixed"])
def test_replies_with_compute_ahead_equal_the_full_path_byte_for_byte(cell, order):
    cycles = 700  # 8.4 s: rest, then the car-dusting strokes with the feedback on
    full = drive(ServiceCore(cell), cell, cycles, ahead=False, order=order)
    core = ServiceCore(cell)
    ahead = drive(core, cell, cycles, ahead=True, order=order)
    assert core.safety.state.value == "running"
    assert ahead == full
    master, slave = core.channels["master"], core.channels["slave"]
    # The commands computed ahead were used, not thrown away (else this compares full to full).
    assert master.ahead_counts.used > 0.9 * cycles
    # A flip of the links' order makes the slave's guess of the master's state wrong.
    assert slave.ahead_counts.used > (0.3 if order == "mixed" else 0.6) * cycles
    assert slave.ahead_counts.missed > 0  # the camera frames between the packets invalidate some


def test_a_packet_off_the_expected_ipoc_takes_the_full_path(cell):
    core = ServiceCore(cell)
    drive(core, cell, 200, ahead=True, order="master_first")
    slave = core.channels["slave"]
    used, missed = slave.ahead_counts.used, slave.ahead_counts.missed
    assert slave.ahead is not None
    # One packet lost on the way: the next IPOC is two steps on.
    ipoc = slave.monitor.last_ipoc + 24
    reply = core.on_krc_datagram("slave", packet(ipoc, tuple(np.degrees(slave.guard.q_cmd))), 3.0)
    assert reply is not None
    assert (slave.ahead_counts.used, slave.ahead_counts.missed) == (used, missed + 1)


def test_no_command_is_computed_ahead_while_the_service_is_behind(cell):
    core = ServiceCore(cell)
    drive(core, cell, 100, ahead=True, order="master_first")
    slave = core.channels["slave"]
    assert slave.ahead is not None
    ipoc = slave.monitor.last_ipoc + 12
    core.on_krc_datagram("slave", packet(ipoc, tuple(np.degrees(slave.guard.q_cmd))), 1.3)
    core.on_reply_sent("slave", 0.5 * cell.slave.cycle_s + 1e-3)  # a late reply: behind
    core.after_reply("slave")
    assert slave.ahead is None


MOTION = 3.0  # s: the strokes are under way (the task rests 0.5 s)


@pytest.mark.parametrize(
    ("case", "faults"),
    [
        (
            "lost_and_late",
            Faults(
                lost=frozenset(range(300, 420, 17)),
                late=frozenset(range(305, 430, 11)),
            ),
        ),
        ("krc_not_following", Faults(ignoring_from=int(MOTION / DT))),
        ("master_link_loss", Faults(master_silent_from=int(MOTION / DT))),
        ("stop_mid_stroke", Faults(stop_at=int(MOTION / DT))),
    ],
)
def test_every_safety_check_holds_with_compute_ahead_byte_for_byte(cell, case, faults):
    cycles = int(MOTION / DT) + 250
    full_core = ServiceCore(cell)
    full = drive(full_core, cell, cycles, ahead=False, order="master_first", faults=faults)
    core, used_at = ServiceCore(cell), {}
    ahead = drive(core, cell, cycles, True, "master_first", faults, used_at)
    assert ahead == full
    assert core.safety.state == full_core.safety.state
    assert core.safety.first_cause == full_core.safety.first_cause
    slave = core.channels["slave"]
    assert used_at[int(MOTION / DT) - 1][0] > 150, "compute ahead was on before the fault"
    if case == "lost_and_late":
        assert core.safety.state.value == "running"
        sync, full_sync = slave.sync, full_core.channels["slave"].sync
        assert sync is not None and full_sync is not None
        assert sync.unapplied_cycles == full_sync.unapplied_cycles >= len(faults.late) - 1
        # Every packet after a lost or late cycle (Delay rose) took the full path.
        assert slave.ahead_counts.missed >= len(faults.lost) + len(faults.late) - 2
        return
    # From the cycle the service saw it (the state left running) on, only the full path ran.
    event = min(k for k, (_, state) in used_at.items() if state != "running")
    if case == "krc_not_following":
        assert core.safety.state.value == "fault"
        assert "servo model" in str(core.safety.first_cause)
    elif case == "master_link_loss":
        assert core.safety.state.value in ("stopping", "stopped")
        assert "master silent" in str(core.safety.first_cause)
        # From the third slave packet without a master packet on, the master watch brakes the
        # master's motion (before the link is declared down): nothing is computed ahead.
        event = int(MOTION / DT) + 2
    else:
        assert core.safety.state.value in ("stopping", "stopped")
        assert event == int(MOTION / DT)
    assert used_at[cycles - 1][0] == used_at[event - 1][0], "no command from ahead after it"


@pytest.fixture(scope="module")
def short_task(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The car-dusting task's first strokes (7.5 s), so a preview plans in a moment."""
    base = load_cell(default_cell_path())
    doc = yaml.safe_load(base.task.file.read_text())
    doc["keyframes"] = doc["keyframes"][:4]
    path = tmp_path_factory.mktemp("task") / "strokes.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def featured(short_task: Path, features: str) -> CellConfig:
    """The default cell with the optional controller features of ``features`` on."""
    base = load_cell(default_cell_path())
    ctl = dataclasses.replace(
        base.controller,
        observer=True,
        homing_time_constant_s=20.0,
        feedback_frame_integration=True,
    )
    cell = dataclasses.replace(
        base,
        controller=ctl,
        task=dataclasses.replace(base.task, file=short_task, rest_s=1.5),  # homing engages
    )
    if features == "preview":
        cell = dataclasses.replace(
            cell,
            controller=dataclasses.replace(ctl, combine="qp"),
            preview=dataclasses.replace(base.preview, enabled=True),
        )
    return cell


FEATURE_FAULTS = {
    "plain": Faults(),
    "lost_and_late": Faults(
        lost=frozenset(range(300, 420, 17)), late=frozenset(range(305, 430, 11))
    ),
    "master_link_loss": Faults(master_silent_from=int(MOTION / DT)),
    "krc_not_following": Faults(ignoring_from=int(MOTION / DT)),
    "stop_mid_stroke": Faults(stop_at=int(MOTION / DT)),
}

DEFAULT_FEATURE_CASES = {
    ("observer_homing_frames", "plain"),
    ("observer_homing_frames", "lost_and_late"),
    ("preview", "plain"),
}


@pytest.mark.parametrize(
    ("features", "case", "faults"),
    [
        # The default run: plain and lost/late cycles with the observer, homing and per-frame
        # integration, plain with the preview; the rest with -m slow.
        pytest.param(
            features,
            case,
            FEATURE_FAULTS[case],
            marks=() if (features, case) in DEFAULT_FEATURE_CASES else pytest.mark.slow,
        )
        for features, cases in (
            ("observer_homing_frames", FEATURE_FAULTS),
            ("preview", ("plain", "lost_and_late")),
        )
        for case in cases
    ],
)
def test_with_the_optional_features_on_replies_equal_the_full_path(
    short_task, features, case, faults
):
    cell = featured(short_task, features)
    cycles = 900  # 1.5 s rest, 7.5 s of strokes, then at rest again (the homing works)
    full_core = ServiceCore(cell)
    full = drive(full_core, cell, cycles, ahead=False, order="mixed", faults=faults)
    core, used_at = ServiceCore(cell), {}
    ahead = drive(core, cell, cycles, True, "mixed", faults, used_at)
    assert ahead == full
    assert core.safety.state == full_core.safety.state
    assert core.safety.first_cause == full_core.safety.first_cause
    comp = core.compensator
    assert comp.observer is not None and comp.observer.updates > 20
    assert comp.homing is not None and comp.homing.home is not None
    if features == "preview":
        assert comp.preview is not None and comp.preview.used_cycles > 20
    # Compute ahead was on while the run was plain, so the comparison covered it.
    assert used_at[int(MOTION / DT) - 1][0] > 50


@pytest.mark.parametrize("features", ["observer_homing_frames", "preview"])
def test_computing_ahead_changes_nothing_but_the_command_it_keeps(short_task, features):
    """Two cores driven alike; one computes both links' next commands ahead: every attribute
    of its whole object graph is still its twin's, but for the command kept."""
    cell = featured(short_task, features)
    planned, plain = ServiceCore(cell), ServiceCore(cell)
    cycles = int(MOTION / DT)  # into the strokes, the feedback and observer at work
    for core in (planned, plain):
        drive(core, cell, cycles, ahead=False, order="master_first")
    for name in ("master", "slave"):
        replan(planned, name)
        assert planned.channels[name].ahead is not None
    diffs = object_differences(planned, plain, skip=frozenset({"ahead"}))
    assert not diffs, diffs[:5]


class StateFailsOnce(Compensator):
    """The real compensator whose state() raises once (a bug in compute ahead, injected)."""

    def __init__(self, cell: CellConfig) -> None:
        super().__init__(cell)
        self.failed = False

    def state(self) -> CompensatorState:
        if not self.failed:
            self.failed = True
            raise RuntimeError("injected")
        return super().state()


def test_a_failure_computing_ahead_leaves_the_full_path_for_the_rest_of_the_session(cell):
    logged: list[str] = []
    core = ServiceCore(cell, compensator=StateFailsOnce(cell), log=lambda e, **kw: logged.append(e))
    full = drive(ServiceCore(cell), cell, 300, ahead=False, order="master_first")
    assert drive(core, cell, 300, ahead=True, order="master_first") == full
    slave, master = core.channels["slave"], core.channels["master"]
    assert core.safety.state.value == "running"
    assert slave.ahead_counts.failures == 1 and slave.ahead_counts.used == 0
    assert master.ahead_counts.used > 250  # the other link is not concerned
    assert "compute_ahead_failed" in logged
