"""A compensator step computed ahead and put back leaves no trace (control/carry.py).

With every optional feature on (sway observer, homing, per-frame feedback integration, the
preview plan, bounds binding so the interior-point solver runs), a compensator that steps ahead
on other inputs, is restored and then steps matches, in every attribute of its whole object
graph, a twin that only ever took the real steps. And every attribute of every object a step
reaches is classified as step state or not, so one added later is saved or said not to need it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
import yaml
from state_walk import object_differences

from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.estimator import PlatformEstimate
from rsi_controller.control.preview import PreviewTracker
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CellModel
from rsi_controller.experiments.dusting import with_tight_slave_boxes

CELL = load_cell(default_cell_path())
DT = CELL.slave.cycle_s
REST_S = 1.5  # longer than the homing's dwell: it engages before the strokes


def featured_cell(combine: str) -> CellConfig:
    """Every optional controller feature on, the slave's boxes tight (bounds bind)."""
    return dataclasses.replace(
        with_tight_slave_boxes(CELL),
        controller=dataclasses.replace(
            CELL.controller,
            mode="ff+fb",
            combine=combine,
            observer=True,
            homing_time_constant_s=20.0,
            homing_while_moving=True,
            feedback_frame_integration=True,
            identification=dataclasses.replace(CELL.controller.identification, enabled=True),
            feedback_rest_gain=0.2,
        ),
        preview=dataclasses.replace(CELL.preview, enabled=True),
    )


@pytest.fixture(scope="module")
def stroke() -> MasterTask:
    doc = yaml.safe_load(CELL.task.file.read_text())
    doc["keyframes"] = doc["keyframes"][:4]
    doc.pop("description", None)
    return MasterTask.from_document(doc, REST_S, CELL.limits.master, source="stroke")


@pytest.fixture(scope="module")
def model() -> CellModel:
    return CellModel(CELL.model, gravity=True)


def estimate(k: int) -> PlatformEstimate:
    """A camera view of a swaying platform: a new frame every 7 cycles, lost for a while."""
    t = k * DT
    frame = k // 7
    lost = 400 <= k < 430
    return PlatformEstimate(
        valid=not lost,
        velocity=np.array([4e-3 * math.sin(1.8 * t), 3e-3 * math.cos(2.3 * t), 1e-3]),
        position=np.array([2e-3 * math.sin(1.8 * t), 1e-3, 0.0]),
        rotation=np.eye(3),
        age_s=0.06 + DT * (k % 7),
        frame_count=frame,
        frame_dt_s=0.08,
    )


def differences(a: Any, b: Any) -> list[str]:
    return object_differences(a, b)


def twins(cell: CellConfig, model: CellModel, task: MasterTask) -> tuple[Compensator, ...]:
    out = []
    for _ in range(2):
        comp = Compensator(cell, model)
        comp.plan_preview(task, streamed=True)
        comp.reset(cell.slave.start_pose)
        out.append(comp)
    return tuple(out)


@pytest.mark.parametrize("combine", ["qp", "sum"])
def test_a_step_taken_ahead_and_put_back_leaves_no_trace(model, stroke, combine):
    cell = featured_cell(combine)
    ahead, plain = twins(cell, model, stroke)
    q = np.array(cell.slave.start_pose, dtype=float)
    qd = np.zeros(6)
    cycles = math.floor(stroke.duration_s / DT) + 200  # the strokes, then at rest again
    seen = {
        "homing": 0,
        "observer": 0,
        "held": 0,
        "preview": 0,
        "bound_binds": 0,
        "rest_gain": 0,
    }
    for k in range(cycles):
        t = k * DT
        q_m, qd_m, _ = stroke.sample(t)
        inputs = SlaveInputs(q_m, qd_m, q, qd, estimate(k), 1.0, task_t_s=t)
        # Ahead: the next cycle's inputs as a guess (what a miss looks like), then put back.
        q_n, qd_n, _ = stroke.sample(t + DT)
        guess = SlaveInputs(q_n, qd_n, q, qd, estimate(k + 1), 0.9, task_t_s=t + DT)
        before = ahead.state()
        ahead.step(guess, DT)
        ahead.restore(before)
        assert ahead.revision == before.revision
        got, want = ahead.step(inputs, DT), plain.step(inputs, DT)
        assert got.qd.tobytes() == want.qd.tobytes(), k
        assert got.increment.tobytes() == want.increment.tobytes(), k
        diffs = differences(ahead, plain)
        assert not diffs, (k, diffs[:5])
        q, qd = q + want.increment, want.qd
        homing, observer = plain.homing, plain.observer
        assert homing is not None and observer is not None and plain.preview is not None
        seen["homing"] += int(bool(np.any(homing._z_rate)))
        seen["observer"] += int(observer.initialised)
        seen["held"] += int(plain.feedback._held_frame is not None)
        seen["preview"] += int(want.diagnostics.preview)
        # A binding bound: the active-set shortcut (its memory is step state) or Clarabel.
        seen["bound_binds"] += int(want.diagnostics.status in ("ActiveSet", "Solved"))
        assert plain.rest_gain is not None
        seen["rest_gain"] += int(bool(np.any(plain.rest_gain.gain < 1.0)))
    # Each feature did its work in this run, so the comparison covered its state.
    assert all(n > 20 for n in seen.values()), seen


def test_a_step_taken_ahead_and_adopted_on_its_last_use_is_the_plain_step(model, stroke):
    """The reply path's use of a step computed ahead: restored once, without a second copy."""
    cell = featured_cell("qp")
    ahead, plain = twins(cell, model, stroke)
    q, qd = np.array(cell.slave.start_pose, dtype=float), np.zeros(6)
    for k in range(300):
        t = k * DT
        q_m, qd_m, _ = stroke.sample(t)
        inputs = SlaveInputs(q_m, qd_m, q, qd, estimate(k), 1.0, task_t_s=t)
        before = ahead.state()
        got = ahead.step(inputs, DT)
        after = ahead.state()
        ahead.restore(before)
        ahead.restore(after, last_use=True)
        want = plain.step(inputs, DT)
        assert got.increment.tobytes() == want.increment.tobytes(), k
        assert ahead.revision == plain.revision == after.revision, k
        diffs = differences(ahead, plain)
        assert not diffs, (k, diffs[:5])
        q, qd = q + want.increment, want.qd
    # Taken over, not copied: the compensator now holds the saved arrays themselves.
    saved = dict(after.saved.values)
    arrays = [n for n, v in saved.items() if isinstance(v, np.ndarray)]
    assert arrays and all(getattr(ahead, n) is saved[n] for n in arrays)


def _step_graph(comp: Compensator) -> list[Any]:
    """Every object a compensator step reaches that holds state of its own."""
    objs = [comp, comp.feedback, comp.qp]
    objs += [o for o in (comp.homing, comp.observer, comp.preview) if o is not None]
    objs += [comp._master_rest] + ([comp.rest_gain] if comp.rest_gain is not None else [])
    objs += [comp.homing._rest] if comp.homing is not None else []
    return objs


def test_every_attribute_a_step_reaches_is_classified(model, stroke):
    comp = twins(featured_cell("qp"), model, stroke)[0]
    comp.step(
        SlaveInputs(np.asarray(CELL.master.start_pose), np.zeros(6),
                    np.asarray(CELL.slave.start_pose), np.zeros(6), estimate(0)),
        DT,
    )  # fmt: skip
    graph = _step_graph(comp)
    assert isinstance(comp.preview, PreviewTracker)
    for obj in graph:
        cls = type(obj)
        state, other = set(cls.STEP_STATE), set(cls.NOT_STEP_STATE)
        assert not state & other, f"{cls.__name__}: in both: {sorted(state & other)}"
        unclassified = vars(obj).keys() - state - other
        assert not unclassified, f"{cls.__name__}: unclassified attributes {sorted(unclassified)}"
        gone = (state | other) - vars(obj).keys()
        assert not gone, f"{cls.__name__}: classified but absent {sorted(gone)}"
    # The objects holding state are all reached through the compensator's own step state.
    held = {type(getattr(comp, name)) for name in Compensator.STEP_STATE}
    assert {type(o) for o in graph[1:]} <= held
