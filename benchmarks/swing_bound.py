"""A lower bound on the platform sway that ANY slave controller inside the slave's boxes leaves
from an initial swing: a small convex program on the platform linearised about rest.

Run from the repository root:

    python3 benchmarks/swing_bound.py [--run] [--scale 0.3] [--xyz-mm 20 -15 0]
                                      [--rate-deg-s 0 0 0.3] [--rest 3] [--duration 35]
                                      [--dt 0.012] [--truth RUN.truth.parquet ...]
                                      [--out benchmarks/results/swing_bound.json]

The defaults are the preview experiment's tight-limits case (``rsi-controller experiment
preview``): the ``model_error`` plant (payloads +20 %, platform +5 % with its centre of mass
10 mm off, cables x 0.8), the slave's velocity and acceleration boxes x 0.3, the platform
released 20/-15 mm off centre turning at 0.3 deg/s, the master resting for 3 s, a 35 s run.
``--run`` also runs that experiment's joint QP (lockstep emulator, seed 1) and compares.

The model (``swing_program.py``). The plant's own Pinocchio cell (``rsi_emulator.plant`` with
its "true" parameters) linearised about the rest pose (platform at the origin, both arms at
their start poses): pose deviation d (6, platform axes), the platform rows' generalised
momentum h = M v + u and the slave's share of it u = M_ps(q_s) qd_s (linear and angular,
about the platform origin):

    d' = M^-1 (h - u),    h' = F_q d + F_v M^-1 (h - u),    u' = r

with M the platform block of the cell's mass matrix, F_q and F_v the derivatives of the
cables' (tension-only spring-dampers), gravity's and the structural damping's generalised
force with respect to the platform's pose and twist (central differences of the plant's own
acceleration). The input is the slave's momentum, not its joints: any slave motion is one
momentum history, whatever poses it takes.

The input's set, an outer bound (so the program's optimum is a lower bound). The slave starts
at rest (u(0) = 0). Each joint's rate stays within its velocity box V_i and, from rest, within
A_i t (its acceleration box A_i); its pose within the soft limits. Then at any time

* |u_xy| <= U_xy(t) and |u_k| <= U_k(t) (k = z, roll, pitch, yaw): the largest the joints'
  rates min(V, A t) give, over the vertices of that box (where a convex function of the rates
  peaks) and over the poses (2000 sampled in the soft limits and the start pose, the best
  refined by a local search);
* |u'_xy| <= R_xy and |u'_k| <= R_k, with u' = M_ps qdd + (dM_ps/dt) qd: the acceleration
  box's largest M_ps qdd (vertices, poses) plus the rate-product term bounded by
  sum_ij |dM_ps[k, j]/dq_i| V_i V_j (every rate at its box at once).

Each component is bounded on its own (the xy pair by its norm), so the set holds every
momentum history the slave can produce. The master is left out: before it starts (the first
``--rest`` s) it does not move, so the least sway integral over that window bounds the whole
run's from below whatever the master does later; over the whole run the figure is the swing
alone (as if the master's reaction cost the slave nothing).

The program: minimise the integral of |x, y|^2 (and, separately, of yaw^2) over the window,
the input's rate held over each ``--dt`` step (exact discretisation of the dynamics and of
the cost, Van Loan's block exponential), under the bounds above, with Clarabel. Holding the
rate over a step restricts the input, so the script solves again at dt/2 and dt/4 (the
optimum moves by about 1 %). Left out of the model, measured: the slave's gravity moment as
its centre of mass moves (the largest static shift of the platform it gives over 500 sampled
poses) and the mass matrix's change with the slave's pose (the total mass, which carries the
translation, does not change).

Beside the bound, an estimate (not a bound): the slave's joints as the input, their
positions, rates and accelerations in the boxes exactly, with the coupling M_ps and the
gravity moment of the start pose (``joint_space_optimum``): what the boxes allow if the
coupling stayed that of the start pose.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from swing_program import (
    COMPONENTS,
    ROOT,
    FloatArray,
    MomentumBox,
    Optimum,
    free_integral,
    gravity_shift_mm,
    initial_state,
    joint_space_optimum,
    linearise,
    minimum_integral,
    momentum_box,
    slave_coupling,
    tight_case_plant,
)


def run_joint_qp(out_dir: Path, seed: int) -> tuple[Path, Path]:
    """The preview experiment's joint QP run of the tight case (``comb_tight_qp``, lockstep
    emulator over loopback UDP): (ground truth, controller recording)."""
    from rsi_controller.experiments.dusting import tight_limits_setup
    from rsi_controller.experiments.lab import Case, Lab, with_controller
    from rsi_controller.experiments.paper import KD_FAST

    with Lab.for_output(None, out_dir, seed=seed, short=False, progress=print) as lab:
        cell, duration, plant = tight_limits_setup(lab)
        qp_cell = with_controller(cell, mode="ff+fb", combine="qp", kd=KD_FAST)
        run = lab.run(Case("comb_tight_qp", "joint QP", qp_cell, duration, plant), out_dir)
    return run.result.truth, run.result.recording


def run_comparison(
    truth_path: Path,
    recording: Path | None,
    plant: Any,
    windows: dict[str, float],
    box: MomentumBox,
    velocity: FloatArray,
    acceleration: FloatArray,
) -> dict[str, Any]:
    """A run's sway integrals over the windows, and over the first window its slave's momentum
    (u = M_ps(q_s) qd_s from the recorded joints) against the bound's box and its joints
    against their boxes."""
    from rsi_controller.analysis.metrics import load_truth, recording_time
    from rsi_controller.recording import LINKS, read_recording

    truth = load_truth(truth_path)
    dt = float(np.median(np.diff(truth.t)))
    out: dict[str, Any] = {"truth": truth_path.name}
    for name, end in windows.items():
        sel = truth.t < end
        out[name] = {
            "xy_mm2_s": round(float(np.sum(truth.xy_mm[sel] ** 2) * dt), 2),
            "yaw_mrad2_s": round(float(np.sum((truth.yaw[sel] * 1e3) ** 2) * dt), 3),
        }
    window = min(windows.values())
    early = truth.t < window
    u = np.array(
        [
            slave_coupling(plant, q) @ qd
            for q, qd in zip(truth.slave_q[early], truth.slave_qd[early], strict=True)
        ]
    )
    rate = np.gradient(u, truth.t[early], axis=0)
    _, bound_xy = box.at(truth.t[early])
    u_xy = np.hypot(u[:, 0], u[:, 1])
    r_xy = np.hypot(rate[:, 0], rate[:, 1])
    out["slave_momentum"] = {
        "window_s": window,
        "peak_xy_N_s": round(float(u_xy.max()), 2),
        "peak_share_of_box_xy": round(float((u_xy / bound_xy.clip(1e-9)).max()), 3),
        "peak_rate_xy_N": round(float(r_xy.max()), 1),
        "peak_rate_share_of_box_xy": round(float(r_xy.max() / box.rate_xy), 3),
        "peak_yaw_N_m_s": round(float(np.abs(u[:, 5]).max()), 2),
        "t_platform_first_below_1mm_s": _first_below(truth.t[early], truth.xy_mm[early], 1.0),
        **joint_box_shares(
            truth.t[early], truth.slave_q[early], truth.slave_qd[early], velocity, acceleration
        ),
    }
    if recording is not None:
        _, rows = read_recording(recording)
        slave = rows[rows["link"] == LINKS.index("slave")]
        t = recording_time(slave["ipoc"])
        t = t - t[0]
        out["slave_momentum"]["saturated_cycles"] = int(
            np.count_nonzero(slave["saturated"][t < window])
        )
    every = max(1, round(0.036 / dt))
    out["series"] = {
        "t": truth.t[early][::every].round(3).tolist(),
        "xy_mm": truth.xy_mm[early][::every].round(3).tolist(),
        "u_xy_N_s": u_xy[::every].round(2).tolist(),
        "rate_xy_N": r_xy[::every].round(1).tolist(),
    }
    return out


def _shape(opt: Optimum, box: MomentumBox, output: str) -> dict[str, Any]:
    """How the optimal input uses its box until the output first comes within 1 % of where it
    started: the share of those steps with the momentum's rate, and with the momentum itself,
    within 2 % of their bounds (the xy pair's norm, or yaw's)."""
    momentum, momentum_xy = box.at(opt.t)
    u = opt.z[:, 12:18]
    if output == "xy":
        y = np.hypot(opt.z[:, 0], opt.z[:, 1])
        u_n, bound, rate = np.hypot(u[:, 0], u[:, 1]), momentum_xy, box.rate_xy
        r_n = np.hypot(opt.r[:, 0], opt.r[:, 1])
    else:
        y = np.abs(opt.z[:, 5])
        u_n, bound, rate = np.abs(u[:, 5]), momentum[:, 5], box.rate[5]
        r_n = np.abs(opt.r[:, 5])
    reach = _first_below(opt.t, y, 0.01 * max(float(y[0]), 1e-9))
    sel = opt.t[:-1] <= (reach if reach is not None else opt.t[-1])
    return {
        "reach_s": reach,
        "steps": int(sel.sum()),
        "share_at_rate_bound": round(float(np.mean(r_n[sel] > 0.98 * rate)), 3),
        "share_at_momentum_bound": round(float(np.mean((u_n > 0.98 * bound)[:-1][sel])), 3),
        "peak_momentum": round(float(u_n[:-1][sel].max()), 2),
        "peak_rate": round(float(r_n[sel].max()), 1),
    }


def joint_box_shares(
    t: FloatArray, q: FloatArray, qd: FloatArray, velocity: FloatArray, acceleration: FloatArray
) -> dict[str, Any]:
    """Per joint, the share of steps at (within 2 % of) its velocity box and its acceleration
    box, and its travel (deg)."""
    qdd = np.diff(qd, axis=0) / np.diff(t)[:, None]
    return {
        "share_at_velocity_box": np.mean(np.abs(qd) > 0.98 * velocity, axis=0).round(3).tolist(),
        "share_at_acceleration_box": np.mean(np.abs(qdd) > 0.98 * acceleration, axis=0)
        .round(3)
        .tolist(),
        "travel_deg": np.degrees(np.ptp(q, axis=0)).round(1).tolist(),
    }


def _first_below(t: FloatArray, x: FloatArray, level: float) -> float | None:
    idx = np.flatnonzero(x < level)
    return round(float(t[idx[0]]), 3) if idx.size else None


def _series(
    opt: Optimum, every: int, until_s: float, momentum: bool = True
) -> dict[str, list[float]]:
    """The optimum's output (and, for the momentum program, its input) every ``every`` steps
    up to ``until_s``; the joint-space program's joint rates (deg/s) instead."""
    n = int(np.searchsorted(opt.t, until_s + 1e-9))
    z, r = opt.z[:n:every], opt.r[:n:every]
    out = {
        "t": opt.t[:n:every].round(3).tolist(),
        "xy_mm": np.hypot(z[:, 0], z[:, 1]).round(3).tolist(),
        "yaw_mrad": z[:, 5].round(4).tolist(),
    }
    if not momentum:
        out["qd_deg_s"] = np.degrees(z[:, 18:24]).round(1).tolist()
        return out
    out["u_xy_N_s"] = np.hypot(z[:, 12], z[:, 13]).round(2).tolist()
    out["u_yaw_N_m_s"] = z[:, 17].round(2).tolist()
    out["rate_xy_N"] = np.hypot(r[:, 0], r[:, 1]).round(1).tolist()
    return out


def _parts(opt: Optimum) -> dict[str, float]:
    """The xy and the yaw integrals of a trajectory (trapezoid on its steps)."""
    xy = np.sum(opt.z[:, :2] ** 2, axis=1)
    yaw = opt.z[:, 5] ** 2
    return {
        "xy_mm2_s": round(float(np.trapezoid(xy, opt.t)), 2),
        "yaw_mrad2_s": round(float(np.trapezoid(yaw, opt.t)), 3),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=0.3, help="the slave's boxes x this")
    ap.add_argument("--xyz-mm", type=float, nargs=3, default=[20.0, -15.0, 0.0])
    ap.add_argument("--rate-deg-s", type=float, nargs=3, default=[0.0, 0.0, 0.3])
    ap.add_argument("--rest", type=float, default=3.0, help="the master's rest before its task")
    ap.add_argument("--duration", type=float, default=35.0)
    ap.add_argument("--dt", type=float, default=0.012)
    ap.add_argument("--samples", type=int, default=2000, help="slave poses searched")
    ap.add_argument("--goal-mm", type=float, default=1.41, help="the goal's whole-run RMS")
    ap.add_argument(
        "--run", action="store_true", help="also run the joint QP on the case and compare"
    )
    ap.add_argument("--seed", type=int, default=1, help="the run's emulator seed")
    ap.add_argument("--run-dir", type=Path, default=None, help="where the run goes (a temp dir)")
    ap.add_argument("--truth", type=Path, nargs="*", default=[], help="recorded runs to compare")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/swing_bound.json")
    args = ap.parse_args()

    cell, scenario, plant = tight_case_plant()
    lin = linearise(plant)
    limits = cell.limits.slave
    velocity = np.asarray(limits.velocity) * args.scale
    acceleration = np.asarray(limits.acceleration) * args.scale
    lower, upper = np.asarray(limits.lower), np.asarray(limits.upper)
    q_slave0 = np.asarray(cell.slave.start_pose)
    # The momentum box grows while the joints accelerate from rest (A3 reaches its velocity
    # box last: 2.2 s at x 0.3); a row per 12 ms until then.
    ramp_end = float(np.max(velocity / acceleration))
    times = np.concatenate([np.arange(0.0, ramp_end, 0.012), [ramp_end]])
    t0 = time.perf_counter()
    box, found = momentum_box(
        plant, q_slave0, velocity, acceleration, lower, upper, samples=args.samples, times_s=times
    )
    box_s = time.perf_counter() - t0
    whole_box = dataclasses.replace(
        box, times_s=box.times_s[:1], momentum=box.momentum[-1:], momentum_xy=box.momentum_xy[-1:]
    )
    z0 = initial_state(lin, np.asarray(args.xyz_mm) * 1e-3, np.radians(args.rate_deg_s))
    goal_integral = args.goal_mm**2 * args.duration
    windows = {"before_master": args.rest, "whole_run": args.duration}
    print(
        f"slave boxes x {args.scale:g}: |u_xy| <= {box.momentum_xy[-1]:.1f} N s, "
        f"|u_yaw| <= {box.momentum[-1, 5]:.1f} N m s, |u'_xy| <= {box.rate_xy:.1f} N, "
        f"|u'_yaw| <= {box.rate[5]:.1f} N m ({box_s:.1f} s)"
    )
    results: dict[str, Any] = {}
    for output in ("xy", "yaw"):
        unit = "mm^2 s" if output == "xy" else "mrad^2 s"
        for name, window in windows.items():
            opt = minimum_integral(lin, z0, box, window, args.dt, output)
            steps = [args.dt / 2] + ([args.dt / 4] if name == "before_master" else [])
            finer = {
                f"{dt * 1e3:g} ms": round(
                    minimum_integral(lin, z0, box, window, dt, output).integral, 3
                )
                for dt in steps
            }
            whole = minimum_integral(lin, z0, whole_box, window, args.dt, output)
            free = free_integral(lin, z0, window, output)
            rms = math.sqrt(max(opt.integral, 0.0) / args.duration)
            results[f"{output}_{name}"] = {
                "window_s": window,
                "unit": unit,
                "integral": round(opt.integral, 3),
                "integral_finer_steps": finer,
                "integral_whole_box_from_t0": round(whole.integral, 3),
                "rms_over_run": round(rms, 4),
                "free_swing_integral": round(free, 2),
                "status": opt.status,
                "solve_s": round(opt.solve_s, 2),
                "optimal_input": _shape(opt, box, output),
                "parts": _parts(opt),
                "series": _series(opt, max(1, round(0.036 / args.dt)), args.rest),
            }
            print(
                f"{output:>3} over [0, {window:g} s]: least integral {opt.integral:9.3f} {unit} "
                f"(finer steps {finer}; whole box from t = 0: {whole.integral:.2f}; "
                f"free swing {free:.1f}); RMS over the {args.duration:g} s run >= {rms:.3f}"
            )
    # Both at once (1 mm^2 weighs as 1 mrad^2): does taking the sway out cost yaw?
    both = minimum_integral(lin, z0, box, args.rest, args.dt, "xy+yaw")
    results["xy_and_yaw_before_master"] = {
        "window_s": args.rest,
        "integral": round(both.integral, 3),
        "parts": _parts(both),
        "status": both.status,
        "series": _series(both, max(1, round(0.036 / args.dt)), args.rest),
    }
    print(
        f"xy + yaw over [0, {args.rest:g} s]: least integral {both.integral:.3f} ({_parts(both)})"
    )
    # What the slave's own boxes allow with its start pose's coupling (an estimate, not a bound).
    joint = joint_space_optimum(
        plant, lin, z0, q_slave0, velocity, acceleration, lower, upper, args.rest, args.dt, "xy"
    )
    joint_q = joint.z[:, 12:18] + q_slave0
    estimate = {
        "window_s": args.rest,
        "integral_xy_mm2_s": round(joint.integral, 3),
        "rms_over_run": round(math.sqrt(max(joint.integral, 0.0) / args.duration), 4),
        "status": joint.status,
        "reach_1mm_s": _first_below(joint.t, np.hypot(joint.z[:, 0], joint.z[:, 1]), 1.0),
        **joint_box_shares(joint.t, joint_q, joint.z[:, 18:24], velocity, acceleration),
        "series": _series(joint, max(1, round(0.036 / args.dt)), args.rest, momentum=False),
    }
    print(
        f"joint space, start pose's coupling: xy integral over [0, {args.rest:g} s] "
        f"{joint.integral:.2f} mm^2 s ({joint.status})"
    )
    # How much larger the slave's momentum box would have to be for the goal.
    sweep = {}
    for factor in (1.0, 2.0, 4.0, 8.0):
        opt = minimum_integral(lin, z0, box.scaled(factor), args.rest, args.dt, "xy")
        sweep[f"x{factor:g}"] = round(opt.integral, 2)
        print(f"  box x {factor:g}: least xy integral over [0, {args.rest:g} s] {opt.integral:.2f}")
    runs = [(p, None) for p in args.truth]
    if args.run:
        with tempfile.TemporaryDirectory(prefix="swing_bound_") as tmp:
            out_dir = args.run_dir or Path(tmp)
            runs.append(run_joint_qp(out_dir, args.seed))
            comparisons = [
                run_comparison(t, r, plant, windows, box, velocity, acceleration) for t, r in runs
            ]
    else:
        comparisons = [
            run_comparison(t, r, plant, windows, box, velocity, acceleration) for t, r in runs
        ]
    for c in comparisons:
        m = c["slave_momentum"]
        print(
            f"run {c['truth']}: xy integral {c['before_master']['xy_mm2_s']} mm^2 s over "
            f"[0, {args.rest:g} s], {c['whole_run']['xy_mm2_s']} over the run; slave momentum "
            f"peak {m['peak_xy_N_s']} N s ({m['peak_share_of_box_xy']:.0%} of the box), rate "
            f"peak {m['peak_rate_xy_N']} N ({m['peak_rate_share_of_box_xy']:.0%})"
        )
    poses = np.vstack(
        [q_slave0, lower + (upper - lower) * np.random.default_rng(1).random((500, 6))]
    )
    before = results["xy_before_master"]["integral"]
    out = {
        "benchmark": "swing_bound",
        "command": "python3 benchmarks/swing_bound.py " + " ".join(sys.argv[1:]),
        "python": platform.python_version(),
        "case": {
            "plant": scenario.name,
            "cable_stiffness_scale": scenario.cable_stiffness_scale,
            "slave_box_scale": args.scale,
            "initial_xyz_mm": args.xyz_mm,
            "initial_rate_deg_s": args.rate_deg_s,
            "rest_s": args.rest,
            "duration_s": args.duration,
            "dt_s": args.dt,
        },
        "model": {
            "platform_modes": [{k: round(v, 5) for k, v in m.items()} for m in lin.modes()[:3]],
            "total_mass_kg": round(float(lin.mass[0, 0]), 2),
            "gravity_shift_mm_max": round(gravity_shift_mm(plant, lin, poses), 4),
        },
        "input_box": {
            "momentum_N_s": dict(zip(COMPONENTS, box.momentum[-1].round(2).tolist(), strict=True)),
            "momentum_xy_N_s": round(float(box.momentum_xy[-1]), 2),
            "rate_N": dict(zip(COMPONENTS, box.rate.round(1).tolist(), strict=True)),
            "rate_xy_N": round(box.rate_xy, 1),
            "ramp_s": round(ramp_end, 3),
            "poses_searched": args.samples + 1,
            "found": found,
        },
        "goal": {
            "rms_xy_mm": args.goal_mm,
            "integral_xy_mm2_s": round(goal_integral, 2),
            "reachable": before <= goal_integral,
            "bound_rms_xy_mm": round(math.sqrt(before / args.duration), 3),
        },
        "bound": results,
        "joint_space_estimate": estimate,
        "box_scale_sweep_xy_before_master": sweep,
        "runs": comparisons,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(
        f"goal {args.goal_mm} mm RMS = {goal_integral:.1f} mm^2 s over {args.duration:g} s; the "
        f"first {args.rest:g} s alone need >= {before:.1f}: reachable {out['goal']['reachable']}"
        f" -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
