"""The preview (receding-horizon feedforward over the known task) on the model alone."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rsi_controller.config import ConfigError, default_cell_path, load_cell, parse_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.limits import LimitArrays
from rsi_controller.control.preview import PreviewSettings, PreviewTracker, plan_preview
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CellModel
from rsi_controller.experiments.dusting import with_tight_slave_boxes
from tests.preview_helpers import first_strokes, run_on_model

CELL_PATH = default_cell_path()
CELL = load_cell(CELL_PATH)
DT = CELL.slave.cycle_s


def _tight_cell():
    return dataclasses.replace(
        with_tight_slave_boxes(CELL),
        controller=dataclasses.replace(CELL.controller, mode="ff"),
    )


@pytest.fixture(scope="module")
def model() -> CellModel:
    return CellModel(CELL.model, gravity=False)


@pytest.fixture(scope="module")
def stroke() -> MasterTask:
    return first_strokes(CELL)


def _run(cell, model, task, tracker):
    """The compensator (ff) through the task on the model; with the momentum impulse the
    platform took (N s)."""
    unmet, _, problems = run_on_model(cell, model, task, tracker)
    return unmet, np.cumsum(unmet, axis=0) * DT, problems


def test_preview_keeps_the_limits_and_leaves_less_momentum_unmet_on_the_tight_case(model, stroke):
    cell = _tight_cell()
    plan = plan_preview(
        model,
        stroke,
        LimitArrays.from_limits(cell.limits.slave),
        "decoupled",
        np.array(cell.slave.start_pose),
        DT,
        PreviewSettings(),
    )
    assert plan.failed_windows == 0 and plan.valid.all()
    # The plan itself keeps the boxes it was given (with its margin for the feedback).
    v = np.asarray(cell.limits.slave.velocity)
    a = np.asarray(cell.limits.slave.acceleration)
    assert np.all(np.abs(plan.qd) <= v * (1 + 1e-6))
    assert np.all(np.abs(np.diff(plan.qd, axis=0)) <= a * DT * (1 + 1e-6))
    lo, hi = np.asarray(cell.limits.slave.lower), np.asarray(cell.limits.slave.upper)
    assert np.all((plan.q >= lo) & (plan.q <= hi))
    # It starts moving before the master does.
    assert np.abs(plan.qd[: round(1.0 / DT)]).max() > 0.0

    unmet_qp, drift_qp, problems_qp = _run(cell, model, stroke, None)
    tracker = PreviewTracker(plan, math.radians(3.0))
    unmet_pv, drift_pv, problems_pv = _run(cell, model, stroke, tracker)
    assert problems_qp == 0 and problems_pv == 0
    assert tracker.stale_cycles == 0 and tracker.used_cycles == len(unmet_pv)
    rms = lambda x: float(np.sqrt(np.mean(np.sum(x[:, :2] ** 2, axis=1))))  # noqa: E731
    # The per-cycle QP saturates on this case; the preview spreads the motion and pays the
    # momentum back, so the impulse the platform takes (what moves it) is about half.
    assert rms(unmet_qp) > 0.05
    assert rms(unmet_pv) < rms(unmet_qp)
    assert rms(drift_pv) < 0.6 * rms(drift_qp)  # measured 0.53


def test_a_plan_is_stale_off_its_pose_or_outside_its_time_and_the_per_cycle_qp_runs(model, stroke):
    cell = _tight_cell()
    short = MasterTask.from_document(
        {"format": "keyframes", "keyframes": [{"t": 0, "q_deg": list(np.degrees(stroke.start))}]},
        0.5,
        CELL.limits.master,
    )
    q0 = np.array(cell.slave.start_pose)
    plan = plan_preview(
        model, short, LimitArrays.from_limits(cell.limits.slave), "decoupled", q0, DT
    )
    tracker = PreviewTracker(plan, math.radians(3.0))
    assert tracker.lookup(0.0, q0) is not None
    assert tracker.lookup(0.0, q0 + math.radians(5.0)) is None
    assert tracker.lookup(1e3, q0) is None and tracker.lookup(None, q0) is None
    assert tracker.lookup(float("nan"), q0) is None
    assert tracker.stale_cycles == 1  # off the pose counts; no plan for the time does not
    comp = Compensator(cell, model)
    comp.preview = tracker
    comp.reset(q0)
    q_m, qd_m, _ = short.sample(0.0)
    off = q0 + math.radians(5.0)
    cmd = comp.step(SlaveInputs(q_m, qd_m, off, np.zeros(6), None, task_t_s=0.0), DT)
    assert not cmd.diagnostics.preview and tracker.stale_cycles == 2
    cmd = comp.step(SlaveInputs(q_m, qd_m, q0, np.zeros(6), None, task_t_s=0.0), DT)
    assert cmd.diagnostics.preview and not cmd.diagnostics.violations


def test_the_preview_section_is_off_by_default_and_checked():
    assert CELL.preview.enabled is False
    text = CELL_PATH.read_text()
    base = CELL_PATH.parent
    on = parse_cell(text + "\npreview:\n  enabled: true\n  horizon_s: 1.0\n", str(CELL_PATH), base)
    assert on.preview.enabled and on.preview.horizon_s == 1.0
    with pytest.raises(ConfigError, match="commit_s"):
        parse_cell(text + "\npreview:\n  horizon_s: 0.5\n  commit_s: 1.0\n", str(CELL_PATH), base)
    with pytest.raises(ConfigError, match="horizon"):
        parse_cell(text + "\npreview:\n  horizon: 1.0\n", str(CELL_PATH), base)
