"""Commanded and measured axes stay together (lockstep emulator over loopback UDP).

In relative mode a reply the KRC does not apply (lost, late) leaves its increment out of the
arm's setpoint; the service learns it from the KRC's Delay counter and takes it back, so no
offset lasts. A KRC that silently applies nothing is caught by the servo model's prediction of
AIPos within a fraction of a second.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from e2e_helpers import write_cell, write_scenario

from rsi_controller.analysis.metrics import open_truth, recording_time
from rsi_controller.config import CellConfig
from rsi_controller.protocol.krc_files import write_cell_files
from rsi_controller.service.recorder import LINKS, read_recording
from rsi_controller.service.session import RunResult, RunSpec, run_session

NOISE = "camera: {noise_mm: 0.3, noise_mrad: 0.2}\n"


def _run(
    tmp: Path,
    name: str,
    duration_s: float,
    scenario: str,
    cell: CellConfig | None = None,
    **cell_kw: object,
) -> RunResult:
    cell = cell or write_cell(tmp, **cell_kw)  # type: ignore[arg-type]
    spec = RunSpec(
        name=name,
        cell=cell,
        out_dir=tmp / "out",
        duration_s=duration_s,
        seed=5,
        scenario=write_scenario(tmp, scenario),
    )
    return run_session(spec)


def _rows(result: RunResult, link: str) -> np.ndarray:
    _, r = read_recording(result.recording)
    return r[r["link"] == LINKS.index(link)]


def _events(result: RunResult) -> list[dict[str, object]]:
    return [json.loads(x) for x in result.log.read_text().splitlines() if x.strip()]


def test_lost_cycles_leave_no_lasting_offset(tmp_path: Path):
    # 10 % of the datagrams lost each way on both links for 12 s while both arms move (a 12 s
    # stroke), then 3.5 s of rest. Every reply lost on its way to a KRC is an increment that KRC
    # never applied: over this stroke they add up to 0.16-0.35 deg per arm (seeds 5 and 6),
    # the offset left if nothing took them back, against the 0.1 deg bound (a 30 s stroke's
    # smaller increments added up to 0.08-0.28 deg, a weaker check for twice the run).
    # Feedforward only, so the slave rests with the master at the end and commanded minus
    # measured is the offset alone, not the servo lag of a moving arm.
    # The emulated KRCs count late replies against Timeout consecutively here: counted in
    # total (the emulator's default, the worse reading) 250 lost replies end RSI at 100, which
    # is what the Timeout is for; this test is about the offset the lost cycles leave.
    scenario = NOISE + (
        "krc: {timeout_counting: consecutive}\n"
        "faults:\n"
        "  - {kind: loss, link: both, direction: both, start_s: 1.0, end_s: 13.0,"
        " probability: 0.1}\n"
    )
    # A 16 s lockstep run on a shared machine: allow a long wall-clock stall before a link
    # counts as silent (this test is about lost cycles, not lost links).
    result = _run(
        tmp_path,
        "loss",
        16.5,
        scenario,
        stroke_half_s=6.0,
        rest_s=1.0,
        controller={"mode": "ff"},
        safety={"link_silent_cycles": 400},
    )
    assert result.controller["cause"].startswith("stop_requested"), result.controller["cause"]
    for role in ("master", "slave"):
        krc = result.emulator["links"][role]
        assert not krc["broke_off"], krc
        assert krc["late"] > 100, "replies were lost on the way to the KRC"
    with open_truth(result.truth) as truth:
        setpoints = {r: (truth[f"{r}_ipoc"], truth[f"{r}_setpoint"]) for r in ("master", "slave")}
    for role in ("master", "slave"):
        rows = _rows(result, role)
        t = recording_time(rows["ipoc"])
        after = (t > 14.5) & (rows["state"] == "running")
        assert after.sum() > 100
        offset = np.degrees(np.abs(rows["q_cmd"][after] - rows["q_actual"][after])).max()
        assert offset < 0.1, f"{role}: commanded - measured {offset:.4f} deg after the loss"
        # And the service's commanded position is the KRC's own setpoint (its truth).
        ipoc, setpoint = setpoints[role]
        k = np.searchsorted(ipoc, rows["ipoc"][after])
        drift = np.degrees(np.abs(rows["q_cmd"][after] - setpoint[k])).max()
        assert drift < 0.01, f"{role}: commanded - KRC setpoint {drift:.4f} deg"
    taken_back = [e for e in _events(result) if e["event"] == "correction_not_applied"]
    assert taken_back, "the service noticed the unapplied increments"


def _krc_ignoring_corrections(cell: CellConfig, role: str) -> None:
    """The cell's KRC files, deployed with an AXISCORR that caps the total correction at zero:
    that KRC applies nothing and says nothing."""
    write_cell_files(cell, cell.source.parent, emulator=True)
    for path in (cell.source.parent / role).glob("*.rsi.xml"):
        text = re.sub(
            r'(Name="(?:Lower|Upper)LimA\d"[^>]*ParamValue=")[-0-9.]+"',
            r'\g<1>0.0"',
            path.read_text(),
        )
        path.write_text(text)


def test_a_krc_ignoring_corrections_faults_within_a_fraction_of_a_second(tmp_path: Path):
    cell = write_cell(tmp_path, rest_s=1.0)
    _krc_ignoring_corrections(cell, "slave")
    result = _run(tmp_path, "ignored", 6.0, NOISE, cell=cell)
    assert result.emulator["links"]["slave"]["replies"] > 10
    cause = result.controller["cause"]
    assert cause.startswith("limit_violation") and "servo model" in cause, cause
    rows = _rows(result, "slave")
    t = recording_time(rows["ipoc"])
    start = rows["q_cmd"][0]
    moved = np.degrees(np.abs(rows["q_cmd"] - start)).max(axis=1)
    # From the first cycle the slave was commanded visibly (0.05 deg) away from where it stands.
    t_moved = t[np.flatnonzero(moved > 0.05)[0]]
    t_fault = t[np.flatnonzero(rows["state"] == "fault")[0]]
    assert t_fault - t_moved < 0.5, (t_moved, t_fault)
    # Caught with the command a fraction of a degree away; the stop then only ramps it to rest
    # (no compensation on a KRC that does not follow), so it stops growing.
    gap = np.degrees(np.abs(rows["q_cmd"] - rows["q_actual"])).max(axis=1)
    assert gap[np.flatnonzero(rows["state"] == "fault")[0]] < 0.6
    assert gap.max() < 2.0 and not np.any(rows["qd_cmd"][-1])
