"""Where the sway before the master moves comes from, on the preview experiment's calm case.

Run from the repository root:

    python3 benchmarks/calm_floor.py [--seconds 3.5] [--seed 1]
                                     [--out benchmarks/results/calm_floor.json]

The case is ``rsi-controller experiment preview``'s ``qp_tight_calm``: the ``model_error``
plant with no initial swing, the slave's boxes x 0.3, feedforward + feedback in the joint QP,
the master resting for the first 3 s of the task. Its ``floor_calm`` is the whole 35 s run's
RMS if the platform stood still from the master's start on: the sum of |x, y|^2 over the first
3 s divided by the run's cycles. Each variant below is one lockstep run of the first
``--seconds`` (the same seed, so the same camera noise where there is noise), and the floor is
computed the same way (over the 35 s run's cycles):

* ``as_experiment``: the case as the experiment runs it (camera noise 0.3 mm, 0.2 mrad);
* ``camera_without_noise``: the same camera with no noise;
* ``camera_noise_third``: a third of the noise (0.1 mm, 0.067 mrad);
* ``rest_gain_0.2``: the noise as in the experiment, the feedback at 0.2 of its gain while the
  master rests and the camera sees nothing above its noise (``controller.feedback_rest_gain``,
  ``control/rest.py``; off in the experiment);
* ``no_slave_control``: the controller commands nothing (the plant's own start and the
  slave's start pose alone), with the noise.

Printed and saved per variant: the floor, the RMS and peak over the first 3 s, the slave's
joint travel over them and when the platform first moved by more than 1 um.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

#: The preview experiment's whole run (s), over whose cycles its floor is counted.
RUN_S = 35.0


def main() -> int:
    from rsi_controller.experiments.dusting import tight_limits_setup
    from rsi_controller.experiments.lab import Case, Lab, with_controller
    from rsi_controller.experiments.paper import KD_FAST

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.5, help="emulated seconds per run")
    ap.add_argument("--seed", type=int, default=1, help="emulator seed (the experiment's: 1)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/calm_floor.json")
    args = ap.parse_args()
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="calm_floor_") as tmp:
        out_dir = Path(tmp)
        with Lab.for_output(None, out_dir, seed=args.seed, short=False, progress=print) as lab:
            cell, _, plant = tight_limits_setup(lab)
            calm = {k: v for k, v in plant.items() if k != "initial"}
            qp = with_controller(cell, mode="ff+fb", combine="qp", kd=KD_FAST)
            still = with_controller(cell, mode="none")
            rest = cell.task.rest_s
            variants = {
                "as_experiment": (qp, calm),
                "camera_without_noise": (
                    qp,
                    dict(calm, camera={"noise_mm": 0.0, "noise_mrad": 0.0}),
                ),
                "camera_noise_third": (
                    qp,
                    dict(calm, camera={"noise_mm": 0.1, "noise_mrad": 0.2 / 3}),
                ),
                "rest_gain_0.2": (with_controller(qp, feedback_rest_gain=0.2), calm),
                "no_slave_control": (still, calm),
            }
            for name, (variant_cell, scenario) in variants.items():
                run = lab.run(Case(name, name, variant_cell, args.seconds, scenario), out_dir)
                results[name] = _floor(run.truth, rest, cell.slave.cycle_s)
                r = results[name]
                print(
                    f"{name:>22}: floor {r['floor_xy_mm']:.3g} mm, RMS over [0, {rest:g} s] "
                    f"{r['rms_xy_mm']:.3g} mm (peak {r['peak_xy_mm']:.3g}), slave travel "
                    f"{r['slave_travel_deg']} deg"
                )
    out = {
        "benchmark": "calm_floor",
        "command": "python3 benchmarks/calm_floor.py " + " ".join(sys.argv[1:]),
        "python": platform.python_version(),
        "seed": args.seed,
        "seconds": args.seconds,
        "rest_s": rest,
        "run_s_counted": RUN_S,
        "variants": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"-> {args.out}")
    return 0


def _floor(truth: Any, rest_s: float, cycle_s: float) -> dict[str, Any]:
    early = truth.t < rest_s
    xy = truth.xy_mm[early]
    yaw = truth.yaw[early] * 1e3
    cycles = RUN_S / cycle_s
    moved = np.flatnonzero(np.hypot(*(truth.xyz[early, :2] - truth.xyz[0, :2]).T) > 1e-6)
    return {
        "floor_xy_mm": _sig(np.sqrt(np.sum(xy**2) / cycles)),
        "floor_yaw_mrad": _sig(np.sqrt(np.sum(yaw**2) / cycles)),
        "rms_xy_mm": _sig(np.sqrt(np.mean(xy**2))),
        "peak_xy_mm": _sig(xy.max()),
        "slave_travel_deg": np.degrees(np.ptp(truth.slave_q[early], axis=0)).round(2).tolist(),
        "platform_first_moved_1um_s": round(float(truth.t[early][moved[0]]), 3)
        if moved.size
        else None,
    }


def _sig(x: float) -> float:
    return float(f"{float(x):.3g}")


if __name__ == "__main__":
    sys.exit(main())
