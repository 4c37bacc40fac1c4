"""Lockstep simulation speed: the demo's runs (controller + emulator over loopback UDP).

Run from the repository root:

    python3 benchmarks/bench_lockstep.py [--duration 40] [--repeats 1] [--baseline PYTHON]
                                         [--out benchmarks/results/lockstep.json]

Each run is the demo's (the default cell and the demo scenario, controller mode ``none`` and
``ff+fb``, ``--duration`` emulated seconds from t = 0) through ``service.session.run_session``,
as ``rsi-controller demo`` runs it. Reported per run:

* ``realtime_factor``: emulated seconds per wall second of the emulator's own run (its summary's
  ``wall_s``, from its first packet to its last, without its start-up) and of the whole session
  (``session_realtime_factor``, start-up included, what the demo prints);
* the CPU seconds of the controller (this process) and of the emulator (the child) per emulated
  second, and ``cpu_bound_factor`` = emulated seconds / (controller + emulator CPU seconds): the
  two take turns in lockstep, so on an idle machine the wall time approaches their CPU sum plus
  the hand-over latencies; on a shared machine the wall time also holds other processes' turns,
  the CPU time does not;
* the plant's own CPU time, from the emulator's summary;
* the same CPU figures over the loop alone (``*_loop_cpu_us_per_cycle``: from the first packet
  to the last, without either process's start-up or the recordings written at the end), from a
  thread that samples both processes' CPU clocks and the service's packet count every 5 ms.
  The two take turns but also overlap (the emulator integrates the plant while the controller
  computes), so ``two_core_bound_factor`` = emulated time / the larger of the two loop CPU times
  is what an otherwise idle two-core machine could reach at most, ``loop_cpu_bound_factor`` =
  emulated time / their sum what one core could; ``plant_cpu_us_per_cycle`` is the plant's
  share of the emulator's (its thread's CPU clock in a tree that times it so, else wall).

``--baseline PYTHON`` alternates every repeat with the same runs under another tree's Python
(the before of a before/after, from one run of this script): its runs are saved beside this
tree's, and per mode both get the median and the best of the repeats.

The figures of a shared machine are noisy; the load average is recorded with each run. To
compare two trees, run the same script with each tree's Python (``/path/to/tree/.venv/bin/python
benchmarks/bench_lockstep.py``): the script imports the ``rsi_controller`` of the interpreter
that runs it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent

import rsi_controller  # noqa: E402
from rsi_controller.config import CellConfig, default_cell_path, load_cell  # noqa: E402
from rsi_controller.experiments.demo import DEMO_SCENARIO  # noqa: E402
from rsi_controller.experiments.lab import with_controller  # noqa: E402
from rsi_controller.experiments.ports import cell_on_free_ports  # noqa: E402
from rsi_controller.service.core import ServiceCore  # noqa: E402
from rsi_controller.service.recorder import Recorder  # noqa: E402
from rsi_controller.service.session import RunSpec, run_session  # noqa: E402


def _cpu(who: int) -> float:
    usage = resource.getrusage(who)
    return usage.ru_utime + usage.ru_stime


class LoopSampler:
    """Every ``period_s``: CLOCK_MONOTONIC, this process's CPU time (all threads), the emulator
    child's (from /proc, clock ticks) and the master packets the service has taken so far.

    The loop is the span from the first packet to the last (the count no longer rising): its
    CPU figures leave out both processes' start-up and the recordings written at the end.
    Only the service's own counter is read, so the same script measures an older tree too.
    """

    def __init__(self, period_s: float = 0.005) -> None:
        self.period_s = period_s
        self.core: ServiceCore | None = None
        self.samples: list[tuple[float, float, float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._tick = os.sysconf("SC_CLK_TCK")

    def core_factory(self, cell: CellConfig, recorder: Recorder) -> ServiceCore:
        self.core = ServiceCore(cell, recorder=recorder)
        return self.core

    def __enter__(self) -> LoopSampler:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join()

    def _child_cpu(self) -> float:
        for task in os.listdir("/proc/self/task"):
            try:  # a thread (and its entry) can end between the listing and the read
                with open(f"/proc/self/task/{task}/children") as f:
                    pids = f.read().split()
                for pid in pids:
                    with open(f"/proc/{pid}/stat") as stat:
                        fields = stat.read().rsplit(")", 1)[1].split()
                    return (int(fields[11]) + int(fields[12])) / self._tick
            except OSError:
                continue
        return math.nan

    def _run(self) -> None:
        while not self._stop.is_set():
            core = self.core
            packets = core.channels[core.cell.master.name].monitor.packets if core else 0
            self.samples.append((time.monotonic(), time.process_time(), self._child_cpu(), packets))
            self._stop.wait(self.period_s)

    def loop(self) -> dict[str, float]:
        """The loop's wall and each process's CPU over it, and the cycles it holds."""
        started = [s for s in self.samples if s[3] > 0 and math.isfinite(s[2])]
        if len(started) < 2:
            return {}
        first = started[0]
        last = next(s for s in started if s[3] == started[-1][3])
        return {
            "wall_s": last[0] - first[0],
            "controller_cpu_s": last[1] - first[1],
            "emulator_cpu_s": last[2] - first[2],
            "cycles": last[3] - first[3],
        }


def one_run(mode: str, duration_s: float, out_dir: Path) -> dict[str, Any]:
    cell = cell_on_free_ports(load_cell(default_cell_path()), out_dir)
    if mode != cell.controller.mode:
        cell = with_controller(cell, mode=mode)
    spec = RunSpec(
        name=mode, cell=cell, out_dir=out_dir, duration_s=duration_s, scenario=DEMO_SCENARIO
    )
    load = os.getloadavg()[0]
    sampler = LoopSampler()
    spec = dataclasses.replace(spec, core_factory=sampler.core_factory)
    self0, child0 = _cpu(resource.RUSAGE_SELF), _cpu(resource.RUSAGE_CHILDREN)
    with sampler:
        result = run_session(spec)
    cpu_controller = _cpu(resource.RUSAGE_SELF) - self0
    cpu_emulator = _cpu(resource.RUSAGE_CHILDREN) - child0
    emulated = float(result.emulator.get("duration_s", duration_s))
    emulator_wall = float(result.emulator.get("wall_s", result.wall_s))
    cycles = max(1, int(result.emulator.get("cycles", 1)))
    loop = sampler.loop()
    per_cycle = 1e6 / max(1, loop["cycles"])
    loop_controller = loop["controller_cpu_s"] * per_cycle
    loop_emulator = loop["emulator_cpu_s"] * per_cycle
    cycle_s = emulated / cycles
    return {
        "mode": mode,
        "emulated_s": emulated,
        "cycles": result.emulator.get("cycles"),
        "emulator_wall_s": round(emulator_wall, 3),
        "session_wall_s": round(result.wall_s, 3),
        "realtime_factor": round(emulated / emulator_wall, 2),
        "session_realtime_factor": round(emulated / result.wall_s, 2),
        "controller_cpu_s": round(cpu_controller, 3),
        "emulator_cpu_s": round(cpu_emulator, 3),
        "plant_cpu_s": round(float(result.emulator.get("plant_cpu_s", 0.0)), 3),
        "cpu_bound_factor": round(emulated / (cpu_controller + cpu_emulator), 2),
        "controller_cpu_us_per_cycle": round(1e6 * cpu_controller / cycles, 1),
        "emulator_cpu_us_per_cycle": round(1e6 * cpu_emulator / cycles, 1),
        "loop_cycles": loop["cycles"],
        "loop_wall_us_per_cycle": round(loop["wall_s"] * per_cycle, 1),
        "controller_loop_cpu_us_per_cycle": round(loop_controller, 1),
        "emulator_loop_cpu_us_per_cycle": round(loop_emulator, 1),
        "plant_cpu_us_per_cycle": round(
            1e6 * float(result.emulator.get("plant_cpu_s", 0.0)) / cycles, 1
        ),
        "loop_cpu_bound_factor": round(1e6 * cycle_s / (loop_controller + loop_emulator), 2),
        "two_core_bound_factor": round(1e6 * cycle_s / max(loop_controller, loop_emulator), 2),
        "final_state": result.controller.get("state"),
        "loadavg_at_start": round(load, 2),
    }


_SUMMARY_KEYS = (
    "realtime_factor",
    "session_realtime_factor",
    "cpu_bound_factor",
    "two_core_bound_factor",
    "controller_loop_cpu_us_per_cycle",
    "emulator_loop_cpu_us_per_cycle",
)


def _line(run: dict[str, Any], tree: str) -> str:
    return (
        f"  {tree}{run['mode']:<6s} {run['emulated_s']:5.1f} s emulated: realtime x"
        f"{run['realtime_factor']:5.2f} (session x{run['session_realtime_factor']:5.2f}"
        f"); loop CPU per cycle: controller {run['controller_loop_cpu_us_per_cycle']:6.1f}"
        f" us, emulator {run['emulator_loop_cpu_us_per_cycle']:6.1f} us (plant "
        f"{run['plant_cpu_us_per_cycle']:5.1f} us); bound x"
        f"{run['two_core_bound_factor']:5.2f} on two cores, x"
        f"{run['loop_cpu_bound_factor']:5.2f} on one; load {run['loadavg_at_start']:.2f}"
    )


def _per_mode(runs: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per mode and figure: the median and the best run (the least disturbed on a shared
    machine: other processes only ever add to a run's CPU and wall time)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for mode in dict.fromkeys(r["mode"] for r in runs):
        mine = [r for r in runs if r["mode"] == mode]
        out[mode] = {}
        for key in _SUMMARY_KEYS:
            values = [r[key] for r in mine]
            best = max(values) if key.endswith("factor") else min(values)
            out[mode][key] = {"median": statistics.median(values), "best": best}
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=40.0, help="emulated s per run")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--modes", default="none,ff+fb")
    parser.add_argument(
        "--baseline",
        metavar="PYTHON",
        help="another tree's Python: each repeat runs the same modes with it too, alternating "
        "(this script under that interpreter measures that tree), the before of a before/after",
    )
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "lockstep.json"))
    args = parser.parse_args()
    runs: list[dict[str, Any]] = []
    baseline: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp:
        for r in range(args.repeats):
            for mode in args.modes.split(","):
                run = one_run(mode, args.duration, Path(tmp) / f"{mode}-{r}")
                runs.append(run)
                print(_line(run, "this     " if args.baseline else ""), flush=True)
            if args.baseline:
                other = Path(tmp) / f"baseline-{r}.json"
                command = [args.baseline, __file__, "--duration", str(args.duration)]
                command += ["--modes", args.modes, "--out", str(other)]
                subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
                measured = json.loads(other.read_text())
                baseline_tree = measured["tree"]
                for run in measured["runs"]:
                    baseline.append(run)
                    print(_line(run, "baseline "), flush=True)
    summary = {key: statistics.median(r[key] for r in runs) for key in _SUMMARY_KEYS}
    result: dict[str, Any] = {
        "command": " ".join([sys.executable, *sys.argv]),
        "tree": str(Path(rsi_controller.__file__).resolve().parent.parent),
        "when_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {
            "cpus": os.cpu_count(),
            "affinity": sorted(os.sched_getaffinity(0)),
            "loadavg_at_end": os.getloadavg(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "runs": runs,
        "median": summary,
        "per_mode": _per_mode(runs),
    }
    if baseline:
        result["baseline"] = {
            "tree": baseline_tree,
            "runs": baseline,
            "per_mode": _per_mode(baseline),
        }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    for label, per_mode in [("this", result["per_mode"])] + (
        [("baseline", result["baseline"]["per_mode"])] if baseline else []
    ):
        for mode, figures in per_mode.items():
            print(
                f"{label:8s} {mode:<6s} realtime x{figures['realtime_factor']['median']:.2f} "
                f"(best x{figures['realtime_factor']['best']:.2f}); loop CPU per cycle "
                f"controller {figures['controller_loop_cpu_us_per_cycle']['median']:.0f} us "
                f"(best {figures['controller_loop_cpu_us_per_cycle']['best']:.0f}), emulator "
                f"{figures['emulator_loop_cpu_us_per_cycle']['median']:.0f} us "
                f"(best {figures['emulator_loop_cpu_us_per_cycle']['best']:.0f})"
            )
    print(f"saved {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
