"""Beyond the paper: online identification of the model error, against today's controller.

``rsi-controller experiment identify``: car dusting (3 s rest, the whole manoeuvre) on plants
that differ from the controller's model, each run with today's controller and with the online
identification (``control/identify.py``) in the same invocation, next to the nominal plant with
today's controller (what a perfect model leaves: the feedback's camera-noise floor). Residuals
are taken after the first minute. The safeguards are run too: the master resting, a tiny task
(``fig5_small``) and the camera lost for 15 s in the middle of the task, each against today's
controller on the same plant.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rsi_controller.analysis import plots
from rsi_controller.analysis.metrics import platform_metrics
from rsi_controller.config import CellConfig
from rsi_controller.experiments.lab import SHORT, Case, CaseRun, Lab, header, write_metrics
from rsi_controller.experiments.scenarios import DUST_SCENARIO, dusting, hold, tasks_dir, with_task

IDENTIFY_CLAIM = (
    "beyond the paper: with the bundled model error and with the robustness sweep's +-20 % "
    "slave payloads, online identification keeps the RMS sway and yaw after the first minute "
    "within 2x of the nominal plant's, and never makes things worse than today's controller "
    "(master resting, a tiny task, the camera lost)"
)
#: Residuals are taken from this time of the run on (s): "after the first minute".
SETTLE_S = {False: 60.0, True: 4.0}
#: The goal: within this factor of the nominal plant's residual.
GOAL_FACTOR = 2.0
#: "Never worse": within this factor of today's on the same plant (run-to-run spread).
NO_WORSE = 1.05
#: The camera is lost for this window of the run (s), full and ``--short``.
CAMERA_LOST_S = {False: (40.0, 55.0), True: (3.0, 4.0)}
#: Link silence (cycles) that ends a run: 6 s rides through a stall of the shared host and stays
#: below the session's 10 s wait for the controller after the emulator ends (the idle soaks'
#: 1000 cycles, 12 s, outlast it: a run whose end is not a clean stop then times out).
LINK_SILENT_CYCLES = 500
#: Summaries per second in the identifying runs' logs (the estimate's convergence).
SUMMARY_PERIOD_S = 0.25


def with_identification(cell: CellConfig, enabled: bool = True) -> CellConfig:
    """The cell with online identification on (or off: today's controller, whatever the
    cell's default), its summaries frequent enough to trace the estimate."""
    ctl = cell.controller
    ident = dataclasses.replace(ctl.identification, enabled=enabled)
    service = dataclasses.replace(cell.service, summary_period_s=SUMMARY_PERIOD_S)
    return dataclasses.replace(
        cell, controller=dataclasses.replace(ctl, identification=ident), service=service
    )


def _plant(name: str, description: str, **model_error: float) -> dict[str, Any]:
    return {"name": name, "description": description, "model_error": model_error}


def estimate_trace(run: CaseRun) -> dict[str, list[float]]:
    """The applied parameters over the task's time, from the service's periodic summaries."""
    trace: dict[str, list[float]] = {"task_t_s": []}
    log = run.out_dir / run.result.log.name if not run.result.log.is_absolute() else run.result.log
    if not log.is_file():
        return trace
    for line in log.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            event = json.loads(line)
        except ValueError:
            continue
        ident = (
            (event.get("solver") or {}).get("identification")
            if event.get("event") == ("summary")
            else None
        )
        if not ident:
            continue
        trace["task_t_s"].append(float(event.get("task_t_s", 0.0)))
        for name, value in ident["applied"].items():
            trace.setdefault(name, []).append(float(value))
    return trace


def run_identify(lab: Lab, exp_dir: Path) -> dict[str, Any]:
    plan = lab.plan
    short = plan is SHORT
    settle = SETTLE_S[short]
    cell, duration = dusting(lab, rest_s=plan.robust_rest_s)
    # These runs measure residuals, not link supervision: a stall of the shared host longer
    # than the cell's 300 ms must not end them (see LINK_SILENT_CYCLES).
    safety = dataclasses.replace(cell.safety, link_silent_cycles=LINK_SILENT_CYCLES)
    cell = with_identification(dataclasses.replace(cell, safety=safety), enabled=False)
    if short:
        duration = plan.robust_duration_s
    bundled = yaml.safe_load(DUST_SCENARIO.read_text())
    bundled.pop("duration_s", None)
    plants: dict[str, tuple[str, dict[str, Any]]] = {
        "model_error": ("bundled model error", bundled),
        "payload_m20": (
            "slave payload -20 %",
            _plant("slave_payload_m20", "slave payload -20 %", slave_payload_mass_scale=0.8),
        ),
        "payload_p20": (
            "slave payload +20 %",
            _plant("slave_payload_p20", "slave payload +20 %", slave_payload_mass_scale=1.2),
        ),
    }
    ident_cell = with_identification(cell)
    cases: dict[str, Case] = {
        "nominal": Case("ident_nominal_today", "nominal plant, today", cell, duration, None)
    }
    for key, (label, scenario) in plants.items():
        cases[f"{key}_today"] = Case(
            f"ident_{key}_today", f"{label}, today", cell, duration, scenario
        )
        cases[f"{key}_identify"] = Case(
            f"ident_{key}_identify", f"{label}, identification", ident_cell, duration, scenario
        )
    # Safeguards: poor excitation and a lost camera, on the bundled model error.
    rest_len = 45.0 if not short else duration
    resting = hold(cell, rest_len)
    tiny = with_task(cell, tasks_dir() / "fig5_small.yaml")
    tiny_len = 13.0 if not short else duration
    lost = CAMERA_LOST_S[short]
    lost_plant = {
        **bundled,
        "name": "model_error_camera_lost",
        "faults": [{"kind": "camera_dropout", "start_s": lost[0], "end_s": lost[1]}],
    }
    for key, label, base, length, scenario in (
        ("resting", "master resting", resting, rest_len, bundled),
        ("tiny", "tiny task (fig5_small)", tiny, tiny_len, bundled),
        ("camera_lost", f"camera lost {lost[0]:g}-{lost[1]:g} s", cell, duration, lost_plant),
    ):
        cases[f"{key}_today"] = Case(
            f"ident_{key}_today", f"{label}, today", base, length, scenario
        )
        cases[f"{key}_identify"] = Case(
            f"ident_{key}_identify",
            f"{label}, identification",
            with_identification(base),
            length,
            scenario,
        )
    lab.prefetch(cases.values(), exp_dir)
    runs = {k: lab.run(c, exp_dir) for k, c in cases.items()}

    def after(key: str, t_from: float) -> dict[str, float]:
        return platform_metrics(runs[key].truth, t_from)

    nominal = after("nominal", settle)
    table: dict[str, Any] = {}
    for key, run in runs.items():
        t_from = settle if run.case.duration_s > settle else 0.0
        p = after(key, t_from)
        ident = run.result.controller.get("solver", {}).get("identification")
        table[key] = {
            "label": run.case.label,
            "from_s": t_from,
            "rms_xy_mm": p["rms_xy_mm"],
            "rms_yaw_mrad": p["rms_yaw_mrad"],
            "xy_vs_nominal": p["rms_xy_mm"] / max(nominal["rms_xy_mm"], 1e-9),
            "yaw_vs_nominal": p["rms_yaw_mrad"] / max(nominal["rms_yaw_mrad"], 1e-9),
            "limit_violations": run.metrics["slave"]["limit_violations"],
            "saturated_cycles": run.metrics["slave"]["saturated_cycles"],
            "identification": ident,
            "entry": lab.entry(run, exp_dir),
        }
    goal_plants = {}
    for key in plants:
        ident_row, today_row = table[f"{key}_identify"], table[f"{key}_today"]
        goal_plants[key] = {
            "within_2x_of_nominal": bool(
                ident_row["xy_vs_nominal"] <= GOAL_FACTOR
                and ident_row["yaw_vs_nominal"] <= GOAL_FACTOR
            ),
            "xy_vs_today": ident_row["rms_xy_mm"] / max(today_row["rms_xy_mm"], 1e-9),
            "yaw_vs_today": ident_row["rms_yaw_mrad"] / max(today_row["rms_yaw_mrad"], 1e-9),
        }
    never_worse = {}
    for key in ("resting", "tiny", "camera_lost", *plants):
        i_row, t_row = table[f"{key}_identify"], table[f"{key}_today"]
        never_worse[key] = bool(
            i_row["rms_xy_mm"] <= NO_WORSE * t_row["rms_xy_mm"]
            and i_row["rms_yaw_mrad"] <= NO_WORSE * t_row["rms_yaw_mrad"]
        )
    traces = {k: estimate_trace(runs[k]) for k in runs if k.endswith("_identify")}
    lost_trace = traces.get("camera_lost_identify", {})
    out = header(lab, "identify")
    out.update(
        {
            "task": str(cell.task.file),
            "duration_s": duration,
            "rest_s": cell.task.rest_s,
            "residual_from_s": settle,
            "runs": table,
            "camera_lost_s": list(lost),
            "applied_during_camera_loss": _held(lost_trace, lost, cell.task.rest_s),
            "goal": {"plants": goal_plants, "never_worse_than_today": never_worse},
        }
    )
    figures = [
        plots.platform_figure(
            [(runs[k].case.label, runs[k].truth) for k in ("nominal", *_pairs("model_error"))],
            exp_dir / "identify_platform.png",
            "Platform with the bundled model error: today's controller vs online identification "
            f"(car dusting; residuals from {settle:g} s)",
            mark_t=settle,
        ).name,
        plots.platform_figure(
            [(runs[k].case.label, runs[k].truth) for k in _pairs("payload_m20", "payload_p20")],
            exp_dir / "identify_payloads.png",
            "Platform with the slave payload +-20 %: today vs online identification",
            mark_t=settle,
        ).name,
        plots.platform_figure(
            [(runs[k].case.label, runs[k].truth) for k in _pairs("resting", "tiny", "camera_lost")],
            exp_dir / "identify_safeguards.png",
            "Poor excitation and a lost camera: today vs online identification",
        ).name,
        _convergence_figure(traces, exp_dir / "identify_convergence.png", plants).name,
    ]
    out["figures"] = figures
    return write_metrics(exp_dir, out)


def _pairs(*keys: str) -> list[str]:
    return [f"{key}_{kind}" for key in keys for kind in ("today", "identify")]


def _held(trace: dict[str, list[float]], lost: tuple[float, float], rest_s: float) -> Any:
    """The largest change of any applied parameter while the camera was lost (task time)."""
    t = np.asarray(trace.get("task_t_s", []))
    if t.size == 0:
        return None
    # Task time runs from RSI start; the fault window is in emulator time, which starts with it.
    sel = (t >= lost[0] + 0.5) & (t <= lost[1])
    if not np.any(sel):
        return None
    changes = [float(np.ptp(np.asarray(v)[sel])) for k, v in trace.items() if k != "task_t_s" and v]
    return {"max_change": max(changes, default=0.0), "summaries": int(np.count_nonzero(sel))}


def _convergence_figure(
    traces: dict[str, dict[str, list[float]]], path: Path, plants: dict[str, Any]
) -> Path:
    series = []
    truth = {"model_error": (0.2, 0.2), "payload_m20": (0.0, -0.2), "payload_p20": (0.0, 0.2)}
    for key in plants:
        trace = traces.get(f"{key}_identify", {})
        t = trace.get("task_t_s", [])
        for arm, true_value in zip(("master", "slave"), truth[key], strict=True):
            values = trace.get(f"{arm}_payload", [])
            if t and values:
                label = f"{key}: {arm} payload (true {true_value:+.0%})"
                series.append((label, np.asarray(t), np.asarray(values)))
    return plots.series_figure(
        series,
        path,
        "Applied payload estimates (scale - 1) over the task",
        ylabel="payload scale - 1",
        xlabel="task time [s]",
    )


__all__ = ["IDENTIFY_CLAIM", "estimate_trace", "run_identify", "with_identification"]
