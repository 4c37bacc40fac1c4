"""What online identification costs a compensator step: today's step against the identifying one.

Run: python3 benchmarks/bench_identify.py [--steps N] [--out FILE]

Both compensators run the cell's controller (ff+fb, decoupled, joint QP) along the default
car-dusting task from the end of its rest, one 12 ms slave cycle per step, fed the same camera
estimate (a small sway sampled every 80 ms, arriving 60 ms late, held in between); the slave is
integrated from each one's own commands. The identifying one has ``controller.identification``
on. Reported per step (us): median, p90, p99, p99.9, max, for all steps and for the steps that
took a new camera frame (where the identifier works: one regressor evaluation and one filter
step), interleaved in one process so that both see the same machine. Results go to
benchmarks/results/identify.json with the load average before and after.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine_facts
from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.estimator import PlatformEstimate
from rsi_controller.task_file import load_task


def stats(samples_s: list[float]) -> dict[str, float]:
    us = np.asarray(samples_s) * 1e6
    return {
        "n": int(us.size),
        "median": round(float(np.median(us)), 1),
        "p90": round(float(np.percentile(us, 90)), 1),
        "p99": round(float(np.percentile(us, 99)), 1),
        "p99.9": round(float(np.percentile(us, 99.9)), 1),
        "max": round(float(us.max()), 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "identify.json"))
    args = ap.parse_args()
    load_before = os.getloadavg()
    cell = load_cell(default_cell_path())
    ident = dataclasses.replace(cell.controller.identification, enabled=True)
    ident_cell = dataclasses.replace(
        cell, controller=dataclasses.replace(cell.controller, identification=ident)
    )
    comps = {"today": Compensator(cell), "identify": Compensator(ident_cell)}
    task = load_task(cell.task.file, cell.task.rest_s, cell.limits.master)
    dt = cell.slave.cycle_s
    q0 = np.asarray(cell.slave.start_pose, dtype=float)
    state = {k: [q0.copy(), np.zeros(6)] for k in comps}
    for c in comps.values():
        c.reset(q0)
    times: dict[str, list[float]] = {k: [] for k in comps}
    frame_times: dict[str, list[float]] = {k: [] for k in comps}
    rng = np.random.default_rng(1)
    frame, arrival = 0, -1.0
    gc.freeze()
    for k in range(args.steps):
        t = cell.task.rest_s + k * dt
        new_frame = t - arrival >= cell.camera.period_s
        if new_frame:
            frame, arrival = frame + 1, t
        capture = arrival - cell.camera.latency_s
        sway = 1e-4 * np.array([math.sin(capture / 0.55), math.cos(capture / 0.55), 0.0])
        yaw = 1e-4 * math.sin(capture / 0.32) + rng.normal(0.0, 2e-4)
        c, s = math.cos(yaw), math.sin(yaw)
        est = PlatformEstimate(
            valid=True,
            velocity=np.zeros(3),
            position=sway + rng.normal(0.0, 3e-4, 3),
            rotation=np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
            age_s=t - arrival,
            frame_count=frame,
            frame_dt_s=cell.camera.period_s,
        )
        q_m, qd_m, _ = task.sample(t)
        for name, comp in comps.items():
            q_s, qd_s = state[name]
            t0 = time.perf_counter()
            cmd = comp.step(SlaveInputs(q_m, qd_m, q_s, qd_s, est, 1.0), dt)
            elapsed = time.perf_counter() - t0
            times[name].append(elapsed)
            if new_frame:
                frame_times[name].append(elapsed)
            state[name] = [q_s + cmd.increment, cmd.qd]
    ident_comp = comps["identify"].identifier
    results = {
        "command": " ".join(sys.argv),
        "steps": args.steps,
        "all_steps_us": {k: stats(v) for k, v in times.items()},
        "frame_steps_us": {k: stats(v) for k, v in frame_times.items()},
        "identifier": ident_comp.summary() if ident_comp is not None else None,
        "machine": machine_facts(load_before),
    }
    for kind in ("all_steps_us", "frame_steps_us"):
        for name, st in results[kind].items():
            print(f"{kind:15} {name:9} " + "  ".join(f"{k} {v}" for k, v in st.items()))
    print(f"load average before {load_before}, after {os.getloadavg()}")
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
