"""What re-planning the preview costs the reply path: no planner, a planning thread, a process.

Run: python3 benchmarks/bench_replan.py [--seconds S] [--rounds R] [--out FILE]

One compensator (the cell's slave with its boxes x 0.3, feedforward, preview re-planned) steps
through the default car-dusting task from the end of its rest, one step every 12 ms of wall
time, as the slave's packets would come; the slave is integrated from its own commands. After
each step, as the service does after the slave's reply (``service/replan.py``), the re-planner
installs a plan that came back and asks for the next every 0.25 s of task time. The planner is
either absent ("none": the per-cycle QP alone), a thread of this process running the same
planning function ("thread"), or the planning process (``PlanWorker``, "process"). The modes
alternate in rounds of ``--seconds`` so that all see the same machine; the GIL switch interval
is the service's (0.5 ms). Reported per mode (us): the step's wall time (median, p90, p99,
p99.9, max), its CPU time (the thread's clock), the difference (the time the step did not run:
preempted, or waiting for the GIL a planning thread holds), the plans installed, late and their
compute time. Results go to benchmarks/results/replan.json with the load average before and after.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine_facts
from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.preview import ReplanRequest, preview_tracker
from rsi_controller.dynamics import CellModel
from rsi_controller.experiments.dusting import with_tight_slave_boxes
from rsi_controller.service.realtime import SWITCH_INTERVAL_S
from rsi_controller.service.replan import Answer, PlanWorker, Replanner, plan_from
from rsi_controller.task_file import load_task

MODES = ("none", "thread", "process")


class ThreadWorker:
    """The planning function in a thread of this process (what the service does not do)."""

    def __init__(self, cell: Any, task: Any) -> None:
        self._cell, self._task = cell, task
        self._model = CellModel(cell.model, gravity=True)
        self._request: ReplanRequest | None = None
        self._answer: Answer | None = None
        self._wake = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._serve, name="planner", daemon=True)
        self._thread.start()
        self.alive = True

    def _serve(self) -> None:
        while True:
            with self._wake:
                while self._request is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                request, self._request = self._request, None
            assert request is not None
            answer = plan_from(self._cell, self._task, self._model, request)
            with self._wake:
                self._answer = answer

    def submit(self, request: ReplanRequest) -> None:
        with self._wake:
            self._request = request
            self._wake.notify()

    def answer(self) -> Answer | None:
        with self._wake:
            answer, self._answer = self._answer, None
        return answer

    def close(self) -> None:
        with self._wake:
            self._closed = True
            self._wake.notify()
        self._thread.join(timeout=5.0)


def stats(samples_s: list[float]) -> dict[str, float]:
    us = np.asarray(samples_s) * 1e6
    return {
        "n": int(us.size),
        "p50": round(float(np.median(us)), 1),
        "p90": round(float(np.percentile(us, 90)), 1),
        "p99": round(float(np.percentile(us, 99)), 1),
        "p999": round(float(np.percentile(us, 99.9)), 1),
        "max": round(float(us.max()), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="wall seconds per mode and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/replan.json"))
    args = ap.parse_args()
    load_before = os.getloadavg()
    base = load_cell(default_cell_path())
    cell = with_tight_slave_boxes(base)
    cell = dataclasses.replace(
        cell,
        controller=dataclasses.replace(
            cell.controller,
            mode="ff",
            identification=dataclasses.replace(cell.controller.identification, enabled=False),
        ),
        preview=dataclasses.replace(cell.preview, enabled=True, replan=True),
    )
    task = load_task(cell.task.file, cell.task.rest_s, cell.limits.master)
    dt = cell.slave.cycle_s
    model = CellModel(cell.model, gravity=True)
    workers: dict[str, Any] = {
        "thread": ThreadWorker(cell, task),
        "process": PlanWorker(cell, task),
    }
    time.sleep(5.0)  # the planning process imports its model
    steps: dict[str, list[float]] = {m: [] for m in MODES}
    cpu: dict[str, list[float]] = {m: [] for m in MODES}
    planners: dict[str, list[dict[str, Any]]] = {m: [] for m in MODES if m != "none"}
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.disable()
    try:
        for _ in range(args.rounds):
            for mode in MODES:
                comp = Compensator(cell, model)
                comp.preview = preview_tracker(cell, task, model)
                q = np.array(cell.slave.start_pose, float)
                comp.reset(q)
                qd = np.zeros(6)
                rp = Replanner(workers[mode], 0.25, 0.25) if mode != "none" else None
                cycles = math.floor(args.seconds / dt)
                t_task = task.rest_s - 0.5
                next_tick = time.perf_counter()
                for _k in range(cycles):
                    next_tick += dt
                    q_m, qd_m, _ = task.sample(t_task)
                    w0, c0 = time.perf_counter(), time.thread_time()
                    cmd = comp.step(SlaveInputs(q_m, qd_m, q, qd, None, task_t_s=t_task), dt)
                    c1, w1 = time.thread_time(), time.perf_counter()
                    steps[mode].append(w1 - w0)
                    cpu[mode].append(c1 - c0)
                    q, qd = q + cmd.increment, cmd.qd
                    if rp is not None:
                        plan = rp.take(t_task)
                        if plan is not None:
                            comp.install_plan(plan)
                        if rp.due(t_task):
                            request = comp.replan_request(t_task + dt, q, qd)
                            assert request is not None
                            rp.ask(request, t_task)
                    t_task = min(t_task + dt, task.duration_s)
                    pause = next_tick - time.perf_counter()
                    if pause > 0:
                        time.sleep(pause)
                if rp is not None:
                    # The last request's answer, so the next round starts with an idle planner.
                    deadline = time.perf_counter() + 2.0
                    while rp.waiting and time.perf_counter() < deadline:
                        rp.take(t_task)
                        time.sleep(0.005)
                    planners[mode].append(rp.summary())
                gc.collect()
    finally:
        gc.enable()
        sys.setswitchinterval(old_switch)
        for w in workers.values():
            w.close()
    out = {
        "what": "compensator step (tight boxes, ff, preview re-planned) every 12 ms",
        "command": "python3 benchmarks/bench_replan.py "
        + f"--seconds {args.seconds:g} --rounds {args.rounds}",
        "step_wall_us": {m: stats(v) for m, v in steps.items()},
        "step_cpu_us": {m: stats(v) for m, v in cpu.items()},
        # Wall minus CPU: the time the step was not running (preempted, or waiting for the GIL).
        "step_wait_us": {
            m: stats([w - c for w, c in zip(steps[m], cpu[m], strict=True)]) for m in MODES
        },
        "planner": planners,
        "machine": machine_facts(load_before),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    for m in MODES:
        w, c, x = out["step_wall_us"][m], out["step_cpu_us"][m], out["step_wait_us"][m]
        print(
            f"{m:8s} step wall p50 {w['p50']:8.1f} p99 {w['p99']:8.1f} p99.9 {w['p999']:8.1f} "
            f"max {w['max']:8.1f} us | cpu p50 {c['p50']:7.1f} p99 {c['p99']:7.1f} us | "
            f"not running p99 {x['p99']:8.1f} max {x['max']:8.1f} us"
        )
    for m, rounds in planners.items():
        print(m, [{k: r[k] for k in ("installed", "late", "compute_ms_p50")} for r in rounds])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
