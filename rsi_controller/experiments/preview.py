"""Preview vs today's joint QP on the tight-limits case (slave boxes x 0.3), in the same run:
planned once from the start pose and re-planned from the measured state, with the initial swing,
and re-planned again without it (where only the task itself makes the per-cycle QP saturate)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from rsi_controller.analysis import plots
from rsi_controller.analysis.metrics import (
    Truth,
    controller_metrics,
    platform_metrics,
    reduction,
)
from rsi_controller.experiments.dusting import TIGHT_SCALE, tight_limits_setup
from rsi_controller.experiments.lab import Case, Lab, header, with_controller, write_metrics
from rsi_controller.experiments.paper import KD_FAST
from rsi_controller.recording import LINKS, read_recording

#: The goal: RMS sway (translation and yaw) at most this share of the joint QP's.
GOAL_SHARE = 0.30
#: The initial swing's first seconds, which only the feedback acts on (the master starts at
#: the task's rest time, its first stroke's momentum builds up after it).
SWING_S = 5.0


def run_preview(lab: Lab, exp_dir: Path) -> dict[str, Any]:
    cell, duration, plant = tight_limits_setup(lab)
    # The same case without the initial swing: what the preview does for the task alone.
    calm = {k: v for k, v in plant.items() if k != "initial"}
    qp_cell = with_controller(cell, mode="ff+fb", combine="qp", kd=KD_FAST)
    pv_cell = dataclasses.replace(
        qp_cell, preview=dataclasses.replace(qp_cell.preview, enabled=True)
    )
    rp_cell = dataclasses.replace(
        pv_cell, preview=dataclasses.replace(pv_cell.preview, replan=True)
    )
    boxes = f"slave boxes x {TIGHT_SCALE:g}"
    cases = {
        # The same case as the combine experiment's tight joint QP: it runs once per invocation.
        "qp": Case("comb_tight_qp", f"joint QP, {boxes}", qp_cell, duration, plant),
        "preview": Case(
            "preview_tight", f"joint QP + preview planned once, {boxes}", pv_cell, duration, plant
        ),
        "replan": Case(
            "replan_tight", f"joint QP + preview re-planned, {boxes}", rp_cell, duration, plant
        ),
        "qp_calm": Case(
            "qp_tight_calm", f"joint QP, {boxes}, no initial swing", qp_cell, duration, calm
        ),
        "replan_calm": Case(
            "replan_tight_calm",
            f"joint QP + preview re-planned, {boxes}, no initial swing",
            rp_cell,
            duration,
            calm,
        ),
    }
    lab.prefetch(cases.values(), exp_dir)
    runs = {k: lab.run(c, exp_dir) for k, c in cases.items()}
    out = header(lab, "preview")
    rest = cell.task.rest_s
    whole = {k: r.metrics["platform"] for k, r in runs.items()}
    motion = {k: platform_metrics(r.truth, t_from=rest) for k, r in runs.items()}
    after_swing = {k: platform_metrics(r.truth, t_from=SWING_S) for k, r in runs.items()}
    share = _shares(whole)["replan"]
    # The run's own count is against the soft range and the arm's velocity; here the tight
    # boxes the controller was given count too.
    tight_v = np.asarray(cell.limits.slave.velocity) * (1.0 + 1e-3)
    violations = {
        k: {
            "limit_violations": r.metrics["slave"]["limit_violations"],
            "tight_velocity_cycles": int(
                np.count_nonzero(np.any(np.abs(r.truth.slave_qd) > tight_v, axis=1))
            ),
            "guard_check_failures": r.result.controller.get("solver", {}).get(
                "guard_check_failures"
            ),
        }
        for k, r in runs.items()
    }
    solver = {k: r.result.controller.get("solver", {}) for k, r in runs.items()}
    out.update(
        {
            "slave_velocity_acceleration_scale": TIGHT_SCALE,
            "duration_s": duration,
            "rest_s": rest,
            "plant": plant,
            "preview_settings": dataclasses.asdict(rp_cell.preview),
            "runs": {k: lab.entry(r, exp_dir) for k, r in runs.items()},
            "reduction": reduction(whole["qp"], whole["replan"]),
            "share_of_joint_qp": _shares(whole),
            "during_motion": {"t_from_s": rest, **motion},
            "share_during_motion": _shares(motion),
            "after_swing": {"t_from_s": SWING_S, **after_swing},
            "share_after_swing": _shares(after_swing),
            "floor": _floor(runs["qp"].truth, rest, whole["qp"]),
            "floor_calm": _floor(runs["qp_calm"].truth, rest, whole["qp_calm"]),
            "saturated_cycles": {
                k: r.metrics["slave"]["saturated_cycles"] for k, r in runs.items()
            },
            "slave_reply_latency_us": {k: _latency(r.result.recording) for k, r in runs.items()},
            # The per-cycle solve (around the plan, or plain) and how often the slave's reply
            # took the command computed ahead of its packet (service/ahead.py).
            "solve_us_p50": {
                k: controller_metrics(r.result.recording)["solve_us_p50"] for k, r in runs.items()
            },
            "compute_ahead": {
                k: r.result.controller.get("compute_ahead", {}).get(cell.slave.name)
                for k, r in runs.items()
            },
            "violations": violations,
            "preview": {k: v.get("preview") for k, v in solver.items() if v.get("preview")},
            "replan": {k: v.get("replan") for k, v in solver.items() if v.get("replan")},
            "goal": {
                "rms_share_at_most": GOAL_SHARE,
                "limit_violations": 0,
                "met": all(v is not None and v <= GOAL_SHARE for v in share.values())
                and _no_violations(violations["replan"]),
                "met_without_initial_swing": all(
                    v is not None and v <= GOAL_SHARE
                    for v in _shares(whole)["replan_calm"].values()
                )
                and _no_violations(violations["replan_calm"]),
            },
        }
    )
    swing = ("qp", "preview", "replan")
    title = f"Joint QP vs preview, {boxes} (initial swing + car dusting)"
    out["figures"] = [
        plots.platform_figure(
            [(cases[k].label, runs[k].truth) for k in swing],
            exp_dir / "preview_platform.png",
            title,
            mark_t=rest,
        ).name,
        plots.platform_figure(
            [(cases[k].label, runs[k].truth) for k in ("qp_calm", "replan_calm")],
            exp_dir / "preview_platform_calm.png",
            f"Joint QP vs preview re-planned, {boxes} (car dusting, no initial swing)",
            mark_t=rest,
        ).name,
        plots.joints_figure(
            [(cases[k].label, runs[k].truth.t, runs[k].truth.slave_q) for k in swing],
            exp_dir / "preview_slave_joints.png",
            "Slave joints: joint QP vs preview (tight limits)",
            cell.limits.slave,
        ).name,
    ]
    return write_metrics(exp_dir, out)


def _shares(metrics: dict[str, dict[str, float]]) -> dict[str, dict[str, float | None]]:
    """Each run's RMS as a share of the joint QP's on the same plant (with or without swing)."""
    out = {}
    for k, m in metrics.items():
        base = metrics["qp_calm" if k.endswith("_calm") else "qp"]
        if not k.startswith("qp"):
            out[k] = {
                "rms_xy": _share(m["rms_xy_mm"], base["rms_xy_mm"]),
                "rms_yaw": _share(m["rms_yaw_mrad"], base["rms_yaw_mrad"]),
            }
    return out


def _floor(truth: Truth, rest_s: float, base: dict[str, float]) -> dict[str, float | None]:
    """The whole run's RMS if the platform stood still from the master's start on: what the
    time before it (the initial swing or the plant's start, feedback alone, the same in every
    case) leaves, and that as a share of the joint QP's. No feedforward, planned or not, can
    get below it."""
    early = truth.t < rest_s
    n = max(truth.t.size, 1)
    xy = float(np.sqrt(np.sum(truth.xy_mm[early] ** 2) / n))
    yaw = float(np.sqrt(np.sum((truth.yaw[early] * 1e3) ** 2) / n))
    return {
        "rms_xy_mm": round(xy, 3),
        "rms_yaw_mrad": round(yaw, 4),
        "share_rms_xy": _share(xy, base["rms_xy_mm"]),
        "share_rms_yaw": _share(yaw, base["rms_yaw_mrad"]),
    }


def _latency(recording: Path) -> dict[str, float]:
    """The slave's reply latency (packet in to reply out, the step included) while running."""
    _, rows = read_recording(recording)
    slave = rows[(rows["link"] == LINKS.index("slave")) & (rows["state"] == "running")]
    lat = np.asarray(slave["latency_us"], float)
    if not lat.size:
        return {}
    return {
        "p50": round(float(np.median(lat)), 1),
        "p99": round(float(np.percentile(lat, 99)), 1),
        "max": round(float(lat.max()), 1),
    }


def _share(value: float | None, base: float | None) -> float | None:
    if value is None or base is None or base <= 0:
        return None
    return round(value / base, 4)


def _no_violations(v: Any) -> bool:
    if isinstance(v, dict):
        return all(_no_violations(x) for x in v.values())
    return not v
