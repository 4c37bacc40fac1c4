"""What the preview's model-only tests share: the task's first strokes and the loop that runs the
compensator through a task with the KRC integrating its command."""

from __future__ import annotations

import math

import numpy as np
import yaml

from rsi_controller.config import CellConfig
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.limits import LimitArrays, check_command
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CellModel


def first_strokes(cell: CellConfig) -> MasterTask:
    """The car-dusting task's first strokes (up to a keyframe, at rest), after 1 s of rest."""
    doc = yaml.safe_load(cell.task.file.read_text())
    doc["keyframes"] = doc["keyframes"][:5]
    doc.pop("description", None)
    return MasterTask.from_document(doc, 1.0, cell.limits.master, source="stroke")


def run_on_model(
    cell, model: CellModel, task: MasterTask, tracker, *, replanner=None, push_at=None, push=None
):
    """The compensator (ff) through ``task`` on the model, the KRC integrating its command; with
    a ``replanner``, asked every cycle as the service does after the slave's reply. ``push``: a
    displacement of the slave at cycle ``push_at`` (what the feedback or a disturbance does).
    Returns the unmet momentum per cycle, whether the plan steered each cycle, and how many
    limit checks failed."""
    dt = cell.slave.cycle_s
    comp = Compensator(cell, model)
    comp.preview = tracker
    q = np.array(cell.slave.start_pose, dtype=float)
    comp.reset(q)
    qd = np.zeros(6)
    limits = LimitArrays.from_limits(cell.limits.slave)
    unmet, on_plan, problems = [], [], 0
    for k in range(math.floor(task.duration_s / dt) + 1):
        t = k * dt
        if k == push_at:
            q = q + push
        q_m, qd_m, _ = task.sample(t)
        cmd = comp.step(SlaveInputs(q_m, qd_m, q, qd, None, task_t_s=t), dt)
        problems += len(check_command(q, cmd.increment, qd, limits, dt))
        unmet.append(cmd.diagnostics.unmet_momentum)
        on_plan.append(cmd.diagnostics.preview)
        q, qd = q + cmd.increment, cmd.qd
        if replanner is not None:
            plan = replanner.take(t)
            if plan is not None:
                comp.install_plan(plan)
            if replanner.due(t):
                request = comp.replan_request(t + dt, q, qd)
                assert request is not None
                replanner.ask(request, t)
    return np.array(unmet), np.array(on_plan), problems
