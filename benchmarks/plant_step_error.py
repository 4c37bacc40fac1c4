"""The plant's integration error on a recorded run's arm motion: RK4 at 2, 4 and 6 ms against 1 ms.

Run from the repository root, on the truth recording of a demo run:

    rsi-controller demo --out demo-out
    python3 benchmarks/plant_step_error.py --truth demo-out/ff+fb.truth.parquet \\
        [--from-s 0] [--seconds 60] [--out benchmarks/results/plant_step_error.json]

Both arms follow the recorded joint angles (a cubic spline through the per-cycle samples, its
derivatives as velocity and acceleration), open loop: only the platform is integrated, with the
demo scenario's true model (``model_error``), at each step size from the same start.  Reported:
the largest platform position and yaw difference from the 1 ms run, and the CPU per emulated
second.  Closed-loop runs of the whole demo cannot show this error: two identical lockstep runs
on a shared machine already differ by more (the service works on its wall clock).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from scipy.interpolate import CubicSpline

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from rsi_controller.config import default_cell_path, load_cell  # noqa: E402
from rsi_controller.experiments.demo import DEMO_SCENARIO  # noqa: E402
from rsi_emulator.plant import ModelError, Plant, PlantOptions, true_model  # noqa: E402
from rsi_emulator.scenario import load_scenario  # noqa: E402

#: 6 ms: what two plant steps per 12 ms cycle instead of three would change (the scenario's
#: ``plant_substep_s``); the default stays 4 ms.
STEPS_S = (0.001, 0.002, 0.004, 0.006)


def integrate(
    truth: dict[str, np.ndarray], h: float, t0: float, seconds: float
) -> tuple[np.ndarray, np.ndarray, float]:
    cell = load_cell(default_cell_path())
    sc = load_scenario(DEMO_SCENARIO)
    error = ModelError(
        payload_mass_scale_master=sc.master_payload_mass_scale,
        payload_mass_scale_slave=sc.slave_payload_mass_scale,
        platform_mass_scale=sc.platform_mass_scale,
        platform_com_offset=sc.platform_com_offset,
        cable_stiffness_scale=sc.cable_stiffness_scale,
    )
    model = true_model(cell.model, error)
    t = truth["t"]
    names = [f"{arm}_q_a{j}" for arm in ("master", "slave") for j in range(1, 7)]
    spline = CubicSpline(t, np.stack([truth[n] for n in names], axis=1))
    d1, d2 = spline.derivative(1), spline.derivative(2)
    q0 = spline(t0)
    plant = Plant(model, q0[:6], q0[6:], PlantOptions(substep_s=h))
    plant.v[6:] = d1(t0)
    per_cycle = max(1, round(0.012 / h))
    n = round(seconds / h)
    positions = np.empty((n // per_cycle, 3))
    yaws = np.empty(n // per_cycle)
    cpu0 = time.process_time()
    for i in range(n):
        if i % per_cycle == 0:
            plant.begin_cycle()
            k = i // per_cycle
            if k < positions.shape[0]:
                positions[k] = plant.q[:3]
                yaws[k] = plant.yaw()
        ti = t0 + i * h
        plant.step(spline(ti), d1(ti), d2(ti + 0.5 * h), h)
    return positions, yaws, (time.process_time() - cpu0) / seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truth", type=Path, required=True, help="a run's .truth.parquet")
    ap.add_argument("--from-s", type=float, default=0.0)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks/results/plant_step_error.json")
    args = ap.parse_args()
    table = pq.read_table(args.truth)
    truth = {c: table.column(c).to_numpy() for c in table.column_names}
    seconds = min(args.seconds, float(truth["t"][-1]) - args.from_s - 0.1)
    runs = {h: integrate(truth, h, args.from_s, seconds) for h in STEPS_S}
    ref_pos, ref_yaw, _ = runs[STEPS_S[0]]
    result: dict[str, object] = {
        "command": " ".join([sys.executable, *sys.argv]),
        "truth": str(args.truth),
        "from_s": args.from_s,
        "seconds": round(seconds, 3),
        "sway_range_mm": [round(float(np.ptp(ref_pos[:, i])) * 1e3, 3) for i in range(2)],
    }
    for h, (pos, yaw, cpu) in runs.items():
        key = f"{h * 1000:g}ms"
        result[key] = {
            "max_position_diff_um": float(np.abs(pos - ref_pos).max() * 1e6),
            "max_yaw_diff_mrad": float(np.abs(yaw - ref_yaw).max() * 1e3),
            "cpu_s_per_emulated_s": round(cpu, 4),
        }
        print(
            f"  {key:>5s}: platform within {result[key]['max_position_diff_um']:.4f} um and "  # type: ignore[index]
            f"{result[key]['max_yaw_diff_mrad']:.2e} mrad of 1 ms steps, "  # type: ignore[index]
            f"{cpu:.3f} CPU s per emulated s"
        )
    print(f"  sway range {result['sway_range_mm']} mm over {seconds:.1f} s from {args.from_s} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0 if all(math.isfinite(float(r[0].max())) for r in runs.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
