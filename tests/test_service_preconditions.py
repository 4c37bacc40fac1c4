"""Nothing moves before the session runs, and a start pose the session must not move from is
refused with the numbers: ServiceCore fed hand-written KRC packets (no sockets)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_service_core import CYCLE_MS, Cell, parse_reply

from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.service.core import ServiceCore
from rsi_controller.service.safety import State


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(default_cell_path())


@pytest.fixture(scope="module")
def soon_moving(cell: CellConfig) -> CellConfig:
    """The cell with 1.5 s of rest before the task instead of 30 s."""
    return dataclasses.replace(cell, task=dataclasses.replace(cell.task, rest_s=1.5))


def rob(ipoc: int, aipos_deg, aspos_deg=None, delay: int = 0) -> bytes:
    def axes(q) -> str:
        return " ".join(f'A{i + 1}="{a:.4f}"' for i, a in enumerate(q))

    cart = 'X="0" Y="0" Z="0" A="0" B="0" C="0"'
    aspos = aipos_deg if aspos_deg is None else aspos_deg
    return (
        f'<Rob Type="KUKA"><RIst {cart}/><RSol {cart}/><AIPos {axes(aipos_deg)}/>'
        f'<ASPos {axes(aspos)}/><Delay D="{delay}"/><IPOC>{ipoc}</IPOC></Rob>'
    ).encode()


def slave_start(cell: CellConfig, **change_deg: float) -> np.ndarray:
    q = np.degrees(cell.slave.start_pose)
    for axis, value in change_deg.items():
        q[int(axis[1]) - 1] = value
    return q


def test_slave_past_its_soft_limit_is_refused_and_never_moved(cell: CellConfig):
    # A1 at 182 deg: past the 180 deg soft limit (185 deg switch less the 5 deg margin) and
    # still inside the KRC's own limit, so the KRC would execute whatever it is sent.
    assert math.degrees(cell.limits.slave.upper[0]) == pytest.approx(180.0, abs=0.01)
    core = ServiceCore(cell)
    sim = Cell(core, cell, slave_deg=slave_start(cell, A1=182.0))
    # The slave's KRC alone first (the master's RSI not yet on), then both.
    for _ in range(20):
        sim.t += CYCLE_MS / 1000
        sim.ipoc["slave"] += CYCLE_MS
        reply = core.on_krc_datagram("slave", rob(sim.ipoc["slave"], sim.q["slave"]), sim.t)
        assert reply is not None
        sim.replies["slave"].append(parse_reply(reply))
    for _ in range(50):
        sim.cycle()
    for name in ("master", "slave"):
        assert all(not np.any(ak) for _, ak, _ in sim.replies[name]), f"{name} was moved"
    np.testing.assert_allclose(sim.q["slave"], slave_start(cell, A1=182.0))
    assert core.safety.state == State.FAULT
    cause = core.safety.first_cause
    assert "A1" in cause and "182.000" in cause and "180.002" in cause, cause
    assert sim.replies["slave"][-1][2] == 1 and sim.replies["master"][-1][2] == 1, "Stop=1 sent"


@pytest.mark.parametrize(
    ("change", "shown"),
    [({"A4": 2.0}, "A4 = 2.000"), ({"A5": 57.54 + 1.5}, "A2 + A3 + A5 = 91.500")],
)
def test_slave_joint6_not_vertical_is_refused_with_the_numbers(
    cell: CellConfig, change: dict[str, float], shown: str
):
    assert cell.controller.variant == "decoupled"
    core = ServiceCore(cell)
    sim = Cell(core, cell, slave_deg=slave_start(cell, **change))
    for _ in range(30):
        sim.cycle()
    assert core.safety.state == State.FAULT
    assert "joint 6 vertical" in core.safety.first_cause and shown in core.safety.first_cause
    assert all(not np.any(ak) for name in sim.replies for _, ak, _ in sim.replies[name])


def test_joint6_within_the_tolerance_runs(cell: CellConfig):
    core = ServiceCore(cell)
    sim = Cell(core, cell, slave_deg=slave_start(cell, A4=0.3, A5=57.54 - 0.3))
    for _ in range(10):
        sim.cycle()
    assert core.safety.active


def test_waiting_for_the_second_link_sends_exact_zeros(cell: CellConfig):
    core = ServiceCore(cell)
    q = np.degrees(cell.master.start_pose)
    for k in range(100):
        reply = core.on_krc_datagram("master", rob(1000 + 12 * k, q), 0.012 * k)
        assert reply is not None
        _, ak, stop = parse_reply(reply)
        assert not np.any(ak) and stop == 0
    assert core.safety.state == State.WAITING
    np.testing.assert_array_equal(core.channels["master"].guard.qd_cmd, np.zeros(6))


@pytest.mark.parametrize("where", ["waiting", "running", "stopping", "fault"])
def test_a_stop_request_ends_in_stop_from_every_state(soon_moving: CellConfig, where: str):
    cell = soon_moving  # the stop comes mid-stroke: the rest before it has no part in it
    core = ServiceCore(cell)
    sim = Cell(core, cell)
    if where == "waiting":
        sim.cycle()
        core2 = ServiceCore(cell)  # only one link seen: still waiting
        core2.on_krc_datagram("master", rob(500, sim.q["master"]), 0.0)
        assert core2.safety.state == State.WAITING
        core2.request_stop("SIGTERM")
        assert core2.safety.state == State.STOPPED
        _, _, stop = parse_reply(core2.on_krc_datagram("master", rob(512, sim.q["master"]), 0.012))
        assert stop == 1
        return
    while sim.t < cell.task.rest_s + 3.0:  # mid-task: both arms moving
        sim.cycle()
    assert core.safety.active
    if where == "stopping":
        core.request_stop("first request")
        sim.cycle()
    elif where == "fault":
        core._fault("internal_error", "injected")
        sim.cycle()
    core.request_stop("SIGTERM")
    n = 0
    while not (sim.replies["master"][-1][2] and sim.replies["slave"][-1][2]):
        sim.cycle()
        n += 1
        assert n < 2000, f"no Stop=1 after {n} cycles in {core.safety.state}"
    assert core.safety.terminal


def test_a_stop_ends_even_when_the_slave_can_never_be_exactly_at_rest(cell: CellConfig, tmp_path):
    # A KRL-driven master that keeps moving (RSI only observes it): the slave compensates it
    # during the stop and so never reaches exactly zero velocity; the stop is bounded.
    import dataclasses

    krc_cell = dataclasses.replace(cell, task=dataclasses.replace(cell.task, source="krc"))
    core = ServiceCore(krc_cell)
    sim = Cell(core, krc_cell, applies=("slave",))
    drift = np.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0])  # deg per cycle, forever
    for _ in range(200):
        sim.q["master"] = sim.q["master"] + drift
        sim.cycle()
    assert core.safety.active
    core.request_stop("SIGTERM")
    n = 0
    while not sim.replies["slave"][-1][2]:
        sim.q["master"] = sim.q["master"] + drift
        sim.cycle()
        n += 1
        assert n < 2000, "the stop never ended"
    assert core.safety.state == State.STOPPED
    assert sim.replies["master"][-1][2] == 1


def test_absolute_mode_started_after_rsi_on_holds_the_offset_the_krc_has(cell: CellConfig):
    # The KRC has been running RSI in absolute mode (HOLDON=1) and holds a correction from an
    # earlier service: AIPos = ASPos + offset. Answering zero would jump the arm by -offset.
    import dataclasses

    links = {
        name: dataclasses.replace(
            getattr(cell, name),
            correction_mode="absolute",
            receive=tuple(
                dataclasses.replace(f, holdon=1) if f.tag.startswith("AK.") else f
                for f in getattr(cell, name).receive
            ),
        )
        for name in ("master", "slave")
    }
    abs_cell = dataclasses.replace(cell, **links)
    core = ServiceCore(abs_cell)
    offset = np.array([0.4, -0.2, 0.3, 0.0, 0.1, -0.5])  # deg, held by the slave's KRC
    programmed = np.degrees(cell.slave.start_pose) - offset
    aipos = programmed + offset
    master = np.degrees(cell.master.start_pose)
    for k in range(5):
        core.on_krc_datagram("master", rob(1000 + 12 * k, master), 0.012 * k)
        reply = core.on_krc_datagram("slave", rob(7000 + 12 * k, aipos, programmed), 0.012 * k)
        assert reply is not None
        _, ak, _ = parse_reply(reply)
        np.testing.assert_allclose(ak, offset, atol=2e-4)
    core.request_stop("SIGTERM")
    for k in range(5, 400):
        reply = core.on_krc_datagram("slave", rob(7000 + 12 * k, aipos, programmed), 0.012 * k)
        assert reply is not None
        _, ak, stop = parse_reply(reply)
        if stop:
            break
    np.testing.assert_allclose(ak, offset, atol=0.05)  # held, give or take the stop's ramp
