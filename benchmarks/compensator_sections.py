"""Where one compensator step's time goes: the parts of the step timed inside the step itself.

Run: python3 benchmarks/compensator_sections.py [--steps N] [--cpu K] [--default] [--out FILE]
                                                 [--memory M] [--evaluations E] [--misses]

Runs the binding-bounds case of ``bench_compensator.py`` (slave limits at ``BINDING_FRACTION``;
``--default``: the default task's limits) and times, in every step, each part of it: the model's
blocks, the velocity bounds, the feedback, the QP (its model set-up, the variable box, the closed
form, the active-set search, its evaluations and its dual search, the result with the feedback's
share), the limits last (clip, check) and the identifier's record.  Each part is wrapped in a
``perf_counter_ns`` pair, about 0.3 us a part: the step's total here is a little above the
benchmark's.  Prints and saves the per-step median and p99 of each part (us; wall clock: on a
shared machine the p99 includes other processes' turns, the medians are the parts' own cost),
and how many active-set evaluations the searches took.  A tree whose model has no
``constrained_blocks`` (older) is timed on its ``momentum_blocks``, for before/after runs.

``--memory`` / ``--evaluations``: the active-set search's budget (``qp_active_set.MEMORY``,
``EVALUATIONS``) for this run, to see what a larger one buys.  ``--misses``: for every search
that found nothing (the cycle went to Clarabel), whether Clarabel's optimal active set is one
the verifier accepts and how many entries it is from the nearest remembered set (one extra
evaluation in those cycles, outside the searches' timings).  Also saved: the step's own CPU
time (``bench_compensator.run_steps``; the wrappers included).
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
    # (a tree before the dual active-set search has none: its guesses' time again)
    (
        qp_active_set.ActiveSetSolver,
        "_search" if hasattr(qp_active_set.ActiveSetSolver, "_search") else "_evaluate",
        "    the dual search",
    ),
    (feedforward.MomentumQp, "_result", "  result"),
    (feedforward.MomentumQp, "min_energy", "    the feedback's share"),
    (compensator.Compensator, "_finish", "limits last"),
    (compensator, "finalize_velocity", "  clip"),
    (compensator, "check_command", "  check"),
    (identify.ModelIdentifier, "record", "identifier record"),
)


def instrument(misses: bool) -> tuple[dict[str, list[int]], list[list[tuple[str, int]]]]:
    """Wrap every part; returns per step the parts' times (ns) and what its searches did:
    ``("evaluations", n)`` (negative: found nothing after n) and, with ``misses``, for each
    search that found nothing ``("accepted", 0 or 1)`` and ``("distance", entries)`` (see the
    module docstring).  Per step, so the caller can leave out the warm-up steps."""
    per_step: dict[str, list[int]] = defaultdict(list)
    this_step: dict[str, int] = defaultdict(int)
    events: list[list[tuple[str, int]]] = []
    this_events: list[tuple[str, int]] = []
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
    remember = qp_active_set.ActiveSetSolver.remember
    counted = [0]
    # The remembered sets of the search that just failed, per solver: the next ``remember``
    # of that solver is Clarabel's optimal set of the same cycle.
    failed: dict[int, list[Any]] = {}

    def counting_evaluate(self: Any, guess: Any) -> Any:
        counted[0] += 1
        return evaluate(self, guess)

    def counting_search(self: Any, *args: Any, **kwargs: Any) -> Any:
        counted[0] = 0
        found = search(self, *args, **kwargs)
        this_events.append(("evaluations", counted[0] if found is not None else -counted[0]))
        if found is None and misses:
            failed[id(self)] = list(self._memory)
        return found

    def checking_remember(self: Any, guess: Any) -> Any:
        remembered = failed.pop(id(self), None)
        if remembered is not None:
            # Still this cycle's data: Clarabel's path writes nothing the verifier reads.
            this_events.append(("accepted", int(isinstance(evaluate(self, guess), np.ndarray))))
            flat = [*guess[0], *guess[1]]
            distances = [
                sum(a != b for a, b in zip(flat, [*g[0], *g[1]], strict=True)) for g in remembered
            ]
            this_events.append(("distance", min(distances, default=len(flat))))
        return remember(self, guess)

    def recorded_step(self: Any, *args: Any, **kwargs: Any) -> Any:
        this_step.clear()
        this_events.clear()
        command = step(self, *args, **kwargs)
        for _, _, label in PARTS:
            per_step[label].append(this_step.get(label, 0))
        events.append(list(this_events))
        return command

    qp_active_set.ActiveSetSolver._evaluate = counting_evaluate  # type: ignore[method-assign]
    qp_active_set.ActiveSetSolver.solve = counting_search  # type: ignore[method-assign]
    qp_active_set.ActiveSetSolver.remember = checking_remember  # type: ignore[method-assign]
    compensator.Compensator.step = recorded_step  # type: ignore[method-assign]
    return per_step, events


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--cpu", type=int, help="pin this process to one CPU")
    parser.add_argument("--default", action="store_true", help="the default limits")
    parser.add_argument("--memory", type=int, help="active sets remembered (MEMORY)")
    parser.add_argument("--evaluations", type=int, help="guesses a search tries (EVALUATIONS)")
    parser.add_argument(
        "--misses", action="store_true", help="what the searches that went to Clarabel missed"
    )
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
    if args.memory is not None:
        qp_active_set.MEMORY = args.memory
    if args.evaluations is not None:
        qp_active_set.EVALUATIONS = args.evaluations
    per_step, events = instrument(args.misses)
    gc.collect()
    gc.freeze()
    _, counts = run_steps(cell, model, task, steps, closed_form_first=True)
    cpu_time: Any = counts["cpu_time"]  # run_steps' annotation says float; it is a stats dict
    warmup = len(per_step["step"]) - steps  # run_steps' own warm-up steps are left out
    tally: dict[str, Counter[int]] = defaultdict(Counter)
    for step_events in events[warmup:]:
        for kind, value in step_events:
            tally[kind][value] += 1
    evaluations = tally["evaluations"]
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
        "memory": qp_active_set.MEMORY,
        "evaluations": qp_active_set.EVALUATIONS,
        "interior_point_cycles": counts["interior_point_cycles"],
        "step_cpu_time_us": cpu_time,
        "parts": parts,
        # Positive: found at that evaluation; negative: not found after that many (Clarabel).
        "active_set_evaluations": {str(k): v for k, v in sorted(evaluations.items())},
        "evaluations_per_search": (
            sum(abs(k) * v for k, v in evaluations.items()) / searches if searches else 0.0
        ),
    }
    if args.misses:
        # Of the searches that found nothing: Clarabel's optimum accepted by the verifier (1)
        # or not (0), and its distance (entries) from the nearest remembered set.
        result["missed"] = {
            key: {str(k): v for k, v in sorted(tally[key].items())}
            for key in ("accepted", "distance")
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
        f"each, {counts['interior_point_cycles']} left to Clarabel (memory {qp_active_set.MEMORY}, "
        f"evaluations {qp_active_set.EVALUATIONS}); step CPU time median "
        f"{cpu_time['median_us']:.1f} p99 {cpu_time['p99_us']:.1f} us"
    )
    if args.misses:
        print(f"  what the failed searches missed: {result['missed']}")
    print(f"  saved {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
