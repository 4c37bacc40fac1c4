"""Where one compensator step's time goes: the parts of the step timed inside the step itself.

Run: python3 benchmarks/compensator_sections.py [--steps N] [--cpu K] [--default] [--out FILE]

Runs the binding-bounds case of ``bench_compensator.py`` (slave limits at ``BINDING_FRACTION``;
``--default``: the default task's limits) and times, in every step, each part of it: the model's
blocks, the velocity bounds, the feedback, the QP (its model set-up, the variable box, the closed
form, the active-set search and its evaluations, the result with the feedback's share), the
limits last (clip, check) and the identifier's record.  Each part is wrapped in a
``perf_counter_ns`` pair, about 0.3 us a part: the step's total here is a little above the
benchmark's.  Prints and saves the per-step median and p99 of each part (us; wall clock: on a
shared machine the p99 includes other processes' turns, the medians are the parts' own cost),
and how many active-set evaluations the searches took.  A tree whose model has no
``constrained_blocks`` (older) is timed on its ``momentum_blocks``, for before/after runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import gc
import json
import os
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_compensator import binding_bounds_cell, run_steps

from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.control import compensator, feedback, feedforward, identify, qp_active_set
from rsi_controller.dynamics import CellModel
from rsi_controller.task_file import load_task

#: (owner, attribute, label): the parts timed, indented under the part that calls them.
PARTS: tuple[tuple[Any, str, str], ...] = (
    (compensator.Compensator, "step", "step"),
    (
        CellModel,
        "constrained_blocks" if hasattr(CellModel, "constrained_blocks") else "momentum_blocks",
        "model blocks",
    ),
    (compensator, "velocity_bounds", "velocity bounds"),
    (feedback.PassivityFeedback, "step", "feedback"),
    (feedforward.MomentumQp, "solve", "QP"),
    (feedforward.MomentumQp, "set_model", "  model set-up"),
    (feedforward.MomentumQp, "_variable_box", "  variable box"),
    (feedforward.MomentumQp, "_closed_form", "  closed form"),
    (qp_active_set.ActiveSetSolver, "solve", "  active-set search"),
    (qp_active_set.ActiveSetSolver, "_evaluate", "    its evaluations"),
    (feedforward.MomentumQp, "_result", "  result"),
    (feedforward.MomentumQp, "min_energy", "    the feedback's share"),
    (compensator.Compensator, "_finish", "limits last"),
    (compensator, "finalize_velocity", "  clip"),
    (compensator, "check_command", "  check"),
    (identify.ModelIdentifier, "record", "identifier record"),
)


def instrument() -> tuple[dict[str, list[int]], Counter[int]]:
    """Wrap every part; returns the per-step times (ns) and the evaluations-per-search counts."""
    per_step: dict[str, list[int]] = defaultdict(list)
    this_step: dict[str, int] = defaultdict(int)
    evaluations = Counter[int]()
    clock = time.perf_counter_ns

    def timed(label: str, call: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(call)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            start = clock()
            try:
                return call(*args, **kwargs)
            finally:
                this_step[label] += clock() - start

        return wrapper

    for owner, name, label in PARTS:
        setattr(owner, name, timed(label, getattr(owner, name)))

    step = compensator.Compensator.step
    evaluate = qp_active_set.ActiveSetSolver._evaluate
    search = qp_active_set.ActiveSetSolver.solve
    counted = [0]

    def counting_evaluate(self: Any, guess: Any) -> Any:
        counted[0] += 1
        return evaluate(self, guess)

    def counting_search(self: Any, *args: Any, **kwargs: Any) -> Any:
        counted[0] = 0
        found = search(self, *args, **kwargs)
        evaluations[counted[0] if found is not None else -counted[0]] += 1
        return found

    def recorded_step(self: Any, *args: Any, **kwargs: Any) -> Any:
        this_step.clear()
        command = step(self, *args, **kwargs)
        for _, _, label in PARTS:
            per_step[label].append(this_step.get(label, 0))
        return command

    qp_active_set.ActiveSetSolver._evaluate = counting_evaluate  # type: ignore[method-assign]
    qp_active_set.ActiveSetSolver.solve = counting_search  # type: ignore[method-assign]
    compensator.Compensator.step = recorded_step  # type: ignore[method-assign]
    return per_step, evaluations


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--cpu", type=int, help="pin this process to one CPU")
    parser.add_argument("--default", action="store_true", help="the default limits")
    parser.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "compensator_sections.json")
    )
    args = parser.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    cell = load_cell(default_cell_path())
    cell = dataclasses.replace(cell, controller=dataclasses.replace(cell.controller, mode="ff+fb"))
    if not args.default:
        cell = binding_bounds_cell(cell)
    model = CellModel(cell.model)
    task = load_task(cell.task.file, cell.task.rest_s, cell.limits.master)
    steps = min(args.steps, int(task.motion_s / cell.slave.cycle_s))
    per_step, evaluations = instrument()
    gc.collect()
    gc.freeze()
    _, counts = run_steps(cell, model, task, steps, closed_form_first=True)
    warmup = len(per_step["step"]) - steps  # run_steps' own warm-up steps are left out
    parts = {}
    for _, _, label in PARTS:
        us = np.asarray(per_step[label][warmup:]) / 1000.0
        parts[label.strip()] = {
            "median_us": float(np.median(us)),
            "p99_us": float(np.percentile(us, 99)),
        }
    searches = sum(evaluations.values())
    result = {
        "command": " ".join([sys.executable, *sys.argv]),
        "when_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "loadavg": os.getloadavg(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "case": "default limits" if args.default else "binding bounds",
        "steps": steps,
        "interior_point_cycles": counts["interior_point_cycles"],
        "parts": parts,
        # Positive: found at that evaluation; negative: not found after that many (Clarabel).
        "active_set_evaluations": {str(k): v for k, v in sorted(evaluations.items())},
        "evaluations_per_search": (
            sum(abs(k) * v for k, v in evaluations.items()) / searches if searches else 0.0
        ),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"compensator step, {result['case']}, {steps} steps; load {os.getloadavg()[0]:.2f}, "
        f"CPUs {result['affinity']}; per step (us, wall clock, each part's wrapper included):"
    )
    for _, _, label in PARTS:
        p = parts[label.strip()]
        print(f"  {label:<26s} median {p['median_us']:7.1f}  p99 {p['p99_us']:7.1f}")
    print(
        f"  active-set searches {searches}, {result['evaluations_per_search']:.2f} evaluations "
        f"each, {counts['interior_point_cycles']} left to Clarabel; saved {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
