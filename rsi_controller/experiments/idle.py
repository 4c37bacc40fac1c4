"""Beyond the paper: hours at rest and a task repeated car after car, against today's controller.

``rsi-controller experiment idle``: the idle settings (``IDLE_SETTINGS``: the slave's homing,
``control/homing.py``, the feedback's integration over the tracker's time,
``control/feedback.py``, and its gain at rest, ``control/rest.py``) against the controller
without them, in the same invocation.  ``benchmarks/idle_hour.py`` runs the idle settings
through a whole emulated hour (``idle_figures`` is the analysis both use), and
``benchmarks/cars_in_a_row.py`` the cars in a row over several seeds (``cars_in_a_row``,
``car_figures``): one run's car-to-car differences mean something only beside how much the same
car differs from run to run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from rsi_controller.analysis import plots
from rsi_controller.analysis.metrics import open_truth
from rsi_controller.config import CellConfig
from rsi_controller.experiments.identify import with_identification
from rsi_controller.experiments.lab import (
    SHORT,
    Case,
    CaseRun,
    Lab,
    header,
    with_controller,
    write_metrics,
)
from rsi_controller.experiments.scenarios import DUST_SCENARIO, hold, with_task
from rsi_controller.recording import LINKS, read_recording
from rsi_controller.task_file import load_task

FloatArray = NDArray[np.float64]

#: Emulated length of the idle runs (s), full and ``--short``.  The goal is an hour; on this
#: two-core machine a lockstep hour takes over an hour of wall time per run (about 0.9 emulated
#: seconds per second under load), so the full run is ten minutes and the report gives the
#: drift rate (a straight-line fit) alongside the deviation.
IDLE_S = {False: 600.0, True: 60.0}
#: Link silence (cycles) that stops a long run: the lockstep emulator shares two cores with
#: everything else on the machine, and a stall of the host longer than the cell's 300 ms would
#: end a ten-minute run that measures posture, not link supervision.
SOAK_LINK_SILENT_CYCLES = 1000
#: Cars dusted in a row, and the pause between two (the master at rest: time to unwind).
REPEATS = {False: 3, True: 2}
PAUSE_S = 20.0
#: The master's rest before the first car (the cell's own 30 s): the platform settles from its
#: release first, as it has before every later car.  With 3 s the first car overlapped that
#: settling, which the feedback damps with the slave, and so was not a repetition like the rest.
CARS_REST_S = 30.0
#: Lane angle of the wider task (the bundled car dusting uses 4 deg): sets joint 6's travel.
WIDE_LANE_DEG = 8.0
#: The goal: every slave joint this close to its start pose through the idle run.
IDLE_GOAL_DEG = 2.0
#: The start transient: the platform settles from its release, and the feedback damps that at
#: full gain (moving the slave a few degrees) before homing brings it back.  The goal is judged
#: after it; the deviation during it is reported too.
SETTLE_S = 60.0

IDLE_CLAIM = (
    "beyond the paper: with the master at rest for an hour the slave stays within 2 deg of its "
    "start pose, and a task repeated car after car never brings a joint closer to its soft "
    "limit than the first car did"
)


def today(cell: CellConfig) -> CellConfig:
    """The controller as it was before homing, per-frame integration, the rest gain and the
    online identification."""
    return with_controller(
        with_identification(cell, enabled=False),
        homing_time_constant_s=0.0,
        feedback_frame_integration=False,
        feedback_rest_gain=1.0,
        homing_while_moving=False,
    )


#: The settings for long idling that this experiment measures (opt-in in the cell).  The
#: homing's momentum limit: the 5 s smoothing turns it into a force of limit / 5 s on the
#: platform, which the cables (about 4900 N/m in sway, 7100 N m/rad in yaw: the model's platform
#: inertia at the 3.5 s and 2 s periods) take with a displacement of 61 um / 14 urad, a fifth
#: and a fourteenth of the camera's noise per frame.
IDLE_SETTINGS: dict[str, Any] = {
    "homing_time_constant_s": 10.0,
    "feedback_frame_integration": True,
    "feedback_rest_gain": 0.2,
    # Measured and left off: during the task the null-space homing took A5 7 deg closer to its
    # limit for no gain elsewhere (docs/experiments.md, "idle").
    "homing_while_moving": False,
    "homing_momentum_limit": (1.5, 1.5, 0.5),
}


IDLE_LABEL = "idle settings (homing, per-frame integration, rest gain)"
CARS_IDENTIFY_LABEL = "idle settings + online identification"


def for_idling(cell: CellConfig) -> CellConfig:
    """The controller with homing and per-frame integration on (``IDLE_SETTINGS``)."""
    return with_controller(cell, **IDLE_SETTINGS)


def repeated_task(source: Path, out: Path, repeats: int, lane_deg: float, pause_s: float) -> Path:
    """``source`` (keyframes) with its lanes widened to ``lane_deg``, ``repeats`` times in a row
    with ``pause_s`` at the start pose in between; written to ``out``."""
    data = yaml.safe_load(source.read_text())
    frames = data["keyframes"]
    lanes = sorted({abs(f["q_deg"][0]) for f in frames} - {0.0})
    widen = lane_deg / lanes[-1] if lanes else 1.0
    period = float(frames[-1]["t"])
    out_frames: list[dict[str, Any]] = []
    for r in range(repeats):
        offset = r * (period + pause_s)
        for i, f in enumerate(frames):
            if r > 0 and i == 0:
                # The pause: the last keyframe of the previous car held until this one starts.
                out_frames.append({"t": round(offset, 6), "q_deg": list(frames[0]["q_deg"])})
                continue
            q = list(f["q_deg"])
            q[0] = round(q[0] * widen, 4)
            out_frames.append({"t": round(offset + float(f["t"]), 6), "q_deg": q})
    out.write_text(
        f"# {source.name}: lanes at +-{lane_deg:g} deg, {repeats} cars in a row, "
        f"{pause_s:g} s apart\n" + yaml.safe_dump({"format": "keyframes", "keyframes": out_frames})
    )
    return out


def limit_distance(q: FloatArray, cell: CellConfig) -> FloatArray:
    """Per sample and joint: distance (rad) to the nearer soft limit."""
    lim = cell.limits.slave
    return np.asarray(np.minimum(q - np.asarray(lim.lower), np.asarray(lim.upper) - q))


def _soak(cell: CellConfig) -> CellConfig:
    """The cell for long lockstep runs (see ``SOAK_LINK_SILENT_CYCLES``)."""
    return dataclasses.replace(
        cell,
        safety=dataclasses.replace(cell.safety, link_silent_cycles=SOAK_LINK_SILENT_CYCLES),
    )


def idle_figures(t: FloatArray, slave_q: FloatArray) -> dict[str, Any]:
    """Deviations of the slave from its start pose over an idle run (deg): at the end, the
    largest before and after ``SETTLE_S``, in the last minute, the RMS after ``SETTLE_S``, the
    drift rate (a straight line's slope), and whether the goal is met after the settling."""
    dev = np.degrees(np.abs(slave_q - slave_q[0]))
    settled = t >= min(SETTLE_S, 0.5 * float(t[-1]))
    last = t >= t[-1] - 60.0
    slope = [float(np.polyfit(t, dev[:, j], 1)[0]) * 3600.0 for j in range(6)]
    worst_after = dev[settled].max(axis=0)
    return {
        "final_deg": dev[-1].round(3).tolist(),
        "max_deg": dev.max(axis=0).round(3).tolist(),
        "max_after_settling_deg": worst_after.round(3).tolist(),
        "rms_after_settling_deg": np.sqrt((dev[settled] ** 2).mean(axis=0)).round(3).tolist(),
        "max_last_minute_deg": dev[last].max(axis=0).round(3).tolist(),
        "drift_deg_per_h": [round(x, 3) for x in slope],
        "settle_s": SETTLE_S,
        "goal_met": bool(np.all(worst_after <= IDLE_GOAL_DEG)),
    }


def run_idle(lab: Lab, exp_dir: Path) -> dict[str, Any]:
    short = lab.plan is SHORT
    duration = IDLE_S[short]
    resting = _soak(hold(lab.cell, duration))
    cases = {
        "today": Case("idle_today", "today", today(resting), duration, None),
        "homing": Case("idle_homing", IDLE_LABEL, for_idling(resting), duration, None),
    }
    idle_runs = {k: lab.run(c, exp_dir) for k, c in cases.items()}
    out = header(lab, "idle")
    idle: dict[str, Any] = {"duration_s": duration, "goal_deg": IDLE_GOAL_DEG, "runs": {}}
    for k, r in idle_runs.items():
        idle["runs"][k] = {
            "label": r.case.label,
            "wall_s": r.result.wall_s,
            **idle_figures(r.truth.t, r.truth.slave_q),
            "platform": r.metrics["platform"],
            "entry": lab.entry(r, exp_dir),
        }
    out["idle"] = idle
    figures = [
        plots.joints_figure(
            [
                (
                    c.label,
                    idle_runs[k].truth.t,
                    idle_runs[k].truth.slave_q - idle_runs[k].truth.slave_q[0],
                )
                for k, c in cases.items()
            ],
            exp_dir / "idle_slave_joints.png",
            f"Slave joints from their start pose, master at rest for {duration:g} s "
            "(camera noise 0.3 mm / 0.2 mrad)",
        ).name
    ]
    out["repeated"], more = _repeated(lab, exp_dir, short)
    out["figures"] = figures + more
    return write_metrics(exp_dir, out)


@dataclass(frozen=True)
class CarsInARow:
    """The repeated task's timing: the rest before the first car, each car's task, the pauses."""

    task_file: Path
    repeats: int
    rest_s: float
    car_s: float
    pause_s: float

    def start_s(self, car: int) -> float:
        return self.rest_s + car * (self.car_s + self.pause_s)

    def window(self, t: FloatArray, car: int) -> NDArray[np.bool_]:
        """The samples of ``car``: its task and the pause after it (the run's end for the last)."""
        start = self.start_s(car)
        return np.asarray((t >= start) & (t < start + self.car_s + self.pause_s))


def cars_in_a_row(
    cell: CellConfig, out_dir: Path, repeats: int
) -> tuple[CarsInARow, dict[str, Case]]:
    """The cars-in-a-row task written to ``out_dir`` and its three cases: today's controller, the
    idle settings, the idle settings with the online identification."""
    task_file = repeated_task(
        cell.task.file, out_dir / "cars_in_a_row.yaml", repeats, WIDE_LANE_DEG, PAUSE_S
    )
    rest = CARS_REST_S
    cars_cell = _soak(with_task(cell, file=task_file, rest_s=rest))
    task = load_task(task_file, rest, cars_cell.limits.master)
    car_s = (task.duration_s - rest - (repeats - 1) * PAUSE_S) / repeats
    cars = CarsInARow(task_file, repeats, rest, car_s, PAUSE_S)
    duration = task.duration_s + 2.0
    plant = yaml.safe_load(DUST_SCENARIO.read_text())
    plant.pop("duration_s", None)
    cases = {
        "today": Case("cars_today", "today", today(cars_cell), duration, plant),
        "homing": Case(
            "cars_homing",
            IDLE_LABEL,
            for_idling(with_identification(cars_cell, enabled=False)),
            duration,
            plant,
        ),
        # The walk happens while the master moves, from the momentum the feedback carries for
        # the model error: identified, the feedback has less of it to carry.
        "identify": Case(
            "cars_identify",
            CARS_IDENTIFY_LABEL,
            with_identification(for_idling(cars_cell)),
            duration,
            plant,
        ),
    }
    return cars, cases


def feedback_travel(truth_path: Path, recording: Path, cycle_s: float) -> FloatArray:
    """Per ground-truth sample and slave joint: how far (rad) the feedback has moved the joint
    since the run's start (its commanded rate integrated over the cycles up to that sample,
    matched by IPOC).  What is left of a joint's motion is the feedforward's and the homing's."""
    with open_truth(truth_path) as truth:
        at = np.asarray(truth["slave_ipoc"], dtype=np.int64)
    _, rows = read_recording(recording)
    slave = rows[rows["link"] == LINKS.index("slave")]
    order = np.argsort(slave["ipoc"], kind="stable")
    ipoc = slave["ipoc"][order].astype(np.int64)
    travel = np.cumsum(slave["qd_feedback"][order] * cycle_s, axis=0)
    k = np.searchsorted(ipoc, at, side="right") - 1
    out = np.where(k[:, None] >= 0, travel[np.maximum(k, 0)], 0.0)
    return np.asarray(out, dtype=float)


def car_figures(
    t: FloatArray, slave_q: FloatArray, feedback: FloatArray, cars: CarsInARow, cell: CellConfig
) -> dict[str, Any]:
    """Per car (deg): the closest approach to a soft limit per joint, which later cars come
    closer than the first and by how much, the slave's deviation from its start pose as the car
    starts, and, at each joint's closest approach, the part of its motion since the car's
    start that the feedback made (``feedback``: ``feedback_travel``)."""
    dist = np.degrees(limit_distance(slave_q, cell))
    q, fb = np.degrees(slave_q), np.degrees(feedback)
    per_car, start_dev, fb_share, a6_travel = [], [], [], []
    for i in range(cars.repeats):
        sel = np.flatnonzero(cars.window(t, i))
        first, worst = sel[0], sel[np.argmin(dist[sel], axis=0)]
        per_car.append(dist[sel].min(axis=0).round(3).tolist())
        start_dev.append((q[first] - q[0]).round(3).tolist())
        fb_share.append((fb[worst, range(6)] - fb[first]).round(3).tolist())
        moving = (t >= cars.start_s(i)) & (t < cars.start_s(i) + cars.car_s)
        a6_travel.append(round(float(np.sum(np.abs(np.diff(q[moving, 5])))), 1))
    ref = np.asarray(per_car[0])
    closer = [
        {f"A{j + 1}": round(float(ref[j] - car[j]), 3) for j in range(6) if car[j] < ref[j] - 1e-3}
        for car in per_car[1:]
    ]
    return {
        "min_limit_distance_deg_per_car": per_car,
        "joints_closer_than_first_car": [[int(k[1:]) for k in c] for c in closer],
        "closer_than_first_car_by_deg": closer,
        "start_deviation_deg_per_car": start_dev,
        "feedback_part_at_closest_deg_per_car": fb_share,
        "a6_travel_deg_per_car": a6_travel,
        "final_deviation_deg": np.abs(q[-1] - q[0]).round(3).tolist(),
        "goal_met": not any(closer),
    }


def cars_run_figures(run: CaseRun, cars: CarsInARow, cell: CellConfig) -> dict[str, Any]:
    """``car_figures`` of one run, with its label and platform figures."""
    feedback = feedback_travel(run.result.truth, run.result.recording, cell.slave.cycle_s)
    figures = car_figures(run.truth.t, run.truth.slave_q, feedback, cars, cell)
    return {"label": run.case.label, **figures, "platform": run.metrics["platform"]}


def _repeated(lab: Lab, exp_dir: Path, short: bool) -> tuple[dict[str, Any], list[str]]:
    cars, cases = cars_in_a_row(lab.cell, exp_dir, REPEATS[short])
    runs: dict[str, CaseRun] = {k: lab.run(c, exp_dir) for k, c in cases.items()}
    out: dict[str, Any] = {
        "task": cars.task_file.name,
        "repeats": cars.repeats,
        "lane_deg": WIDE_LANE_DEG,
        "pause_s": cars.pause_s,
        "rest_before_first_s": cars.rest_s,
        "duration_s": next(iter(cases.values())).duration_s,
        "plant": DUST_SCENARIO.name,
        "runs": {
            k: {**cars_run_figures(r, cars, lab.cell), "entry": lab.entry(r, exp_dir)}
            for k, r in runs.items()
        },
    }
    fig = plots.joints_figure(
        [(c.label, runs[k].truth.t, runs[k].truth.slave_q) for k, c in cases.items()],
        exp_dir / "cars_slave_joints.png",
        f"Slave joints, {cars.repeats} cars in a row (lanes +-{WIDE_LANE_DEG:g} deg, model error)",
        lab.cell.limits.slave,
    ).name
    plat = plots.platform_figure(
        [(c.label, runs[k].truth) for k, c in cases.items()],
        exp_dir / "cars_platform.png",
        f"Platform, {cars.repeats} cars in a row (model error)",
        mark_t=cars.rest_s,
    ).name
    return out, [fig, plat]


__all__ = [
    "IDLE_CLAIM",
    "IDLE_SETTINGS",
    "CarsInARow",
    "car_figures",
    "cars_in_a_row",
    "cars_run_figures",
    "feedback_travel",
    "for_idling",
    "idle_figures",
    "limit_distance",
    "repeated_task",
    "run_idle",
    "today",
]
