"""The experiments by name: run one, or all of them with a summary page.

``experiment(name, ...)`` reruns one of the paper's comparisons (Figs. 5, 7-10), a robustness
sweep or the combination comparison on the emulator; ``run_all`` runs them all and writes a
summary page. Each compared variant is one lockstep session over real UDP; a run that several
experiments compare (e.g. fig8's two runs are fig9's) runs once per invocation.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rsi_controller.analysis.metrics import json_default
from rsi_controller.experiments.dusting import run_combine, run_fig7, run_fig8, run_fig9
from rsi_controller.experiments.fig5 import run_fig5
from rsi_controller.experiments.identify import IDENTIFY_CLAIM, run_identify
from rsi_controller.experiments.idle import IDLE_CLAIM, run_idle
from rsi_controller.experiments.lab import ExperimentError, Lab, Progress
from rsi_controller.experiments.latency import LATENCY_CLAIM, run_latency
from rsi_controller.experiments.paper import EXPERIMENTS, PAPER_CLAIMS
from rsi_controller.experiments.preview import run_preview
from rsi_controller.experiments.progress import Tracker
from rsi_controller.experiments.robustness import run_robustness
from rsi_controller.experiments.summary import summarise
from rsi_controller.experiments.swing import run_fig10

_RUNNERS: dict[str, Callable[[Lab, Path], dict[str, Any]]] = {
    "fig5": run_fig5,
    "fig7": run_fig7,
    "fig8": run_fig8,
    "fig9": run_fig9,
    "fig10": run_fig10,
    "robustness": run_robustness,
    "combine": run_combine,
    "preview": run_preview,
    # Beyond the paper, not in ``all`` (long runs): see their modules.
    "idle": run_idle,
    "latency": run_latency,
    "identify": run_identify,
}
PAPER_CLAIMS.update({"idle": IDLE_CLAIM, "latency": LATENCY_CLAIM, "identify": IDENTIFY_CLAIM})


def experiment(
    name: str,
    out_dir: Path,
    cell_path: Path | None = None,
    seed: int = 1,
    short: bool = False,
    progress: Progress = print,
    lab: Lab | None = None,
    jobs: int = 1,
    tracker: Tracker | None = None,
) -> dict[str, Any]:
    """Run one experiment into ``out_dir``; returns (and writes) its ``metrics.json``.

    ``jobs``: lockstep runs at once, each in its own process (with ``lab`` given: the lab's)."""

    if name not in _RUNNERS:
        raise ExperimentError(
            f"unknown experiment {name!r}; choose from " + ", ".join((*_RUNNERS, "all"))
        )
    if lab is None:
        with Lab.for_output(cell_path, out_dir, seed, short, progress, jobs, tracker) as own:
            return experiment(name, out_dir, progress=progress, lab=own)
    out_dir.mkdir(parents=True, exist_ok=True)
    progress(f"experiment {name}: {PAPER_CLAIMS[name][:90]}...")
    return _RUNNERS[name](lab, out_dir)


def run_all(
    out_dir: Path,
    cell_path: Path | None = None,
    seed: int = 1,
    short: bool = False,
    progress: Progress = print,
    jobs: int = 1,
    tracker: Tracker | None = None,
) -> dict[str, Any]:
    """Every experiment into ``out_dir/<name>/``, then ``summary.md`` and ``summary.png``."""

    t0 = time.perf_counter()
    results = {}
    with Lab.for_output(cell_path, out_dir, seed, short, progress, jobs, tracker) as lab:
        for i, name in enumerate(EXPERIMENTS, start=1):
            lab.tracker.stage(name, i, len(EXPERIMENTS))
            results[name] = experiment(name, out_dir / name, lab=lab, progress=progress)
    wall = time.perf_counter() - t0
    summary = summarise(results, out_dir, wall, len(lab.runs))
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=json_default))
    return summary
