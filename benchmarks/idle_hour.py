"""One emulated hour at rest with the idle settings: the slave's posture against its start pose.

Run from the repository root (lockstep: the wall time depends on the machine's load; about a
quarter of the emulated time on an idle 2-core machine, more than the emulated time under load):

    nice -n 10 python3 benchmarks/idle_hour.py [--seconds 3600] [--seed 1]
                                               [--out benchmarks/results/idle_hour.json]
                                               [--set feedback_rest_gain=1.0 ...]

The master rests for the whole run, the camera has its noise (0.3 mm / 0.2 mrad a frame), the
controller runs ``rsi_controller.experiments.idle.IDLE_SETTINGS`` on a copy of the default cell
on free loopback ports (``rsi-controller experiment idle`` compares the same settings with
today's controller over ten minutes).  Saved: the deviations of ``idle_figures`` (largest after
the start transient, RMS, drift rate), the same per ten-minute block, the platform's sway and
yaw RMS, the wall time and the machine's load.  ``--truth FILE`` analyses an earlier run's
ground truth instead of running one (a run of the same settings: they are written as this
version has them).  ``--set KEY=VALUE`` (YAML value) changes a controller setting on top of the
idle settings, e.g. ``--set feedback_rest_gain=1.0`` or ``--set "kd=[1000, 1000, 0]"``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))

from machine import machine_facts  # noqa: E402

from rsi_controller.analysis.metrics import load_truth, platform_metrics  # noqa: E402
from rsi_controller.experiments.idle import (  # noqa: E402
    IDLE_SETTINGS,
    _soak,
    for_idling,
    idle_figures,
)
from rsi_controller.experiments.lab import Case, Lab, with_controller  # noqa: E402
from rsi_controller.experiments.scenarios import hold  # noqa: E402

BLOCK_S = 600.0


def figures(truth_path: Path) -> dict[str, Any]:
    truth = load_truth(truth_path)
    t, q = truth.t, truth.slave_q
    dev = np.degrees(np.abs(q - q[0]))
    blocks = []
    for start in np.arange(0.0, float(t[-1]), BLOCK_S):
        sel = (t >= start) & (t < start + BLOCK_S)
        if np.any(sel):
            blocks.append(
                {
                    "from_s": float(start),
                    "max_deg": dev[sel].max(axis=0).round(3).tolist(),
                    "rms_deg": np.sqrt((dev[sel] ** 2).mean(axis=0)).round(3).tolist(),
                }
            )
    return {
        "emulated_s": round(float(t[-1]), 2),
        **idle_figures(t, q),
        "blocks": blocks,
        "platform": platform_metrics(truth),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks/results/idle_hour.json")
    ap.add_argument("--truth", type=Path, help="analyse this ground truth instead of running")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    load_before = os.getloadavg()
    changes = {}
    for item in args.set:
        key, _, value = item.partition("=")
        loaded = yaml.safe_load(value)
        changes[key.strip()] = tuple(loaded) if isinstance(loaded, list) else loaded
    result: dict[str, Any] = {"settings": {**IDLE_SETTINGS, **changes}}
    if args.truth is not None:
        # The settings above are this version's; the run analysed must have used them.
        result["truth"] = str(args.truth)
        result.update(figures(args.truth))
    else:
        with tempfile.TemporaryDirectory(prefix="idle-hour-") as tmp:
            out = Path(tmp)
            with Lab.for_output(None, out, args.seed, False, print, 1) as lab:
                cell = with_controller(for_idling(_soak(hold(lab.cell, args.seconds))), **changes)
                t0 = time.perf_counter()
                run = lab.run(Case("idle_hour", "idle settings", cell, args.seconds), out)
                result["wall_s"] = round(time.perf_counter() - t0, 1)
                result["seed"] = args.seed
                result.update(figures(run.result.truth))
    result["machine"] = machine_facts(load_before)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in result if k not in ("blocks",)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
