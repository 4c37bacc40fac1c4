"""#IPO_FAST (4 ms) end to end: the bundled 4 ms cell through the demo and an experiment.

Real service, real emulator, real UDP on loopback, in lockstep; what is checked is that the
whole chain runs at 250 Hz (packet counts), stays on time and still cancels the reaction.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import yaml

from rsi_controller.cli import main
from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.experiments import SHORT, Lab, experiment
from tests.e2e_helpers import REPO, free_udp_ports, stroke_task

IPO_FAST_CELL = default_cell_path().parent / "ipo_fast" / "cell.yaml"


def _fast_cell(tmp: Path, rest_s: float, task: str = "stroke") -> CellConfig:
    """The bundled 4 ms cell on free ports, with a short stroke (or its own task)."""
    data = yaml.safe_load(IPO_FAST_CELL.read_text())
    assert data["links"]["master"]["cycle_ms"] == data["links"]["slave"]["cycle_ms"] == 4
    m, s, c = free_udp_ports(3)
    data["links"]["master"]["listen_port"] = m
    data["links"]["slave"]["listen_port"] = s
    data["camera"]["listen_port"] = c
    data["model"]["arm_file"] = str(REPO / "models" / "kr20_r1820_2_e.yaml")
    if task == "stroke":
        task_file = tmp / "task.yaml"
        task_file.write_text(stroke_task(data["links"]["master"]["start_pose_deg"]))
        data["task"]["file"] = str(task_file)
    else:
        data["task"]["file"] = str((IPO_FAST_CELL.parent / data["task"]["file"]).resolve())
    data["task"]["rest_s"] = rest_s
    # Link silence is judged on the wall clock; a lockstep emulator on a shared machine can
    # pause for a few hundred ms (as in the 12 ms end-to-end tests: ~1 s).
    data["safety"]["link_silent_cycles"] = 240
    path = tmp / "cell.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_cell(path)


def test_demo_runs_at_4_ms(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cell = _fast_cell(tmp_path, rest_s=0.5)
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--cell", str(cell.source), "--duration", "3"])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    metrics = json.loads((out / "metrics.json").read_text())
    for run in metrics["runs"].values():
        for role in ("master", "slave"):
            link = run["links"][role]
            # 3 s at 250 Hz; a 12 ms cycle would give at most ~250 packets.
            assert link["packets"] > 700, link
            assert link["late"] == 0 and link["invalid"] == 0 and not link["broke_off"]
        assert run["slave"]["limit_violations"] == 0
    none, comp = metrics["runs"]["none"]["platform"], metrics["runs"]["ff+fb"]["platform"]
    assert none["rms_xy_mm"] > 0.1, "the stroke must swing the platform without compensation"
    assert comp["rms_xy_mm"] < 0.3 * none["rms_xy_mm"], metrics["reduction"]


def test_an_experiment_runs_at_4_ms(tmp_path: Path) -> None:
    cell = _fast_cell(tmp_path, rest_s=0.5, task="own")
    # 5 s of the car-dusting task (0.5 s rest first): feedforward already takes the sway to
    # 4 % of no control's (0.039 / 0.911 mm RMS, seed 3), the bound being 20 %.
    plan = dataclasses.replace(SHORT, dust_duration_s=5.0)
    lab = Lab(cell, seed=3, plan=plan, progress=lambda _msg: None)
    m = experiment("fig7", tmp_path / "fig7", lab=lab, progress=lab.progress)
    for run in m["runs"].values():
        for role in ("master", "slave"):
            link = run["links"][role]
            assert link["packets"] > 1100, link  # 5 s at 250 Hz (12 ms: ~417)
            assert link["late"] == 0 and not link["broke_off"]
    none, ff = m["runs"]["none"]["platform"], m["runs"]["ff"]["platform"]
    assert none["rms_xy_mm"] > 0.3
    assert ff["rms_xy_mm"] < 0.2 * none["rms_xy_mm"]


def test_the_4_ms_cell_asks_the_krcs_for_ipo_fast() -> None:
    src = (IPO_FAST_CELL.parent / "master" / "rsi_master.src").read_bytes().decode("ascii")
    assert "ret = RSI_ON(#RELATIVE, #IPO_FAST)" in src
    cell = load_cell(IPO_FAST_CELL)
    assert cell.master.cycle_s == cell.slave.cycle_s == pytest.approx(0.004)
