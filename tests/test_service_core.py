"""ServiceCore without sockets: hand-written KRC packets in, replies out.

Covers the paths a healthy emulator run never takes: an internal error on the reply path, a
master that is not at the task's start pose, an IPOC-only first packet, a KRC restart.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re

import numpy as np
import pytest

from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveCommand, SlaveInputs
from rsi_controller.service.core import ServiceCore
from rsi_controller.service.safety import State

CYCLE_MS = 12


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(default_cell_path())


@pytest.fixture(scope="module")
def soon_moving(cell: CellConfig) -> CellConfig:
    """The cell with 1.5 s of rest before the task instead of 30 s: for what happens once the
    master moves, which the rest before it has no part in."""
    return dataclasses.replace(cell, task=dataclasses.replace(cell.task, rest_s=1.5))


def packet(ipoc: int, axes_deg: tuple[float, ...] | None) -> bytes:
    if axes_deg is None:
        return f'<Rob Type="KUKA"><IPOC>{ipoc}</IPOC></Rob>'.encode()
    axes = " ".join(f'A{i + 1}="{a:.4f}"' for i, a in enumerate(axes_deg))
    cart = 'X="0" Y="0" Z="0" A="0" B="0" C="0"'
    return (
        f'<Rob Type="KUKA"><RIst {cart}/><RSol {cart}/><AIPos {axes}/><ASPos {axes}/>'
        f'<Delay D="0"/><IPOC>{ipoc}</IPOC></Rob>'
    ).encode()


def parse_reply(reply: bytes) -> tuple[int, np.ndarray, int]:
    text = reply.decode()
    ak = re.search(r"<AK ([^/]*)/>", text)
    assert ak is not None, text
    values = dict(re.findall(r'(A\d)="([-0-9.]+)"', ak.group(1)))
    stop = re.search(r"<Stop>(\d)</Stop>", text)
    ipoc = re.search(r"<IPOC>(\d+)</IPOC>", text)
    assert stop is not None and ipoc is not None
    return (
        int(ipoc.group(1)),
        np.array([float(values[f"A{i}"]) for i in range(1, 7)]),
        int(stop.group(1)),
    )


class Cell:
    """Drives both links of a ServiceCore cycle by cycle, like two KRCs would."""

    def __init__(
        self,
        core: ServiceCore,
        cell: CellConfig,
        master_deg=None,
        slave_deg=None,
        applies: tuple[str, ...] = ("master", "slave"),
        ahead: bool = True,
    ) -> None:
        self.core = core
        self.ahead = ahead  # as the runtime: each link's next command computed ahead
        self.applies = applies  # the links whose KRC applies the corrections it receives
        self.q = {
            "master": np.degrees(cell.master.start_pose) if master_deg is None else master_deg,
            "slave": np.degrees(cell.slave.start_pose) if slave_deg is None else slave_deg,
        }
        self.ipoc = {"master": 10_000_000, "slave": 20_000_000}
        self.t = 0.0
        self.replies: dict[str, list[tuple[int, np.ndarray, int]]] = {"master": [], "slave": []}

    def cycle(self) -> None:
        self.t += CYCLE_MS / 1000
        for name in ("master", "slave"):
            self.ipoc[name] += CYCLE_MS
            reply = self.core.on_krc_datagram(
                name, packet(self.ipoc[name], tuple(self.q[name])), self.t
            )
            assert reply is not None
            ipoc, ak, stop = parse_reply(reply)
            assert ipoc == self.ipoc[name], "the IPOC is echoed unchanged"
            if name in self.applies:
                self.q[name] = self.q[name] + ak  # relative mode: the KRC adds the increment
            self.replies[name].append((ipoc, ak, stop))
            self.core.on_reply_sent(name, 1e-4)
        if self.ahead:
            for name in ("master", "slave"):
                self.core.after_reply(name)


class FailingCompensator(Compensator):
    """The real compensator, made to raise on a chosen cycle (fault injection)."""

    def __init__(self, cell: CellConfig, fail_at: int) -> None:
        super().__init__(cell)
        self.calls = 0
        self.fail_at = fail_at

    def step(self, inputs: SlaveInputs, dt: float) -> SlaveCommand:
        self.calls += 1
        if self.calls >= self.fail_at:
            raise RuntimeError("injected failure")
        return super().step(inputs, dt)


def test_internal_error_ramps_both_arms_down_then_sends_stop(soon_moving: CellConfig):
    cell = soon_moving
    core = ServiceCore(cell, compensator=FailingCompensator(cell, fail_at=int(3.5 / 0.012)))
    sim = Cell(core, cell)
    # Rest (1.5 s) plus 2 s of motion, then the compensator fails.
    while core.safety.state != State.FAULT:
        sim.cycle()
        assert sim.t < 11.5
    assert "injected failure" in core.safety.first_cause
    speeds = []
    for _ in range(cell.safety.ramp_down_cycles + 5):
        sim.cycle()
        speeds.append(max(np.abs(sim.replies[n][-1][1]).max() for n in ("master", "slave")))
    assert speeds[0] > 0, "the arms were still moving when the ramp began"
    assert speeds[cell.safety.ramp_down_cycles + 1] == 0.0, "at rest within the bounded ramp"
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(speeds)), "monotone ramp"
    for name in ("master", "slave"):
        stops = [s for _, _, s in sim.replies[name]]
        assert stops[-1] == 1, f"Stop=1 sent to the {name}"
    for _ in range(20):
        sim.cycle()
    assert core.safety.state == State.FAULT, "a fault never re-arms"
    assert all(
        not np.any(ak) for name in ("master", "slave") for _, ak, _ in sim.replies[name][-20:]
    )


def test_master_away_from_the_task_start_is_not_streamed(cell: CellConfig):
    core = ServiceCore(cell)
    start = np.degrees(cell.master.start_pose)
    sim = Cell(core, cell, master_deg=start + np.array([0, 0, 5.0, 0, 0, 0]))
    for _ in range(10):
        sim.cycle()
    assert core.safety.state == State.FAULT
    assert "start pose" in core.safety.first_cause
    assert all(not np.any(ak) for _, ak, _ in sim.replies["master"])


def test_corrections_not_applied_by_the_krc_fault_on_following_error(soon_moving: CellConfig):
    cell = soon_moving
    core = ServiceCore(cell)
    sim = Cell(core, cell, applies=("slave",))  # the master KRC ignores its corrections
    while core.safety.state != State.FAULT:
        sim.cycle()
        assert sim.t < cell.task.rest_s + 30.0, "the following error was never noticed"
    assert "commanded" in core.safety.first_cause
    assert sim.t > cell.task.rest_s, "no fault while the master rests"


def test_ipoc_only_first_packet_gets_a_zero_reply(cell: CellConfig):
    core = ServiceCore(cell)
    reply = core.on_krc_datagram("master", packet(5000, None), 0.0)
    assert reply is not None
    ipoc, ak, stop = parse_reply(reply)
    assert ipoc == 5000 and not np.any(ak) and stop == 0
    assert core.safety.state == State.WAITING


def test_krc_restart_while_running_faults(cell: CellConfig):
    core = ServiceCore(cell)
    sim = Cell(core, cell)
    for _ in range(5):
        sim.cycle()
    assert core.safety.state == State.RUNNING
    # RSI restarted on the slave KRC: its IPOC jumped back. The first such packet could be a
    # stray datagram and is dropped; the next one follows on from it, which makes it a restart.
    q = tuple(sim.q["slave"])
    assert core.on_krc_datagram("slave", packet(1000, q), sim.t) is None
    assert core.safety.state == State.RUNNING
    sim.ipoc["slave"] = 1000
    sim.cycle()
    assert core.safety.state == State.FAULT
    assert "restarted" in core.safety.first_cause


def test_krc_restart_before_the_session_takes_the_new_start_pose(cell: CellConfig):
    core = ServiceCore(cell)
    start = np.degrees(cell.slave.start_pose)
    core.on_krc_datagram("slave", packet(5000, tuple(start)), 0.0)
    moved = start + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 20.0])  # jogged between two RSI_ON
    assert core.on_krc_datagram("slave", packet(100, tuple(moved)), 0.1) is None
    core.on_krc_datagram("slave", packet(112, tuple(moved)), 0.112)  # the restart is confirmed
    assert core.safety.state == State.WAITING
    np.testing.assert_allclose(np.degrees(core.channels["slave"].guard.q_start), moved, atol=1e-3)


def test_duplicated_and_reordered_datagrams_are_not_answered_and_do_not_fault(cell: CellConfig):
    core = ServiceCore(cell)
    sim = Cell(core, cell)
    for _ in range(5):
        sim.cycle()
    q = tuple(sim.q["slave"])
    ipoc = sim.ipoc["slave"]
    assert core.on_krc_datagram("slave", packet(ipoc, q), sim.t) is None  # the same packet again
    assert core.on_krc_datagram("slave", packet(ipoc - 12, q), sim.t) is None  # an older one
    sim.cycle()
    monitor = core.channels["slave"].monitor
    assert (monitor.duplicates, monitor.reordered, monitor.restarts) == (1, 1, 0)
    assert core.safety.state == State.RUNNING


def test_garbage_is_counted_and_unanswered(cell: CellConfig):
    core = ServiceCore(cell)
    assert core.on_krc_datagram("slave", b"\x00\x01 not xml", 0.0) is None
    assert core.channels["slave"].monitor.invalid == 1
    assert (
        core.on_krc_datagram("slave", packet(77, (0.0, -90.0, 90.0, 0.0, math.nan, 0.0)), 0.0)
        is None
    )
    assert core.channels["slave"].monitor.invalid == 2
