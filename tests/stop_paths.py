"""The stop paths of a session, each run against the lockstep emulator, judged on its ground truth.

Every path starts the same way: the master performs a short stroke, the slave compensates it,
and mid-stroke (the master near its top speed) something ends or changes the session:

* ``sigterm``: a stop request (what SIGTERM does);
* ``fault``: an internal error (a fault ramps like a stop, then sends Stop=1);
* ``camera_lost``: the tracker goes away for good (the feedback ramps out, the task goes on);
* ``slave_limits``: a stop request while the slave's acceleration box is far tighter than the
  master's (the master's ramp must stretch to what the slave can follow);
* ``master_link_lost``: the master's link goes silent (its KRC applies nothing more and brakes;
  the slave compensates the braking profile the cell assumes).
* ``undisturbed``: nothing happens at the stop time; the same window of the running session is
  the figure's floor (the feedback's noise-driven sway peaks at about twice its RMS by itself).

The figure of merit (:func:`sway_figures`): the platform's horizontal sway in the emulator's
truth, peak over [stop - 2 s, stop + 8 s] against the RMS over the running part before the stop
(from the master's first motion to the stop).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from e2e_helpers import SHORT_STROKE_DEG, write_cell, write_scenario

from rsi_controller.analysis.metrics import load_truth, open_truth
from rsi_controller.config import CellConfig
from rsi_controller.service.core import ServiceCore
from rsi_controller.service.recorder import LINKS, Recorder, read_recording
from rsi_controller.service.session import RunResult, RunSpec, run_session

SCENARIO = "camera: {noise_mm: %(noise_mm)g, noise_mrad: %(noise_mrad)g}\nplant: {run_on_after_rsi: true}\n"
REST_S = 3.0
STROKES = 2
BEFORE_S, AFTER_S = 2.0, 8.0


def stop_task_s(strokes: int = STROKES) -> float:
    """Into the last stroke's way out when the stop comes: the master is near its top speed,
    and with two strokes the running part before it holds a whole one (the residual of steady
    operation)."""
    return REST_S + 5.0 * (strokes - 1) + 1.25


class TriggerCore(ServiceCore):
    """The standard core that requests a stop or faults once the task clock reaches a time."""

    def __init__(self, cell: CellConfig, recorder: Recorder, kind: str, at_task_s: float):
        super().__init__(cell, recorder=recorder)
        self.kind, self.at_task_s, self.fired = kind, at_task_s, False

    def on_krc_datagram(self, name: str, data: bytes, now_s: float) -> bytes | None:
        if not self.fired and self.task_t >= self.at_task_s:
            self.fired = True
            if self.kind == "sigterm":
                self.request_stop("SIGTERM")
            else:
                self._fault("internal_error", "injected fault")
        return super().on_krc_datagram(name, data, now_s)


@dataclass(frozen=True)
class StopPath:
    name: str
    trigger: str | None = None  # "sigterm" | "fault": fired by the core at the stop time
    faults: str = ""  # emulator faults (YAML list items) starting at the emulated stop time
    cell: dict[str, Any] = field(default_factory=dict)


PATHS = {
    p.name: p
    for p in (
        StopPath("sigterm", trigger="sigterm"),
        StopPath("fault", trigger="fault"),
        StopPath(
            "camera_lost",
            faults="  - {kind: camera_dropout, start_s: %(t)s, end_s: 1000}\n",
        ),
        StopPath(
            "slave_limits",
            trigger="sigterm",
            cell={"slave_acceleration_scale": 0.05, "safety": {"ramp_down_cycles": 10}},
        ),
        StopPath(
            "master_link_lost",
            faults="  - {kind: silent, link: master, start_s: %(t)s, end_s: 1000}\n",
            cell={"safety": {"link_silent_cycles": 25}},
        ),
        StopPath("undisturbed"),
    )
}


def _cell(tmp: Path, path: StopPath, strokes: int) -> CellConfig:
    import dataclasses

    kw = dict(path.cell)
    scale = kw.pop("slave_acceleration_scale", None)
    cell = write_cell(tmp, rest_s=REST_S, **kw)
    start = np.degrees(cell.master.start_pose)
    out = start + np.array(SHORT_STROKE_DEG)
    keys = [(5.0 * i + 2.5 * j, out if j else start) for i in range(strokes) for j in (0, 1)]
    keys.append((5.0 * strokes, start))
    cell.task.file.write_text(
        "format: keyframes\nkeyframes:\n"
        + "".join(f"  - {{t: {t}, q_deg: {[round(float(a), 4) for a in q]}}}\n" for t, q in keys)
    )
    if scale is not None:
        lim = cell.limits.slave
        slave = dataclasses.replace(lim, acceleration=tuple(a * scale for a in lim.acceleration))
        cell = dataclasses.replace(cell, limits=dataclasses.replace(cell.limits, slave=slave))
    return cell


def run_path(
    tmp: Path,
    path: StopPath,
    seed: int = 3,
    noise_mm: float = 0.3,
    strokes: int = STROKES,
    after_s: float = AFTER_S,
) -> tuple[RunResult, dict[str, float]]:
    """One path; ``noise_mm`` is the camera's position noise (its rotation noise scales along).
    A figure that needs no running residual (noise-free, judged on the peak alone) can be had
    from one stroke and a shorter window after the stop."""
    cell = _cell(tmp, path, strokes)
    stop_s = stop_task_s(strokes)
    # The task clock starts when both links are up (a cycle or two into the run).
    t_emulated = stop_s + 0.024
    scenario = SCENARIO % {"noise_mm": noise_mm, "noise_mrad": noise_mm * 2 / 3}
    scenario += "faults:\n" + path.faults % {"t": t_emulated} if path.faults else ""
    factory: Callable[[CellConfig, Recorder], ServiceCore] | None = None
    if path.trigger is not None:
        kind = path.trigger

        def factory(c: CellConfig, r: Recorder) -> ServiceCore:
            return TriggerCore(c, r, kind, stop_s)

    result = run_session(
        RunSpec(
            name=path.name,
            cell=cell,
            out_dir=tmp / "out",
            duration_s=stop_s + after_s + 0.5,
            seed=seed,
            scenario=write_scenario(tmp, scenario),
            core_factory=factory,
        )
    )
    t_stop = _stop_time(result) if path.trigger is not None else t_emulated
    return result, sway_figures(result.truth, _motion_start(result), t_stop, after_s)


def _truth_time_of(result: RunResult, state_mask: Callable[[np.ndarray], np.ndarray]) -> float:
    _, rows = read_recording(result.recording)
    slave = rows[rows["link"] == LINKS.index("slave")]
    ipoc = slave["ipoc"][np.flatnonzero(state_mask(slave["state"]))[0]]
    with open_truth(result.truth) as truth:
        k = np.flatnonzero(truth["slave_ipoc"] == ipoc)[0]
        return float(truth["t"][k])


def _stop_time(result: RunResult) -> float:
    return _truth_time_of(result, lambda s: (s == "stopping") | (s == "fault"))


def _motion_start(result: RunResult) -> float:
    return _truth_time_of(result, lambda s: s == "running") + REST_S


def sway_figures(
    truth_path: Path, t_motion: float, t_stop: float, after_s: float = AFTER_S
) -> dict[str, float]:
    truth = load_truth(truth_path)
    xy = truth.xy_mm
    running = xy[(truth.t >= t_motion) & (truth.t < t_stop)]
    in_window = (truth.t >= t_stop - BEFORE_S) & (truth.t <= t_stop + after_s)
    window = xy[in_window]
    rms = float(np.sqrt(np.mean(running**2)))
    peak = float(window.max())
    return {
        "t_stop_s": round(t_stop, 3),
        "running_rms_mm": round(rms, 4),
        "peak_window_mm": round(peak, 4),
        "peak_after_stop_s": round(float(truth.t[in_window][np.argmax(window)]) - t_stop, 3),
        "ratio": round(peak / rms, 3),
        "window_covered_s": round(float(truth.t[-1]) - t_stop, 2),
    }
