"""The paper's experiments in short form: each run over real UDP against the emulator, checking the
direction of the paper's claims (section V), plus the energy and limit metrics they rest on."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rsi_controller import cli
from rsi_controller.analysis.metrics import (
    Truth,
    decay_time_constant,
    first_limit_hit,
    oscillation_energy,
)
from rsi_controller.experiments import (
    SHORT,
    ExperimentError,
    Lab,
    cell_on_free_ports,
    experiment,
    robustness_table,
    run_problem,
    sway_inertia_stiffness,
)
from rsi_controller.experiments.idle import feedback_travel
from rsi_controller.experiments.lab import Case, with_controller
from rsi_controller.experiments.scenarios import hold
from tests.e2e_helpers import write_cell

RUN_KEYS = {"platform", "links", "slave", "controller", "cycles", "wall_s", "files", "label"}


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Lab:
    """One cell on free ports with the car-dusting task; runs are shared across the tests."""
    cell = write_cell(tmp_path_factory.mktemp("cell"), rest_s=30.0, task="default")
    return Lab(cell, seed=3, plan=SHORT, progress=lambda _msg: None)


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("experiments")


def _check_files(metrics: dict, exp_dir: Path) -> None:
    for name in metrics["figures"]:
        assert (exp_dir / name).stat().st_size > 10_000, name  # a rendered PNG, not a stub
    for run in metrics["runs"].values():
        assert set(run) >= RUN_KEYS
        for rel in run["files"].values():
            assert (exp_dir / rel).is_file(), rel
    on_disk = json.loads((exp_dir / "metrics.json").read_text())
    assert on_disk["experiment"] == metrics["experiment"]


@pytest.fixture(scope="module")
def fig5(lab: Lab, out: Path) -> dict:
    return experiment("fig5", out / "fig5", lab=lab, progress=lab.progress)


def test_fig5_three_joint_slave_hits_a_limit_the_decoupled_one_does_not(
    fig5: dict, out: Path
) -> None:
    hit = fig5["limit_hit"]["3joint"]
    assert hit is not None
    assert hit["kind"] == "position" and hit["joint"] == 3  # the elbow runs into its box
    assert 0.0 < hit["t_after_master_start_s"] < SHORT.fig5_duration_s - SHORT.fig5_rest_s
    assert fig5["limit_hit"]["decoupled"] is None
    # The model-only check agrees with the closed loop on the emulator, to a few cycles.
    model = fig5["check_task"]["3joint"]["first_limit"]
    assert not fig5["check_task"]["3joint"]["feasible"]
    assert fig5["check_task"]["decoupled"]["feasible"]
    assert abs(model["t_after_master_start_s"] - hit["t_after_master_start_s"]) < 0.1
    # Neither leaves its limits: the 3-joint QP gives up cancellation instead.
    runs = fig5["runs"]
    assert runs["3joint"]["slave"]["limit_violations"] == 0
    assert runs["3joint"]["slave"]["saturated_cycles"] > 0
    assert runs["decoupled"]["slave"]["saturated_cycles"] == 0
    # What the 3-joint slave could not cancel moves the platform: visibly more yaw.
    assert (
        runs["3joint"]["platform"]["rms_yaw_mrad"]
        > 10 * runs["decoupled"]["platform"]["rms_yaw_mrad"]
    )
    assert fig5["decoupled_a6"]["peak_velocity_deg_s"] > 1.0  # joint 6 does the yaw work
    _check_files(fig5, out / "fig5")


def test_first_limit_hit_is_none_below_the_threshold(fig5: dict, out: Path, lab: Lab) -> None:
    rec = out / "fig5" / fig5["runs"]["3joint"]["files"]["recording"]
    assert first_limit_hit(rec, lab.cell.limits.slave, unmet_tol=1e6) is None
    # From the start of the recording the hit is the same cycle (nothing saturates at rest).
    assert first_limit_hit(rec, lab.cell.limits.slave)["t_s"] == fig5["limit_hit"]["3joint"]["t_s"]


def test_fig7_feedforward_reduces_translational_sway(lab: Lab, out: Path) -> None:
    m = experiment("fig7", out / "fig7", lab=lab, progress=lab.progress)
    none, ff = m["runs"]["none"]["platform"], m["runs"]["ff"]["platform"]
    assert none["rms_xy_mm"] > 0.3  # the master's motion does swing the platform
    assert ff["rms_xy_mm"] < 0.2 * none["rms_xy_mm"]
    assert ff["peak_xy_mm"] < 0.2 * none["peak_xy_mm"]
    assert m["reduction"]["rms_xy"] > 0.8
    assert m["plant"]["model_error"]["slave_payload_mass_scale"] != 1.0  # a mismatched plant
    _check_files(m, out / "fig7")


def test_fig10_both_gains_dissipate_faster_than_no_control_the_higher_faster(
    lab: Lab, out: Path
) -> None:
    m = experiment("fig10", out / "fig10", lab=lab, progress=lab.progress)
    d = m["decay"]
    tau = {k: math.inf if v["tau_energy_s"] is None else v["tau_energy_s"] for k, v in d.items()}
    assert tau["fast"] < tau["slow"] < tau["none"]
    assert d["fast"]["energy_left"] < d["slow"]["energy_left"] < d["none"]["energy_left"]
    assert d["none"]["energy_start_J"] == pytest.approx(d["fast"]["energy_start_J"], rel=1e-6)
    assert m["runs"]["fast"]["controller"]["kd"] == [1000.0, 1000.0, 300.0]
    _check_files(m, out / "fig10")


def test_feedback_travel_is_the_whole_motion_of_a_feedback_only_slave(lab: Lab, out: Path) -> None:
    # Feedback only, no homing, the master at rest, a swing small enough that no bound binds:
    # every degree the slave moves is the feedback's, so its integrated rate, matched to the
    # ground truth by IPOC, is the slave's travel a few cycles later (the reply's way to the
    # drives and the servo's lag).
    duration = 6.0
    swing = {"name": "small_swing", "initial": {"platform_xyz_mm": [3.0, -2.0, 0.0]}}
    cell = with_controller(hold(lab.cell, duration), mode="fb")
    run = lab.run(Case("fb_small_swing", "feedback only", cell, duration, swing), out / "fb")
    assert run.metrics["slave"]["saturated_cycles"] == 0
    travel = feedback_travel(run.result.truth, run.result.recording, lab.cell.slave.cycle_s)
    moved = run.truth.slave_q - run.truth.slave_q[0]
    assert travel.shape == moved.shape
    reach = np.abs(moved).max(axis=0)
    assert np.degrees(reach[:2]).min() > 1.0  # A1, A2 damp the swing
    behind = min(np.abs(travel[:-n] - moved[n:]).max() for n in range(1, 8))
    assert behind < 0.01 * reach[0]
    assert np.abs(travel - moved).max() > 10 * behind  # the lag is there: the match is no accident


def test_unknown_experiment_is_a_clear_error(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(ExperimentError, match="unknown experiment 'fig6'"):
        experiment("fig6", tmp_path, progress=lambda _m: None)
    with pytest.raises(SystemExit) as exc:
        cli.main(["experiment", "fig6", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "invalid choice: 'fig6'" in capsys.readouterr().err


def _oscillation(
    tau: float | None,
    omega: float = 2 * math.pi / 3.5,
    amp: float = 0.03,
) -> tuple[Truth, float, float]:
    """x(t) of a damped oscillator (energy time constant tau), as the emulator records it."""
    t = np.arange(0.0, 60.0, 0.012)
    decay = np.ones_like(t) if tau is None else np.exp(-t / (2 * tau))  # amplitude: half rate
    x = amp * decay * np.cos(omega * t)
    vx = np.gradient(x, t)
    n = t.size
    xyz = np.column_stack([x, np.zeros(n), np.zeros(n)])
    twist = np.zeros((n, 6))
    twist[:, 0] = vx
    z = np.zeros((n, 6))
    truth = Truth(t=t, xyz=xyz, yaw=np.zeros(n), twist=twist, master_q=z, slave_q=z, slave_qd=z)
    mass = 1500.0
    return truth, mass, mass * omega**2


def test_oscillation_energy_is_constant_for_an_undamped_swing_and_fits_a_decay() -> None:
    truth, mass, k = _oscillation(None)
    e = oscillation_energy(truth, np.diag([mass, mass, 1.0]), np.array([k, k, 1.0]))
    assert np.ptp(e[10:-10]) < 1e-3 * e.mean()  # kinetic and potential trade off exactly
    assert e.mean() == pytest.approx(0.5 * k * 0.03**2, rel=1e-3)
    truth, mass, k = _oscillation(8.0)
    e = oscillation_energy(truth, np.diag([mass, mass, 1.0]), np.array([k, k, 1.0]))
    assert decay_time_constant(truth.t, e) == pytest.approx(8.0, rel=0.1)


def test_sway_model_of_the_cell_gives_its_pendulum_periods(lab: Lab) -> None:
    inertia, stiffness = sway_inertia_stiffness(lab.cell)
    period_x = 2 * math.pi * math.sqrt(inertia[0, 0] / stiffness[0])
    period_yaw = 2 * math.pi * math.sqrt(inertia[2, 2] / stiffness[2])
    assert period_x == pytest.approx(3.5, abs=0.15)  # docs/design.md: sway ~3.5 s
    assert 1.5 < period_yaw < 3.0  # yaw ~2 s for the platform alone, the arms add inertia


def test_robustness_table_lists_every_run() -> None:
    plat = {"rms_xy_mm": 1.0, "peak_xy_mm": 2.0, "rms_yaw_mrad": 0.1, "peak_yaw_mrad": 0.2}
    run = {"platform": plat, "reduction": {"rms_xy": 0.5, "rms_yaw": None}, "saturated_cycles": 3}
    table = robustness_table(
        [
            {
                "axis": "camera latency [ms]",
                "value": 160.0,
                "none": plat,
                "runs": {"ff+fb": run, "ff": run},
            }
        ]
    )
    rows = table.splitlines()
    assert len(rows) == 4
    assert "| camera latency [ms] | 160 | 1.000 | ff+fb | 1.000 | 50.0 % | 0.1000 | - | 3 |" in rows


def test_a_run_that_did_not_run_its_course_is_refused(fig5: dict, lab: Lab) -> None:
    run = lab.runs["fig5_3joint"]
    assert run_problem(run.case, run.result) is None
    cut = dataclasses.replace(run.result, emulator={**run.result.emulator, "cycles": 35})
    assert "ran 35 of" in (run_problem(run.case, cut) or "")
    links = json.loads(json.dumps(run.result.emulator["links"]))
    links["master"]["broke_off"] = True
    broke = dataclasses.replace(run.result, emulator={**run.result.emulator, "links": links})
    assert run_problem(run.case, broke) == "RSI broke off on master"


def test_experiments_move_a_loopback_cell_to_free_ports(tmp_path: Path) -> None:
    from rsi_controller.config import default_cell_path, load_cell

    cell = load_cell(default_cell_path())
    moved = cell_on_free_ports(cell, tmp_path)
    assert moved.source == tmp_path / "cell.experiment.yaml"
    ports = {moved.master.listen_port, moved.slave.listen_port, moved.camera.listen_port}
    assert len(ports) == 3
    assert moved.model.arm_file == cell.model.arm_file and moved.task.file == cell.task.file
    assert moved.controller == cell.controller and moved.limits == cell.limits
    on_site = dataclasses.replace(
        cell, master=dataclasses.replace(cell.master, listen_host="192.168.10.2")
    )
    assert cell_on_free_ports(on_site, tmp_path / "site") is on_site


def test_parallel_runs_each_on_their_own_ports_give_the_runs_asked_for(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    from rsi_controller.config import load_cell
    from rsi_controller.experiments.progress import PlainTracker

    cell = write_cell(tmp_path_factory.mktemp("pcell"), rest_s=30.0, task="default")
    out_dir = tmp_path_factory.mktemp("parallel")
    printed = io.StringIO()
    tracker = PlainTracker(printed)
    with Lab(cell, seed=3, plan=SHORT, progress=tracker.message, jobs=2, tracker=tracker) as plab:
        m = experiment("fig5", out_dir / "fig5", lab=plab, progress=plab.progress)
        assert plab._pool is not None  # the runs went to worker processes
    assert list(plab.runs) == ["fig5_decoupled", "fig5_3joint"]  # the order asked for
    ports = set()
    for name, run in plab.runs.items():
        own = load_cell(out_dir / "fig5" / f"{name}.cell.yaml")
        assert run.case.cell.controller.variant in name  # in-memory variation kept
        ports |= {own.master.listen_port, own.slave.listen_port, own.camera.listen_port}
        assert own.master.listen_port != cell.master.listen_port
        assert run.metrics["cycles"] >= 0.98 * SHORT.fig5_duration_s / cell.slave.cycle_s
    assert len(ports) == 6, "each parallel run listens on ports of its own"
    # Same physics as one at a time: the 3-joint slave still runs into its elbow limit.
    assert m["limit_hit"]["3joint"] is not None and m["limit_hit"]["3joint"]["joint"] == 3
    assert "[2/2 runs, 9/9 s emulated" in printed.getvalue()


def test_worker_processes_end_when_their_parent_dies() -> None:
    """Killing ``experiment --jobs N`` must not leave its runs going on in orphaned workers."""
    import os
    import subprocess
    import sys
    import time

    script = (
        "import os, sys, time\n"
        "from rsi_controller.experiments.lab import worker_pool\n"
        "pool = worker_pool(1)\n"
        "pool.submit(time.sleep, 600)\n"
        "time.sleep(1.0)\n"
        "pids = list(pool._processes)\n"
        "print(pids[0], flush=True)\n"
        "os._exit(0)  # the parent dies without shutting its pool down\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    worker = int(out.split()[0])

    def alive() -> bool:
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return False
        return True

    deadline = time.monotonic() + 30.0
    while alive() and time.monotonic() < deadline:
        time.sleep(0.2)
    try:
        assert not alive(), "the worker outlived its parent"
    finally:
        if alive():
            os.kill(worker, 9)
