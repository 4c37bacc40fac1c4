"""Cars in a row over several seeds: how much one car's closest approach to a soft limit varies
from run to run, beside how much a later car comes closer than the first.

Run from the repository root (lockstep, one run at a time; each three-car run is 334.5 s
emulated, 1.5-2.5 min of wall time on a loaded 2-core machine):

    nice -n 19 python3 benchmarks/cars_in_a_row.py [--seeds 1 2 3] [--cases today homing identify]
                                                   [--out benchmarks/results/cars_in_a_row.json]

The cases and their figures are those of ``rsi-controller experiment idle``'s cars in a row
(``cars_in_a_row`` and ``car_figures`` in ``rsi_controller/experiments/idle.py``), each seed
in its own run: the seed sets the camera's noise and the emulator's jitter, nothing else.
Saved per case and seed: the closest approach per car and joint, which later cars come closer
than the first and by how much, the slave's deviation from its start pose as each car starts,
and the feedback's part of each joint's motion at its closest approach; per case the spread:
for each car and joint the range of its closest approach over the seeds (the same car, run
again), and the largest amount by which a later car came closer than the first car of its
own run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))

from machine import machine_facts  # noqa: E402

from rsi_controller.experiments.idle import (  # noqa: E402
    WIDE_LANE_DEG,
    cars_in_a_row,
    cars_run_figures,
)
from rsi_controller.experiments.lab import Lab  # noqa: E402
from rsi_controller.experiments.scenarios import DUST_SCENARIO  # noqa: E402

REPEATS = 3
CASES = ("today", "homing", "identify")


def spread(per_seed: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Over the seeds of one case: per car and joint the range of the closest approach, and per
    joint the largest amount a later car came closer than its run's first car (deg)."""
    dist = np.array([r["min_limit_distance_deg_per_car"] for r in per_seed.values()])
    later = dist[:, :1, :] - dist[:, 1:, :]  # > 0: a later car closer than the first
    return {
        "seeds": list(per_seed),
        "min_limit_distance_range_deg_per_car": np.ptp(dist, axis=0).round(3).tolist(),
        "min_limit_distance_lowest_deg_per_car": dist.min(axis=0).round(3).tolist(),
        "later_car_closer_by_deg_largest": np.maximum(later.max(axis=(0, 1)), 0.0)
        .round(3)
        .tolist(),
        "runs_goal_met": sum(bool(r["goal_met"]) for r in per_seed.values()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks/results/cars_in_a_row.json")
    args = ap.parse_args(argv)
    load_before = os.getloadavg()
    runs: dict[str, dict[int, dict[str, Any]]] = {k: {} for k in args.cases}
    meta: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="cars-in-a-row-") as tmp:
        for seed in args.seeds:
            out = Path(tmp) / f"seed{seed}"
            with Lab.for_output(None, out, seed, False, print, 1) as lab:
                cars, cases = cars_in_a_row(lab.cell, out, REPEATS)
                meta = {
                    "task": cars.task_file.name,
                    "repeats": cars.repeats,
                    "lane_deg": WIDE_LANE_DEG,
                    "pause_s": cars.pause_s,
                    "rest_before_first_s": cars.rest_s,
                    "car_s": cars.car_s,
                    "plant": DUST_SCENARIO.name,
                }
                for key in args.cases:
                    run = lab.run(cases[key], out)
                    runs[key][seed] = {
                        **cars_run_figures(run, cars, lab.cell),
                        "wall_s": round(run.result.wall_s, 1),
                        "load_after": os.getloadavg(),
                    }
    result = {
        **meta,
        "cases": {
            k: {"label": next(iter(r.values()))["label"], "spread": spread(r), "runs": r}
            for k, r in runs.items()
        },
        "machine": machine_facts(load_before),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for key, case in result["cases"].items():
        print(f"{key}: {case['label']}")
        for seed, r in case["runs"].items():
            print(f"  seed {seed}: closest per car {r['min_limit_distance_deg_per_car']}")
            print(f"          closer than car 1: {r['closer_than_first_car_by_deg']}")
        print(f"  spread: {case['spread']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
