"""check-task --retime: a time scaling of the master's task (same path) the slave can follow."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from rsi_controller.cli import main
from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.control.check import check_task, retime_task
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CellModel
from rsi_controller.task_file import load_task

CELL_PATH = default_cell_path()
CELL = load_cell(CELL_PATH)
FIG5 = CELL_PATH.parent / "tasks" / "fig5_small.yaml"


@pytest.fixture(scope="module")
def model() -> CellModel:
    return CellModel(CELL.model, gravity=False)


def _distance_to_path(task: MasterTask, original: MasterTask) -> float:
    """Largest distance (rad) of the retimed task's samples from the original's path."""
    path = np.array([original.sample(t)[0] for t in np.arange(0.0, original.duration_s, 0.0005)])
    worst = 0.0
    for t in np.linspace(0.0, task.duration_s, 400):
        q = task.sample(float(t))[0]
        worst = max(worst, float(np.min(np.linalg.norm(path - q, axis=1))))
    return worst


def test_retimed_fig5_passes_for_the_three_joint_slave_on_the_same_path(model, tmp_path):
    task = load_task(FIG5, 0.0, CELL.limits.master)
    assert not check_task(CELL, task, "3joint", model).feasible
    out = tmp_path / "fig5_retimed.yaml"
    assert main(["check-task", str(CELL_PATH), "--task", str(FIG5), "--variant", "3joint",
                 "--retime", "--out", str(out)]) == 0  # fmt: skip
    retimed = load_task(out, 0.0, CELL.limits.master)
    # The written file checks feasible (check-task's exit 0 is its report's verdict).
    assert main(["check-task", str(CELL_PATH), "--task", str(out), "--variant", "3joint"]) == 0
    assert retimed.motion_s > 1.5 * task.motion_s
    # Every sample of the retimed task lies on the original path (0.5 ms grid: < 0.002 deg).
    assert _distance_to_path(retimed, task) < np.radians(0.002)
    # ... and it visits the whole path, end to end.
    assert np.allclose(retimed.sample(retimed.duration_s)[0], task.sample(task.duration_s)[0])


def test_a_feasible_task_is_left_unchanged(model, tmp_path):
    task = load_task(FIG5, 0.0, CELL.limits.master)
    result = retime_task(CELL, task, "decoupled", model)
    assert result.feasible and result.slowdown == 1.0 and result.iterations == 0
    assert result.task is task
    out = tmp_path / "same.yaml"
    assert main(["check-task", str(CELL_PATH), "--task", str(FIG5), "--variant", "decoupled",
                 "--retime", "--out", str(out)]) == 0  # fmt: skip
    written = yaml.safe_load(out.read_text())["keyframes"]
    original = yaml.safe_load(FIG5.read_text())["keyframes"]
    assert [k["t"] for k in written] == [k["t"] for k in original]
    assert np.allclose([k["q_deg"] for k in written], [k["q_deg"] for k in original], atol=1e-9)


def test_a_spline_task_is_scaled_as_a_whole_on_the_same_path(tmp_path):
    start = np.degrees(CELL.master.start_pose)
    rows = ["t_s," + ",".join(f"A{i}_deg" for i in range(1, 7))]
    for t, d in ((0.0, 0.0), (1.0, -4.0), (2.0, -8.0), (3.0, 0.0)):
        q = start.copy()
        q[0] += d
        rows.append(f"{t}," + ",".join(f"{v:.6f}" for v in q))
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "m.yaml").write_text("format: samples\ncsv: m.csv\n")
    task = load_task(tmp_path / "m.yaml", 0.0, CELL.limits.master)
    slow = task.retimed([2.5])
    assert slow.motion_s == pytest.approx(7.5)
    for t in np.linspace(0.0, 3.0, 31):
        assert np.allclose(slow.sample(2.5 * t)[0], task.sample(t)[0], atol=1e-9)
    doc, csv_rows = slow.to_document()
    assert doc["format"] == "samples" and csv_rows is not None and float(csv_rows[-1][0]) == 7.5
    with pytest.raises(ValueError, match="factors >= 1"):
        task.retimed([0.5])


def test_retime_needs_an_output_file(capsys):
    assert main(["check-task", str(CELL_PATH), "--task", str(FIG5), "--retime"]) == 2
    assert "--out" in capsys.readouterr().err
