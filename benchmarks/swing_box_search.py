"""How much the swing bound depends on its search over the slave's poses.

Run from the repository root:

    python3 benchmarks/swing_box_search.py [--out benchmarks/results/swing_box_search.json]

``swing_bound.py``'s input box is the largest momentum and rate the slave's boxes give over its
poses; that maximum is searched (sampled poses, the best few refined by a local search), not
proven, so a search that missed a worse pose would make the bound too low.  This runs the
search of ``swing_bound.py`` (2000 poses, 8 refined, seed 0) beside two others (another seed;
8000 poses, 16 refined) on the tight case (boxes x 0.3) and solves the first 3 s's program
with each box: how far the box and the bound move.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from swing_program import (
    ROOT,
    initial_state,
    linearise,
    minimum_integral,
    momentum_box,
    tight_case_plant,
)

#: (poses sampled, refined, seed): swing_bound.py's own search first.
SEARCHES = ((2000, 8, 0), (2000, 8, 1), (8000, 16, 2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/swing_box_search.json")
    args = ap.parse_args()
    cell, _, plant = tight_case_plant()
    lin = linearise(plant)
    limits = cell.limits.slave
    velocity = np.asarray(limits.velocity) * 0.3
    acceleration = np.asarray(limits.acceleration) * 0.3
    lower, upper = np.asarray(limits.lower), np.asarray(limits.upper)
    # The same growing box as swing_bound.py's: a row per 12 ms until the last joint's ramp ends.
    ramp_end = float(np.max(velocity / acceleration))
    times = np.concatenate([np.arange(0.0, ramp_end, 0.012), [ramp_end]])
    z0 = initial_state(lin, np.array([0.02, -0.015, 0.0]), np.radians([0.0, 0.0, 0.3]))
    searches = []
    for samples, refine, seed in SEARCHES:
        t0 = time.perf_counter()
        box, _ = momentum_box(
            plant, np.asarray(cell.slave.start_pose), velocity, acceleration, lower, upper,
            samples=samples, refine=refine, seed=seed, times_s=times,
        )  # fmt: skip
        search_s = time.perf_counter() - t0
        bound = minimum_integral(lin, z0, box, 3.0, 0.012, "xy")
        searches.append(
            {
                "samples": samples,
                "refine": refine,
                "seed": seed,
                "search_s": round(search_s, 1),
                "momentum_xy_N_s": round(float(box.momentum_xy[-1]), 2),
                "momentum_xy_series_N_s": box.momentum_xy.round(3).tolist(),
                "momentum_yaw_N_m_s": round(float(box.momentum[-1, 5]), 2),
                "rate_xy_N": round(box.rate_xy, 1),
                "rate_yaw_N_m": round(float(box.rate[5]), 1),
                "bound_xy_first_3_s_mm2_s": round(bound.integral, 3),
                "status": bound.status,
            }
        )
        s = searches[-1]
        print(
            f"{samples} poses, {refine} refined, seed {seed}: |u_xy| <= {s['momentum_xy_N_s']} "
            f"N s, |u'_xy| <= {s['rate_xy_N']} N; bound {s['bound_xy_first_3_s_mm2_s']} mm^2 s "
            f"({s['status']}; search {search_s:.0f} s)"
        )
    series = np.array([s["momentum_xy_series_N_s"] for s in searches])
    out = {
        "benchmark": "swing_box_search",
        "command": " ".join(["python3", *sys.argv]),
        "loadavg": os.getloadavg(),
        "searches": searches,
        # Across the searches: the growing box's largest relative spread at any time, and the
        # bound's.
        "momentum_xy_spread": float(
            ((series.max(0) - series.min(0)) / series.max(0).clip(1e-9)).max()
        ),
        "bound_spread_mm2_s": round(
            max(s["bound_xy_first_3_s_mm2_s"] for s in searches)
            - min(s["bound_xy_first_3_s_mm2_s"] for s in searches),
            3,
        ),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(
        f"growing box spread {out['momentum_xy_spread']:.2%}, bound spread "
        f"{out['bound_spread_mm2_s']} mm^2 s -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
