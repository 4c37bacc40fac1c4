"""Car dusting compared across controller modes: Figs. 7, 8, 9 and the sum-vs-QP combination."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from rsi_controller.analysis import plots
from rsi_controller.analysis.metrics import platform_metrics, reduction
from rsi_controller.config import CellConfig, Vec6
from rsi_controller.experiments.lab import (
    Case,
    CaseRun,
    Lab,
    header,
    with_controller,
    write_metrics,
)
from rsi_controller.experiments.paper import KD_FAST
from rsi_controller.experiments.scenarios import dust_cases, dusting


def compare_dust(
    lab: Lab, exp_dir: Path, name: str, keys: tuple[str, str], title: str
) -> tuple[dict[str, Any], dict[str, CaseRun]]:
    cases = dust_cases(lab)
    lab.prefetch([cases[k] for k in keys], exp_dir)
    runs = {k: lab.run(cases[k], exp_dir) for k in keys}
    out = header(lab, name)
    first = runs[keys[0]]
    out.update(
        {
            "task": str(first.case.cell.task.file),
            "rest_s": first.case.cell.task.rest_s,
            "duration_s": first.case.duration_s,
            "plant": first.case.scenario,
            "runs": {k: lab.entry(r, exp_dir) for k, r in runs.items()},
            "reduction": reduction(
                runs[keys[0]].metrics["platform"], runs[keys[1]].metrics["platform"]
            ),
        }
    )
    rest = first.case.cell.task.rest_s
    motion = {k: platform_metrics(r.truth, t_from=rest) for k, r in runs.items()}
    out["during_motion"] = {
        "t_from_s": rest,
        "platform": motion,
        "reduction": reduction(motion[keys[0]], motion[keys[1]]),
    }
    labelled = [(cases[k].label, runs[k].truth) for k in keys]
    out["figures"] = [
        plots.platform_figure(labelled, exp_dir / f"{name}_platform.png", title, mark_t=rest).name,
        plots.sway_log_figure(
            labelled, exp_dir / f"{name}_sway_log.png", title + ", log scale", mark_t=rest
        ).name,
    ]
    return out, runs


def run_fig7(lab: Lab, exp_dir: Path) -> dict[str, Any]:
    out, _ = compare_dust(
        lab,
        exp_dir,
        "fig7",
        ("none", "ff"),
        "Fig. 7: car dusting, no slave control vs feedforward (emulator)",
    )
    return write_metrics(exp_dir, out)


def run_fig8(lab: Lab, exp_dir: Path) -> dict[str, Any]:
    out, _ = compare_dust(
        lab,
        exp_dir,
        "fig8",
        ("fb", "ff+fb sum"),
        "Fig. 8: car dusting, feedback only vs feedforward + feedback (sum)",
    )
    return write_metrics(exp_dir, out)


def run_fig9(lab: Lab, exp_dir: Path) -> dict[str, Any]:
    cases = dust_cases(lab)
    keys = ("fb", "ff+fb sum")
    lab.prefetch([cases[k] for k in keys], exp_dir)
    runs = {k: lab.run(cases[k], exp_dir) for k in keys}
    out = header(lab, "fig9")
    out["runs"] = {k: lab.entry(r, exp_dir) for k, r in runs.items()}
    out["slave_range_deg"] = {
        k: {
            f"A{j + 1}": [
                round(math.degrees(float(r.truth.slave_q[:, j].min())), 2),
                round(math.degrees(float(r.truth.slave_q[:, j].max())), 2),
            ]
            for j in range(6)
        }
        for k, r in runs.items()
    }
    ff = runs["ff+fb sum"].truth
    limits = lab.cell.limits
    out["figures"] = [
        plots.joints_figure(
            [
                (cases["ff+fb sum"].label, ff.t, ff.slave_q),
                (cases["fb"].label, runs["fb"].truth.t, runs["fb"].truth.slave_q),
            ],
            exp_dir / "fig9_slave_joints.png",
            "Fig. 9: slave joints, feedforward + feedback vs feedback only",
            limits.slave,
        ).name,
        plots.joints_figure(
            [("master (task)", ff.t, ff.master_q)],
            exp_dir / "fig6_master_joints.png",
            "Fig. 6: master joints, car dusting",
            limits.master,
            arm="master",
        ).name,
    ]
    return write_metrics(exp_dir, out)


def run_combine(lab: Lab, exp_dir: Path) -> dict[str, Any]:
    out, runs = compare_dust(
        lab,
        exp_dir,
        "combine",
        ("ff+fb sum", "ff+fb qp"),
        "Feedforward + feedback: the paper's sum vs the joint QP",
    )
    out["reduction_note"] = "reduction of the QP run relative to the sum run"
    out["solver"] = {
        k: {
            "saturated_cycles": r.metrics["slave"]["saturated_cycles"],
            "unmet_momentum_rms": r.metrics["slave"]["unmet_momentum_rms"],
            "limit_violations": r.metrics["slave"]["limit_violations"],
            "fallback_cycles": r.metrics["slave"]["fallback_cycles"],
        }
        for k, r in runs.items()
    }
    cases = dust_cases(lab)
    out["figures"].append(
        plots.joints_figure(
            [(cases[k].label, runs[k].truth.t, runs[k].truth.slave_q) for k in runs],
            exp_dir / "combine_slave_joints.png",
            "Slave joints: sum vs joint QP",
            lab.cell.limits.slave,
        ).name
    )
    # On the car-dusting manoeuvre no bound binds, and then both combinations are the same law.
    # They differ when the slave runs out of room: the same plant and manoeuvre (cut short), an
    # initial swing for the feedback to work on, and the slave's velocity and acceleration boxes
    # scaled down in the controller's cell.
    tight_cell, duration, plant = tight_limits_setup(lab)
    tight = {
        comb: Case(
            f"comb_tight_{comb}",
            f"{label}, slave boxes x {TIGHT_SCALE:g}",
            with_controller(tight_cell, mode="ff+fb", combine=comb, kd=KD_FAST),
            duration,
            plant,
        )
        for comb, label in (("sum", "sum"), ("qp", "joint QP"))
    }
    lab.prefetch(tight.values(), exp_dir)
    tight_runs = {k: lab.run(c, exp_dir) for k, c in tight.items()}
    out["tight_limits"] = {
        "slave_velocity_acceleration_scale": TIGHT_SCALE,
        "duration_s": duration,
        "rest_s": tight_cell.task.rest_s,
        "plant": plant,
        "runs": {k: lab.entry(r, exp_dir) for k, r in tight_runs.items()},
        "reduction": reduction(
            tight_runs["sum"].metrics["platform"], tight_runs["qp"].metrics["platform"]
        ),
    }
    out["figures"].append(
        plots.platform_figure(
            [(c.label, tight_runs[k].truth) for k, c in tight.items()],
            exp_dir / "combine_tight_platform.png",
            f"Sum vs joint QP with the slave's velocity and acceleration boxes x {TIGHT_SCALE:g} "
            "(initial swing + car dusting)",
            mark_t=tight_cell.task.rest_s,
        ).name
    )
    return write_metrics(exp_dir, out)


def with_tight_slave_boxes(cell: CellConfig) -> CellConfig:
    """``cell`` with the slave's velocity and acceleration boxes x ``TIGHT_SCALE``."""
    s = cell.limits.slave
    box = dataclasses.replace(
        s,
        velocity=_scaled(s.velocity, TIGHT_SCALE),
        acceleration=_scaled(s.acceleration, TIGHT_SCALE),
    )
    return dataclasses.replace(cell, limits=dataclasses.replace(cell.limits, slave=box))


def tight_limits_setup(lab: Lab) -> tuple[CellConfig, float, dict[str, Any]]:
    """The tight-limits case: the car-dusting manoeuvre (cut short) with the slave's velocity
    and acceleration boxes x ``TIGHT_SCALE`` in the controller's cell, on the dusting plant
    with an initial swing for the feedback to work on: ``(cell, duration_s, plant)``."""
    plan = lab.plan
    tight_cell, duration = dusting(
        lab, rest_s=plan.robust_rest_s, duration_s=plan.robust_duration_s
    )
    tight_cell = with_tight_slave_boxes(tight_cell)
    plant = dict(dust_cases(lab)["ff+fb sum"].scenario or {})
    plant["initial"] = {
        "platform_xyz_mm": [20.0, -15.0, 0.0],
        "platform_rate_deg_s": [0.0, 0.0, 0.3],
    }
    return tight_cell, duration, plant


def _scaled(v: Vec6, scale: float) -> Vec6:
    return (v[0] * scale, v[1] * scale, v[2] * scale, v[3] * scale, v[4] * scale, v[5] * scale)


#: Scale of the slave's velocity and acceleration boxes in the combine experiment's second
#: comparison: small enough that feedforward + feedback saturate in a large share of cycles.
TIGHT_SCALE = 0.3
