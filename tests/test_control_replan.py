"""The preview re-planned from the measured state, on the model alone (tight limits)."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.limits import LimitArrays
from rsi_controller.control.preview import (
    PreviewSettings,
    PreviewTracker,
    ReplanRequest,
    plan_preview,
    preview_tracker,
    replan_preview,
)
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CellModel
from rsi_controller.experiments.dusting import with_tight_slave_boxes
from rsi_controller.service.replan import PlanWorker, Replanner, plan_from
from tests.preview_helpers import first_strokes, run_on_model

CELL = load_cell(default_cell_path())
DT = CELL.slave.cycle_s
EVERY = round(0.25 / DT)  # cycles between re-plans (commit_s)


def _tight_cell():
    cell = with_tight_slave_boxes(CELL)
    return dataclasses.replace(
        cell,
        controller=dataclasses.replace(CELL.controller, mode="ff"),
        preview=dataclasses.replace(CELL.preview, enabled=True, replan=True),
    )


@pytest.fixture(scope="module")
def model() -> CellModel:
    return CellModel(CELL.model, gravity=True)


@pytest.fixture(scope="module")
def stroke() -> MasterTask:
    return first_strokes(CELL)


class DelayedWorker:
    """The planner run in this process, its answer handed over ``delay`` polls later (the
    process's pipe, with the time a plan takes, measured in cycles)."""

    def __init__(self, cell, task, model, delay: int) -> None:
        self.cell, self.task, self.model, self.delay = cell, task, model, delay
        self.pending: list = []
        self.alive = True

    def submit(self, request: ReplanRequest) -> None:
        self.pending = [plan_from(self.cell, self.task, self.model, request), self.delay]

    def answer(self):
        if not self.pending:
            return None
        self.pending[1] -= 1
        if self.pending[1] > 0:
            return None
        answer, self.pending = self.pending[0], []
        return answer


def _impulse_rms(unmet: np.ndarray, since: int = 0) -> float:
    """RMS of the momentum impulse the platform took (x, y), from cycle ``since``."""
    drift = np.cumsum(unmet[since:, :2], axis=0) * DT
    return float(np.sqrt(np.mean(np.sum(drift**2, axis=1))))


def test_a_re_plan_from_a_moving_displaced_slave_keeps_the_boxes(model, stroke):
    cell = _tight_cell()
    limits = LimitArrays.from_limits(cell.limits.slave)
    v, a = limits.velocity, limits.acceleration
    lo, hi = limits.lower, limits.upper
    q0 = np.array(cell.slave.start_pose) + np.radians([25.0, -8.0, 6.0, 0.0, 5.0, 0.0])
    # A6 inside the plan's margin and moving towards its limit: the plan must brake in time.
    q0[5] = hi[5] - math.radians(8.0)
    qd0 = np.array([0.5, -0.5, 0.3, 0.0, 0.0, 0.5]) * v
    qd0[4] = -(qd0[1] + qd0[2])  # the decoupled variant's coupling: A5 keeps the tool level
    settings = PreviewSettings()
    t0 = stroke.rest_s + 0.5  # the master is moving
    request = ReplanRequest(t0, q0, qd0, np.array([40.0, -20.0, 5.0]))
    plan = replan_preview(model, stroke, limits, "decoupled", request, DT, settings)
    assert plan is not None and plan.t0_s == t0 and plan.cycles >= round(1.5 / DT) - 4
    assert np.allclose(plan.q[0], q0)
    assert np.all(np.abs(plan.qd) <= v * (1 + 1e-6))
    steps = np.diff(np.vstack([qd0, plan.qd]), axis=0)
    assert np.all(np.abs(steps) <= a * DT * (1 + 1e-6))
    assert np.all((plan.q >= lo) & (plan.q <= hi))
    assert np.abs(plan.qd).max() > 0.0  # it plans the motion the master's task asks for


def test_a_slave_that_can_only_brake_in_time_with_the_whole_box_gets_a_plan_that_does(
    model, stroke
):
    cell = _tight_cell()
    limits = LimitArrays.from_limits(cell.limits.slave)
    v, a, hi = limits.velocity, limits.acceleration, limits.upper
    q0 = np.array(cell.slave.start_pose, float)
    qd0 = np.zeros(6)
    qd0[5] = 0.6 * v[5]  # towards A6's upper limit: 7.2 deg to stop with the whole box
    settings = PreviewSettings()  # the plan's share: 85 %, 8.4 deg to stop
    for room_deg, plannable in ((7.5, True), (5.0, False)):
        q0[5] = hi[5] - math.radians(room_deg)
        request = ReplanRequest(stroke.rest_s, q0, qd0, np.zeros(3))
        plan = replan_preview(model, stroke, limits, "decoupled", request, DT, settings)
        if not plannable:
            assert plan is None  # it cannot stop there: no plan, the per-cycle QP brakes
            continue
        assert plan is not None
        steps = np.abs(np.diff(np.vstack([qd0, plan.qd]), axis=0))
        assert np.all(steps <= a * DT * (1 + 1e-6))
        assert steps[:, 5].max() > settings.box_fraction * a[5] * DT  # it took the whole box
        assert plan.q[:, 5].max() <= hi[5]


def test_a_late_or_failed_plan_is_not_installed_and_the_per_cycle_qp_runs(model, stroke):
    cell = _tight_cell()
    tracker = preview_tracker(cell, stroke, model)
    assert tracker.replanning and tracker.plan.cycles == 0  # nothing until the first plan
    comp = Compensator(cell, model)
    comp.preview = tracker
    q0 = np.array(cell.slave.start_pose)
    comp.reset(q0)
    late = Replanner(DelayedWorker(cell, stroke, model, delay=3), every_s=0.25, deadline_s=0.25)
    t = stroke.rest_s
    request = comp.replan_request(t, q0, np.zeros(6))
    assert request is not None
    late.ask(request, t)
    assert not late.due(t + 1.0)  # one request at a time
    assert late.take(t + 0.1) is None and late.take(t + 0.2) is None
    assert late.take(t + 0.3) is None  # it came, 0.3 s after it was asked for: thrown away
    assert late.counts.late == 1 and late.counts.installed == 0 and late.due(t + 0.3)

    failing = Replanner(DelayedWorker(cell, stroke, model, delay=1), 0.25, 0.25)
    bad = dataclasses.replace(request, q=np.full(6, np.nan))
    failing.ask(bad, t)
    assert failing.take(t) is None and failing.counts.failed == 1

    # No plan: the plain per-cycle QP runs. A plan that ran out: the same, counted.
    q_m, qd_m, _ = stroke.sample(t)
    cmd = comp.step(SlaveInputs(q_m, qd_m, q0, np.zeros(6), None, task_t_s=t), DT)
    assert not cmd.diagnostics.preview and not cmd.diagnostics.violations
    on_time = Replanner(DelayedWorker(cell, stroke, model, delay=1), 0.25, 0.25)
    on_time.ask(request, t)
    plan = on_time.take(t)
    assert plan is not None and on_time.counts.installed == 1
    revision = comp.revision
    comp.install_plan(plan)
    assert comp.revision != revision  # a command computed ahead of the plan is not used
    cmd = comp.step(SlaveInputs(q_m, qd_m, q0, np.zeros(6), None, task_t_s=t), DT)
    assert cmd.diagnostics.preview and not cmd.diagnostics.violations
    past = t + plan.cycles * DT
    cmd = comp.step(SlaveInputs(q_m, qd_m, q0, np.zeros(6), None, task_t_s=past), DT)
    assert not cmd.diagnostics.preview and tracker.uncovered_cycles == 1


def test_re_planning_from_a_displaced_slave_tracks_again_where_a_plan_made_once_goes_stale(
    model, stroke
):
    cell = _tight_cell()
    push_at = round((stroke.rest_s + 1.0) / DT)  # mid-stroke
    push = np.radians([6.0, 0.0, 0.0, 0.0, 0.0, 8.0])
    settings = PreviewSettings()
    once = PreviewTracker(
        plan_preview(
            model,
            stroke,
            LimitArrays.from_limits(cell.limits.slave),
            "decoupled",
            np.array(cell.slave.start_pose),
            DT,
            settings,
        ),
        settings.tolerance_rad,
    )
    _, on_once, problems_once = run_on_model(cell, model, stroke, once, push_at=push_at, push=push)
    tracker = preview_tracker(cell, stroke, model)
    worker = DelayedWorker(cell, stroke, model, delay=4)
    replanner = Replanner(worker, every_s=EVERY * DT, deadline_s=EVERY * DT)
    unmet_rp, on_rp, problems_rp = run_on_model(
        cell, model, stroke, tracker, replanner=replanner, push_at=push_at, push=push
    )
    unmet_qp, _, _ = run_on_model(cell, model, stroke, None, push_at=push_at, push=push)
    assert problems_once == problems_rp == 0
    after = slice(push_at + 1, None)
    # The plan made once never fits again; the re-plan does within a period and its delay.
    assert not on_once[after].any()
    back = push_at + EVERY + 4 + 1
    assert not on_rp[push_at] and on_rp[back:].mean() > 0.95
    assert replanner.counts.late == 0 and replanner.counts.failed == 0
    # And from there the platform takes less than with the per-cycle QP alone.
    assert _impulse_rms(unmet_rp, back) < 0.7 * _impulse_rms(unmet_qp, back)


def test_the_planning_process_answers_a_request(model, stroke):
    cell = _tight_cell()
    worker = PlanWorker(cell, stroke)
    try:
        q0 = np.array(cell.slave.start_pose)
        request = ReplanRequest(stroke.rest_s, q0, np.zeros(6), np.zeros(3))
        worker.submit(request)
        assert worker.alive  # it was ready when the constructor returned
        answer = None
        for _ in range(300):
            answer = worker.answer()
            if answer is not None:
                break
            time.sleep(0.05)
        assert answer is not None and worker.alive
        plan, compute_s = answer
        here, _ = plan_from(cell, stroke, model, request)
        assert plan is not None and here is not None and compute_s > 0.0
        assert np.allclose(plan.qd, here.qd, atol=1e-9)
    finally:
        worker.close()
    assert not worker.alive
