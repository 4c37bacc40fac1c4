"""Time one compensator step (model blocks + QP + feedback + limits) on the real model.

Run: python3 benchmarks/bench_compensator.py [--steps N] [--cpu K] [--out FILE]
     (on a busy machine: chrt -f 50 python3 benchmarks/bench_compensator.py, the service's
     SCHED_FIFO set-up; the scheduling policy is recorded with the results)

The compensator runs the cell's controller (mode ff+fb, decoupled, combine qp by default) along
the default car-dusting task from the end of its rest, one 12 ms slave cycle per step, with a
camera estimate of a small sway about the rest position that changes every 80 ms (held in
between, as the service does).  The slave state is integrated from the commands, so the steps see the same
bounds and active sets as a real run.  Reported per step (us): median, p90, p99, p99.9, max.

In the same run, to put the numbers in context (same process, same CPU placement):
* ``momentum_blocks`` alone (the Pinocchio part of a step);
* a bare ``numpy.linalg.solve`` of a 7 x 7 system (the floor of any numpy call sequence);
* the step with ``closed_form_first=False``: Clarabel's interior point method every cycle;
* the binding-bounds case: the same task with the slave's velocity and acceleration limits at
  ``BINDING_FRACTION`` of the arm's, so a bound binds (and momentum is left unmet) in nearly every
  cycle: the solver runs for real, not the unbounded closed form; and the same case with the
  active-set shortcut off (Clarabel in every cycle the closed form does not take: its baseline);
* one Clarabel data update + solve against building a new solver for the same QP (why the
  solver is built once).

Targets (issue 3): median <= 150 us, p99 <= 400 us.  The garbage collector is frozen after set-up
and left enabled, as in the service.  Results go to benchmarks/results/compensator.json with the
command line, machine, load and library versions.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import clarabel
import pinocchio as pin

from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.estimator import PlatformEstimate
from rsi_controller.control.feedforward import MomentumQp
from rsi_controller.control.limits import LimitArrays, velocity_bounds
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CONSTRAINED_ROWS, CellModel
from rsi_controller.task_file import load_task

TARGET_MEDIAN_US = 150.0
TARGET_P99_US = 400.0
#: Slave velocity and acceleration limits scaled to this in the binding-bounds case.
BINDING_FRACTION = 0.02


def binding_bounds_cell(cell: CellConfig) -> CellConfig:
    """The cell with the slave's velocity and acceleration limits at ``BINDING_FRACTION``."""
    sl = cell.limits.slave
    slave = dataclasses.replace(
        sl,
        velocity=tuple(v * BINDING_FRACTION for v in sl.velocity),
        acceleration=tuple(a * BINDING_FRACTION for a in sl.acceleration),
    )
    return dataclasses.replace(cell, limits=dataclasses.replace(cell.limits, slave=slave))


def stats(samples_s: list[float] | np.ndarray) -> dict[str, float]:
    us = np.asarray(samples_s) * 1e6
    return {
        "median_us": float(np.median(us)),
        "p90_us": float(np.percentile(us, 90)),
        "p99_us": float(np.percentile(us, 99)),
        "p999_us": float(np.percentile(us, 99.9)),
        "max_us": float(us.max()),
        "n": int(us.size),
    }


def run_steps(
    cell: CellConfig,
    model: CellModel,
    task: MasterTask,
    steps: int,
    closed_form_first: bool,
    active_set: bool = True,
) -> tuple[dict[str, float], dict[str, float]]:
    comp = Compensator(cell, model, closed_form_first=closed_form_first)
    comp.qp.active_set = active_set
    dt = cell.slave.cycle_s
    q_slave = np.array(cell.slave.start_pose)
    qd_slave = np.zeros(6)
    comp.reset(q_slave)
    t0 = task.rest_s
    samples = np.empty(steps)
    cpu_samples = np.empty(steps)
    ipm = fallback = saturated = 0
    estimate = None
    warmup = 200
    for k in range(-warmup, steps):
        t = t0 + max(k, 0) * dt
        if estimate is None or k % 7 == 0:  # a new camera frame about every 80 ms
            # A sway about the rest position (2 mm at the 3.5 s period, 0.05 deg of yaw at 2 s)
            # that starts with the feedback: its integral, the feedback momentum, has zero mean.
            s = (k + warmup) * dt
            sway = np.array(
                [
                    0.002 * 1.8 * math.cos(1.8 * s),
                    0.002 * 1.8 * math.sin(1.8 * s),
                    0.0009 * 3.1 * math.cos(3.1 * s),
                ]
            )
            estimate = PlatformEstimate(
                valid=True, velocity=sway, position=np.zeros(3), rotation=np.eye(3), age_s=0.06
            )
        q_m, qd_m, _ = task.sample(t)
        inputs = SlaveInputs(
            q_master=q_m, qd_master=qd_m, q_slave=q_slave, qd_slave_prev=qd_slave, platform=estimate
        )
        start, cpu_start = time.perf_counter(), time.thread_time()
        cmd = comp.step(inputs, dt)
        elapsed = time.perf_counter() - start
        cpu = time.thread_time() - cpu_start
        q_slave = q_slave + cmd.increment
        qd_slave = cmd.qd
        if k >= 0:
            samples[k] = elapsed
            cpu_samples[k] = cpu
            d = cmd.diagnostics
            ipm += d.iterations > 0
            fallback += d.fallback
            saturated += d.saturated
    counts = {
        "interior_point_cycles": ipm,
        "fallback_cycles": fallback,
        "saturated_cycles": saturated,
        # The step's own CPU time (CLOCK_THREAD_CPUTIME_ID): what the step costs without the
        # time other processes on a shared machine took from it.
        "cpu_time": stats(cpu_samples),
    }
    return stats(samples), counts


def _scheduler() -> str:
    """The process's scheduling policy: the service may run SCHED_FIFO (service.realtime)."""
    policy = os.sched_getscheduler(0)
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
    prio = os.sched_getparam(0).sched_priority
    return f"{names.get(policy, str(policy))} priority {prio}"


def time_calls(call: Callable[[], object], n: int) -> dict[str, float]:
    for _ in range(200):
        call()
    samples = np.empty(n)
    for i in range(n):
        start = time.perf_counter()
        call()
        samples[i] = time.perf_counter() - start
    return stats(samples)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--cpu", type=int, help="pin this process to one CPU")
    parser.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "compensator.json")
    )
    args = parser.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    cell = load_cell(default_cell_path())
    cell = dataclasses.replace(cell, controller=dataclasses.replace(cell.controller, mode="ff+fb"))
    model = CellModel(cell.model)
    task = load_task(cell.task.file, cell.task.rest_s, cell.limits.master)
    steps = min(args.steps, int(task.motion_s / cell.slave.cycle_s))
    gc.collect()
    gc.freeze()

    step, counts = run_steps(cell, model, task, steps, closed_form_first=True)
    step_ipm, counts_ipm = run_steps(cell, model, task, steps, closed_form_first=False)
    step_bind, counts_bind = run_steps(
        binding_bounds_cell(cell), model, task, steps, closed_form_first=True
    )
    step_bind_ipm, counts_bind_ipm = run_steps(
        binding_bounds_cell(cell), model, task, steps, closed_form_first=True, active_set=False
    )

    q = model.neutral_q(np.array(cell.master.start_pose), np.array(cell.slave.start_pose))
    blocks_only = time_calls(lambda: model.momentum_blocks(q), steps)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(7, 7)) + 7 * np.eye(7)
    rhs = rng.normal(size=7)
    numpy_solve = time_calls(lambda: np.linalg.solve(a, rhs), steps)

    # Clarabel: update + solve of one bounded QP against a fresh solver for the same data.
    blocks = model.momentum_blocks(q)
    rows = list(CONSTRAINED_ROWS)
    qp = MomentumQp(
        "decoupled",
        cell.controller.slack_weight,
        cell.controller.rotation_weight,
        closed_form_first=False,
    )
    lim = LimitArrays.from_limits(cell.limits.slave)
    bounds = velocity_bounds(np.array(cell.slave.start_pose), np.zeros(6), lim, cell.slave.cycle_s)
    target = np.array([40.0, -20.0, 30.0])  # beyond one cycle's reach: bounds active
    update_solve = time_calls(
        lambda: qp.solve(blocks.M_r2, blocks.M_pr2[rows], target, bounds), 1000
    )

    def rebuild() -> None:
        qp._new_solver().solve()  # the same QP data, a new solver object

    rebuild_solve = time_calls(rebuild, 1000)

    result = {
        "command": " ".join([sys.executable, *sys.argv]),
        "when_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {
            "cpus": os.cpu_count(),
            "affinity": sorted(os.sched_getaffinity(0)),
            "scheduler": _scheduler(),
            "loadavg": os.getloadavg(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "pinocchio": pin.__version__,
            "clarabel": clarabel.__version__,
        },
        "controller": dataclasses.asdict(cell.controller),
        "task": str(cell.task.file),
        "steps": steps,
        "compensator_step": {**step, **counts},
        "compensator_step_clarabel_every_cycle": {**step_ipm, **counts_ipm},
        "compensator_step_binding_bounds": {
            **step_bind,
            **counts_bind,
            "slave_limit_fraction": BINDING_FRACTION,
        },
        "compensator_step_binding_bounds_without_active_set": {**step_bind_ipm, **counts_bind_ipm},
        "baseline_momentum_blocks": blocks_only,
        "baseline_numpy_solve_7x7": numpy_solve,
        "clarabel_update_and_solve_bounded": update_solve,
        "clarabel_rebuild_and_solve_bounded": rebuild_solve,
        "targets": {"median_us": TARGET_MEDIAN_US, "p99_us": TARGET_P99_US},
        "meets_targets": all(
            s["median_us"] <= TARGET_MEDIAN_US and s["p99_us"] <= TARGET_P99_US
            for s in (step, step_bind)
        ),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    def line(name: str, s: dict[str, float]) -> str:
        return (
            f"  {name:<44s} median {s['median_us']:7.1f}  p99 {s['p99_us']:7.1f}  "
            f"p99.9 {s['p999_us']:7.1f}  max {s['max_us']:8.1f} us"
        )

    print(
        f"compensator step over {steps} cycles of the car-dusting task "
        f"(mode {cell.controller.mode}, {cell.controller.variant}, combine "
        f"{cell.controller.combine}); load {os.getloadavg()[0]:.2f}, "
        f"CPUs {sorted(os.sched_getaffinity(0))}, {_scheduler()}"
    )
    print(
        line("step (closed form when no bound binds)", step)
        + f"  [{counts['interior_point_cycles']} IPM cycles]"
    )
    print(
        line("step, Clarabel every cycle", step_ipm)
        + f"  [{counts_ipm['interior_point_cycles']} IPM cycles]"
    )
    print(
        line(f"binding-bounds step (slave limits {BINDING_FRACTION:.0%})", step_bind)
        + f"  [{counts_bind['interior_point_cycles']} IPM cycles, "
        f"{counts_bind['saturated_cycles']} saturated]"
    )
    print(line("binding-bounds step, its CPU time", counts_bind["cpu_time"]))
    print(
        line("binding-bounds step, active set off", step_bind_ipm)
        + f"  [{counts_bind_ipm['interior_point_cycles']} IPM cycles]"
    )
    print(line("binding-bounds, active set off, CPU time", counts_bind_ipm["cpu_time"]))
    print(line("step (closed form ...), its CPU time", counts["cpu_time"]))
    print(line("baseline: momentum_blocks", blocks_only))
    print(line("baseline: numpy.linalg.solve 7x7", numpy_solve))
    print(line("Clarabel update + solve (bounds active)", update_solve))
    print(line("Clarabel rebuild + solve (same QP)", rebuild_solve))
    verdict = "meets" if result["meets_targets"] else "MISSES"
    print(
        f"  {verdict} the targets (median <= {TARGET_MEDIAN_US:.0f} us, p99 <= "
        f"{TARGET_P99_US:.0f} us); saved {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
