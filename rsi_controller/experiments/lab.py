"""Runs of the experiments: one case per lockstep session, each once per invocation, and the
metrics every compared run reports (the demo's schema, see ``run_metrics``)."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from rsi_controller.analysis.metrics import (
    controller_metrics,
    json_default,
    limit_violations,
    link_metrics,
    load_truth,
    platform_metrics,
)
from rsi_controller.config import CellConfig, load_cell
from rsi_controller.errors import RsiControllerError
from rsi_controller.experiments.paper import PAPER_CLAIMS
from rsi_controller.experiments.ports import cell_on_free_ports
from rsi_controller.experiments.progress import NullTracker, Tracker
from rsi_controller.experiments.retry import run_until_usable
from rsi_controller.service.session import RunResult, RunSpec
from rsi_controller.task_file import load_task

Progress = Callable[[str], None]
FloatArray = NDArray[np.float64]


class ExperimentError(RsiControllerError, ValueError):
    """An unknown experiment name or an unusable cell for an experiment."""


def with_controller(cell: CellConfig, **changes: Any) -> CellConfig:
    return dataclasses.replace(cell, controller=dataclasses.replace(cell.controller, **changes))


def task_duration(cell: CellConfig) -> float:
    return load_task(cell.task.file, cell.task.rest_s, cell.limits.master).duration_s


def run_metrics(cell: CellConfig, result: RunResult) -> dict[str, Any]:
    truth = load_truth(result.truth)
    ctl = controller_metrics(result.recording)
    cycles = int(result.emulator.get("cycles", truth.t.size))
    sim_s = float(result.emulator.get("duration_s", cycles * cell.slave.cycle_s))
    return {
        "platform": platform_metrics(truth),
        "links": link_metrics(result.emulator.get("links", {})),
        "slave": {
            "limit_violations": limit_violations(
                truth.slave_q, truth.slave_qd, cell.limits.slave, cell.limits.hard_slave
            ),
            "saturated_cycles": ctl["saturated_cycles"],
            "fallback_cycles": ctl["fallback_cycles"],
            "unmet_momentum_rms": ctl["unmet_momentum_rms"],
            **joint_usage(truth.slave_q, cell.limits.slave),
        },
        "controller": {
            "mode": cell.controller.mode,
            "variant": cell.controller.variant,
            "combine": cell.controller.combine,
            "kd": list(cell.controller.kd),
            "final_state": result.controller.get("state"),
            "cause": result.controller.get("cause"),
        },
        "cycles": cycles,
        "wall_s": round(result.wall_s, 2),
        "realtime_factor": round(sim_s / result.wall_s, 2) if result.wall_s > 0 else None,
        "files": {
            "truth": result.truth.name,
            "recording": result.recording.name,
            "log": result.log.name,
        },
    }


def joint_usage(q: Any, limits: Any) -> dict[str, Any]:
    """How much of its range each joint used, and how close it came to a soft limit (deg)."""
    lo, hi = np.asarray(limits.lower), np.asarray(limits.upper)
    margin = np.minimum(q - lo, hi - q).min(axis=0)
    worst = int(np.argmin(margin))
    return {
        "travel_deg": [round(float(x), 2) for x in np.degrees(np.ptp(q, axis=0))],
        "min_position_margin_deg": round(float(np.degrees(margin[worst])), 2),
        "min_margin_joint": f"A{worst + 1}",
    }


@dataclass(frozen=True)
class Plan:
    """Lengths of the runs: the full set reproduces the paper, ``SHORT`` is for tests."""

    dust_rest_s: float | None  # None: the cell's task.rest_s (the paper's 30 s)
    dust_duration_s: float | None  # None: the whole task + 1 s
    fig5_rest_s: float
    fig5_duration_s: float  # from t = 0 (rest included)
    swing_duration_s: float
    robust_rest_s: float
    robust_duration_s: float
    payload_scales: tuple[float, ...]
    platform_scales: tuple[float, ...]
    latencies_ms: tuple[float, ...]
    losses: tuple[float, ...]


FULL = Plan(
    dust_rest_s=None,
    dust_duration_s=None,
    fig5_rest_s=2.0,
    fig5_duration_s=13.0,
    swing_duration_s=60.0,
    robust_rest_s=3.0,
    robust_duration_s=35.0,
    payload_scales=(0.8, 0.9, 1.1, 1.2),
    platform_scales=(0.9, 1.1),
    latencies_ms=(0.0, 80.0, 160.0),
    losses=(0.01, 0.05),
)
SHORT = Plan(
    dust_rest_s=0.5,
    dust_duration_s=8.0,
    fig5_rest_s=0.5,
    fig5_duration_s=4.5,
    swing_duration_s=8.0,
    robust_rest_s=0.5,
    robust_duration_s=6.0,
    payload_scales=(0.8,),
    platform_scales=(1.1,),
    latencies_ms=(160.0,),
    losses=(0.05,),
)


@dataclass(frozen=True)
class Case:
    """One run: the controller's cell (variants applied in memory) and the plant's scenario."""

    name: str  # file prefix of its recordings; unique per invocation
    label: str  # legend text
    cell: CellConfig
    duration_s: float
    scenario: dict[str, Any] | None = None  # the emulator's scenario (rsi_emulator.scenario)


@dataclass
class CaseRun:
    case: Case
    result: RunResult
    metrics: dict[str, Any]
    truth: Any  # analysis.metrics.Truth
    out_dir: Path


class Lab:
    """Runs cases, each once per invocation, and keeps what they produced.

    With ``jobs`` > 1 the independent runs an experiment asks for up front (``prefetch``) run in
    that many worker processes at once, each on its own free loopback ports; with 1 they run
    here, one after the other. A lockstep run's result does not depend on how many run beside
    it: the emulator waits for each reply.
    """

    def __init__(
        self,
        cell: CellConfig,
        seed: int,
        plan: Plan,
        progress: Progress,
        jobs: int = 1,
        tracker: Tracker | None = None,
    ) -> None:
        self.cell = cell
        self.seed = seed
        self.plan = plan
        self.progress = progress
        self.jobs = max(1, jobs)
        self.tracker: Tracker = tracker or NullTracker()
        self.runs: dict[str, CaseRun] = {}
        self.wall_s = 0.0
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def run(self, case: Case, out_dir: Path) -> CaseRun:
        self.prefetch([case], out_dir)
        return self.runs[case.name]

    def prefetch(self, cases: Iterable[Case], out_dir: Path) -> None:
        """Run every case not run yet (in parallel with ``jobs`` > 1); results in ``runs``."""
        todo = list({c.name: c for c in cases if c.name not in self.runs}.values())
        if not todo:
            return
        self.tracker.planned([(c.name, c.duration_s) for c in todo])
        specs = [(c, self._spec(c, out_dir)) for c in todo]
        on_loopback = all(
            h.startswith("127.") or h == "localhost"
            for h in (self.cell.master.listen_host, self.cell.slave.listen_host)
        )
        if not on_loopback and self.jobs > 1 and len(specs) > 1:
            self.progress(
                "  the cell listens off loopback: its runs share its ports, one at a time"
            )
        # One at a time in this process (nothing else runs now: the lab's own ports) with one
        # job, one run, or a cell whose fixed ports parallel runs would have to share.
        if self.jobs == 1 or len(specs) == 1 or not on_loopback:
            for case, spec in specs:
                result = run_until_usable(case, spec, self.progress)
                self._finish(case, result, run_metrics(case.cell, result), out_dir)
            return
        if self._pool is None:
            self._pool = worker_pool(self.jobs)
        futures = {
            self._pool.submit(execute_case, case, on_own_ports(spec)): case for case, spec in specs
        }
        for future in as_completed(futures):
            result, metrics, notes = future.result()
            for note in notes:
                self.progress(note)
            self._finish(futures[future], result, metrics, out_dir)
        for case in todo:  # in the order asked for, not the order finished: stable outputs
            self.runs[case.name] = self.runs.pop(case.name)

    def _spec(self, case: Case, out_dir: Path) -> RunSpec:
        out_dir.mkdir(parents=True, exist_ok=True)
        scenario_path = None
        if case.scenario is not None:
            scenario_path = out_dir / f"{case.name}.scenario.yaml"
            scenario_path.write_text(yaml.safe_dump(case.scenario, sort_keys=False))
        c = case.cell.controller
        self.progress(
            f"run '{case.name}': mode={c.mode} variant={c.variant} combine={c.combine} "
            f"Kd={list(c.kd)}, {case.duration_s:.1f} s emulated"
            + (f", scenario {scenario_path.name}" if scenario_path else "")
        )
        return RunSpec(
            name=case.name,
            cell=case.cell,
            out_dir=out_dir,
            duration_s=case.duration_s,
            seed=self.seed,
            scenario=scenario_path,
        )

    def _finish(
        self, case: Case, result: RunResult, metrics: dict[str, Any], out_dir: Path
    ) -> CaseRun:
        metrics["label"] = case.label
        if case.scenario is not None:
            metrics["files"]["scenario"] = f"{case.name}.scenario.yaml"
        truth = load_truth(result.truth)
        self.wall_s += result.wall_s
        p = metrics["platform"]
        self.progress(
            f"  '{case.name}' done in {result.wall_s:.1f} s: sway RMS {p['rms_xy_mm']:.3f} mm, "
            f"yaw RMS {p['rms_yaw_mrad']:.3f} mrad"
        )
        self.tracker.finished(case.name, result.wall_s)
        run = CaseRun(case, result, metrics, truth, out_dir)
        self.runs[case.name] = run
        return run

    @classmethod
    def for_output(
        cls,
        cell_path: Path | None,
        out_dir: Path,
        seed: int,
        short: bool,
        progress: Progress,
        jobs: int = 1,
        tracker: Tracker | None = None,
    ) -> Lab:
        """A lab on the cell at ``cell_path``, moved to free loopback ports (see
        ``cell_on_free_ports``)."""
        from rsi_controller.config import default_cell_path

        cell = cell_on_free_ports(load_cell(cell_path or default_cell_path()), out_dir)
        return cls(cell, seed, SHORT if short else FULL, progress, jobs, tracker)

    def entry(self, run: CaseRun, exp_dir: Path) -> dict[str, Any]:
        """The run's metrics with file names relative to the experiment's directory."""
        entry: dict[str, Any] = json.loads(json.dumps(run.metrics, default=json_default))
        entry["files"] = {
            k: os.path.relpath(run.out_dir / v, exp_dir) for k, v in entry["files"].items()
        }
        return entry


#: An orphaned worker's run gets this long to stop cleanly before the worker exits anyway.
ORPHAN_GRACE_S = 15.0


def _follow_parent(parent: int) -> None:
    """In a worker: end this process (SIGTERM: a run in progress stops cleanly) once the parent
    is gone, so killing ``rsi-controller experiment`` does not leave its runs going on."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGTERM)
        # Between runs SIGTERM ends the process; in a run the service ramps down and stops,
        # and the worker would then wait for work on a queue nobody writes to any more.
        time.sleep(ORPHAN_GRACE_S)
        os._exit(1)

    threading.Thread(target=watch, name="follow-parent", daemon=True).start()


def worker_pool(jobs: int) -> ProcessPoolExecutor:
    """``jobs`` spawned worker processes that end when this process does."""
    return ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_follow_parent,
        initargs=(os.getpid(),),
    )


def execute_case(case: Case, spec: RunSpec) -> tuple[RunResult, dict[str, Any], list[str]]:
    """One case in a worker process: its run (retried once if unusable) and its metrics, with
    the messages it would have printed (the parent prints them, above its progress bars)."""
    notes: list[str] = []
    result = run_until_usable(case, spec, notes.append)
    return result, run_metrics(case.cell, result), notes


def on_own_ports(spec: RunSpec) -> RunSpec:
    """The run on loopback ports of its own, so parallel runs cannot feed each other: the
    controller's in-memory cell keeps its variations, the emulator reads a copy of the cell
    file with the same ports."""
    cell = spec.cell
    ported = cell_on_free_ports(cell, spec.out_dir, name=f"{spec.name}.cell.yaml")
    moved = dataclasses.replace(
        cell,
        source=ported.source,
        master=dataclasses.replace(cell.master, listen_port=ported.master.listen_port),
        slave=dataclasses.replace(cell.slave, listen_port=ported.slave.listen_port),
        camera=dataclasses.replace(cell.camera, listen_port=ported.camera.listen_port),
    )
    return dataclasses.replace(spec, cell=moved)


def write_metrics(exp_dir: Path, metrics: dict[str, Any]) -> dict[str, Any]:
    (exp_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=json_default))
    return metrics


def header(lab: Lab, name: str) -> dict[str, Any]:
    return {
        "experiment": name,
        "paper": PAPER_CLAIMS[name],
        "seed": lab.seed,
        "short": lab.plan is SHORT,
        "cell": str(lab.cell.source),
    }
