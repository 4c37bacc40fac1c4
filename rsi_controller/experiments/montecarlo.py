"""Monte Carlo robustness sweep: N lockstep runs with the plant drawn from ranges in a YAML file.

Each run draws, uniformly and independently from its range, the payload mass scale (both arms'
tools), the platform mass scale, the cable stiffness scale, the camera latency and the datagram
loss probability; the controller's model stays nominal, so every draw is a model error the
controller has to live with. The draws come from one seeded generator: the same file and seed
give the same sweep.

A run is one self-contained task (``SampleTask``: the cell and task files as text, the plant
scenario, the seed), so it runs the same in a local worker process or on a Ray worker on another
machine: the worker writes the files into a temporary directory, picks free loopback ports of
its own, runs the service against the emulator and sends back the metrics with the recording
and the ground truth (Parquet bytes), which land in the output directory here. A run that
faults, breaks off or hits a limit is an outcome of the sweep, not an error: it is counted and
drawn in red, never retried.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rsi_controller.analysis import plots
from rsi_controller.analysis.metrics import json_default
from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.errors import RsiControllerError
from rsi_controller.experiments.progress import NullTracker, Tracker

#: What a sweep file may draw: key -> (unit for the table, lowest and highest allowed value).
PARAMETERS: dict[str, tuple[str, float, float]] = {
    "payload_mass_scale": ("x", 0.0, 10.0),
    "platform_mass_scale": ("x", 0.1, 10.0),
    "cable_stiffness_scale": ("x", 0.01, 100.0),
    "camera_latency_ms": ("ms", 0.0, 2000.0),
    "loss_probability": ("", 0.0, 0.5),
}
MODES = ("none", "ff", "fb", "ff+fb")


class SweepError(RsiControllerError, ValueError):
    """A sweep file that cannot be run, with every problem found in it."""


@dataclass(frozen=True)
class SweepSpec:
    source: Path
    runs: int
    seed: int
    mode: str
    rest_s: float
    duration_s: float
    ranges: dict[str, tuple[float, float]]


def load_sweep(path: Path) -> SweepSpec:
    """The sweep file at ``path``; SweepError lists every problem at once."""
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SweepError(f"{path}: cannot read the sweep file: {exc}") from None
    if not isinstance(data, dict):
        raise SweepError(f"{path}: must be a mapping with runs, ranges, ...")
    errors: list[str] = []
    unknown = set(data) - {"runs", "seed", "mode", "rest_s", "duration_s", "ranges"}
    if unknown:
        errors.append(f"unknown keys {sorted(unknown)}")

    def number(key: str, default: float, lo: float, hi: float, whole: bool = False) -> float:
        v = data.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            errors.append(f"{key} must be a number in [{lo:g}, {hi:g}], got {v!r}")
            return default
        if whole and int(v) != v:
            errors.append(f"{key} must be a whole number, got {v!r}")
        return float(v)

    runs = int(number("runs", 20, 1, 100_000, whole=True))
    seed = int(number("seed", 1, 0, 2**31, whole=True))
    rest_s = number("rest_s", 3.0, 0.0, 3600.0)
    duration_s = number("duration_s", 20.0, 0.5, 3600.0)
    mode = data.get("mode", "ff+fb")
    if mode not in MODES:
        errors.append(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    ranges: dict[str, tuple[float, float]] = {}
    raw = data.get("ranges", {})
    if not isinstance(raw, dict) or not raw:
        errors.append(f"ranges must map parameters ({', '.join(PARAMETERS)}) to [low, high]")
        raw = {}
    for key, value in raw.items():
        if key not in PARAMETERS:
            errors.append(f"ranges.{key}: unknown parameter; choose from {', '.join(PARAMETERS)}")
            continue
        _, lo, hi = PARAMETERS[key]
        ok = (
            isinstance(value, list)
            and len(value) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        )
        if not ok or not lo <= value[0] <= value[1] <= hi:
            errors.append(
                f"ranges.{key} must be [low, high] with {lo:g} <= low <= high <= {hi:g}, "
                f"got {value!r}"
            )
            continue
        ranges[key] = (float(value[0]), float(value[1]))
    if rest_s >= duration_s:
        errors.append(f"rest_s ({rest_s:g}) must be shorter than duration_s ({duration_s:g})")
    if errors:
        raise SweepError(f"{path}: " + "; ".join(errors))
    return SweepSpec(path, runs, seed, str(mode), rest_s, duration_s, ranges)


def draw(spec: SweepSpec) -> list[dict[str, float]]:
    """One dict of drawn parameters per run (uniform in each range; the spec's seed)."""
    rng = np.random.default_rng(spec.seed)
    keys = list(spec.ranges)
    values = rng.uniform(
        [spec.ranges[k][0] for k in keys], [spec.ranges[k][1] for k in keys], (spec.runs, len(keys))
    )
    return [{k: float(round(v, 6)) for k, v in zip(keys, row, strict=True)} for row in values]


def plant_scenario(name: str, sample: dict[str, float], duration_s: float) -> dict[str, Any]:
    """The emulator scenario of one draw (tools/emulator/scenario.py's schema)."""
    model_error: dict[str, float] = {}
    if "payload_mass_scale" in sample:
        model_error["master_payload_mass_scale"] = sample["payload_mass_scale"]
        model_error["slave_payload_mass_scale"] = sample["payload_mass_scale"]
    for key in ("platform_mass_scale", "cable_stiffness_scale"):
        if key in sample:
            model_error[key] = sample[key]
    scenario: dict[str, Any] = {"name": name, "description": "Monte Carlo draw"}
    if model_error:
        scenario["model_error"] = model_error
    if "camera_latency_ms" in sample:
        scenario["camera"] = {"latency_ms": sample["camera_latency_ms"]}
    if sample.get("loss_probability", 0.0) > 0.0:
        scenario["faults"] = [
            {
                "kind": "loss",
                "link": "both",
                "direction": "both",
                "start_s": 0.0,
                "end_s": duration_s + 10.0,
                "probability": sample["loss_probability"],
            }
        ]
    return scenario


# ---------------------------------------------------------------------- one run, anywhere


@dataclass(frozen=True)
class SampleTask:
    """Everything one run needs, as plain data (it may travel to another machine)."""

    name: str
    cell_yaml: str
    task_yaml: str
    arm_file: str  # the model; workers need the same installation (or the same path)
    mode: str
    rest_s: float
    duration_s: float
    seed: int
    scenario: dict[str, Any]
    sample: dict[str, float] = field(default_factory=dict)


def run_sample(task: SampleTask) -> dict[str, Any]:
    """Run one draw in a temporary directory on free loopback ports; metrics and files back."""
    from rsi_controller.experiments.lab import run_metrics, with_controller
    from rsi_controller.experiments.ports import cell_on_free_ports
    from rsi_controller.experiments.scenarios import with_task
    from rsi_controller.recording import recording_parts
    from rsi_controller.service.session import RunSpec, run_session

    with tempfile.TemporaryDirectory(prefix="rsi-mc-") as tmp_name:
        tmp = Path(tmp_name)
        data = yaml.safe_load(task.cell_yaml)
        task_file = tmp / "task.yaml"
        task_file.write_text(task.task_yaml)
        data["task"]["file"] = str(task_file)
        arm = Path(task.arm_file)
        if not arm.is_file():  # another machine: its own copy of the packaged model
            arm = load_cell(default_cell_path()).model.arm_file
        data["model"]["arm_file"] = str(arm)
        (tmp / "cell.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
        cell = cell_on_free_ports(load_cell(tmp / "cell.yaml"), tmp, name="cell.ports.yaml")
        cell = with_controller(with_task(cell, rest_s=task.rest_s), mode=task.mode)
        scenario = tmp / "scenario.yaml"
        scenario.write_text(yaml.safe_dump(task.scenario, sort_keys=False))
        result = run_session(
            RunSpec(
                name=task.name,
                cell=cell,
                out_dir=tmp / "out",
                duration_s=task.duration_s,
                seed=task.seed,
                scenario=scenario,
            )
        )
        metrics = run_metrics(cell, result)
        files = {
            # Every part of the recording, keyed by its name after the run's.
            **{
                part.name[len(task.name) + 1 :]: part.read_bytes()
                for part in recording_parts(result.recording)
            },
            "truth.parquet": result.truth.read_bytes(),
            "log": result.log.read_bytes(),
        }
    return {
        "name": task.name,
        "sample": task.sample,
        "seed": task.seed,
        "metrics": metrics,
        "files": files,
        "wall_s": result.wall_s,
    }


# ---------------------------------------------------------------------- where runs run

Done = Callable[[dict[str, Any]], None]


def run_local(tasks: Sequence[SampleTask], jobs: int, done: Done) -> None:
    """The runs in ``jobs`` local worker processes (one after the other here with 1)."""
    if jobs <= 1:
        for t in tasks:
            done(run_sample(t))
        return
    from rsi_controller.experiments.lab import worker_pool

    with worker_pool(jobs) as pool:
        futures = [pool.submit(run_sample, t) for t in tasks]
        for f in as_completed(futures):
            done(f.result())


def run_on_ray(tasks: Sequence[SampleTask], address: str, done: Done) -> None:
    """The runs as Ray tasks on the cluster at ``address`` (one CPU each)."""
    try:
        import ray
    except ImportError:
        raise SweepError(
            "--ray needs Ray: pip install 'rsi-controller[ray]' (here and on the cluster)"
        ) from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(run_sample)
        pending = [remote.remote(t) for t in tasks]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                done(ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()


# ---------------------------------------------------------------------- the sweep


def tasks_for(spec: SweepSpec, cell: CellConfig) -> Iterator[SampleTask]:
    cell_yaml = cell.source.read_text()
    task_yaml = cell.task.file.read_text()
    for i, sample in enumerate(draw(spec)):
        name = f"mc_{i:04d}"
        yield SampleTask(
            name=name,
            cell_yaml=cell_yaml,
            task_yaml=task_yaml,
            arm_file=str(cell.model.arm_file),
            mode=spec.mode,
            rest_s=spec.rest_s,
            duration_s=spec.duration_s,
            seed=spec.seed + i,
            scenario=plant_scenario(name, sample, spec.duration_s),
            sample=sample,
        )


def _problems(metrics: dict[str, Any]) -> list[str]:
    out = []
    if metrics["controller"]["final_state"] not in ("stopped", None):
        out.append(f"ended {metrics['controller']['final_state']}")
    broke = [r for r, link in metrics["links"].items() if link.get("broke_off")]
    if broke:
        out.append(f"broke off {'/'.join(broke)}")
    if metrics["slave"]["limit_violations"]:
        out.append(f"{metrics['slave']['limit_violations']} limit violations")
    return out


def run_sweep(
    spec: SweepSpec,
    out_dir: Path,
    cell_path: Path | None = None,
    jobs: int = 1,
    ray_address: str | None = None,
    tracker: Tracker | None = None,
) -> dict[str, Any]:
    """Run the sweep; writes the runs' files, ``sweep.json``, ``sweep.md`` and ``sweep.png``."""
    tracker = tracker or NullTracker()
    cell = load_cell(cell_path or default_cell_path())
    tasks = list(tasks_for(spec, cell))
    out_dir.mkdir(parents=True, exist_ok=True)
    runs_dir = out_dir / "runs"
    runs_dir.mkdir(exist_ok=True)
    tracker.planned([(t.name, t.duration_s) for t in tasks])
    results: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()

    def done(r: dict[str, Any]) -> None:
        for suffix, blob in r.pop("files").items():
            (runs_dir / f"{r['name']}.{suffix}").write_bytes(blob)
        r["problems"] = _problems(r["metrics"])
        results[r["name"]] = r
        p = r["metrics"]["platform"]
        tracker.message(
            f"  {r['name']}: sway RMS {p['rms_xy_mm']:.3f} mm, yaw RMS "
            f"{p['rms_yaw_mrad']:.3f} mrad"
            + (f"  ({', '.join(r['problems'])})" if r["problems"] else "")
        )
        tracker.finished(r["name"], r["wall_s"])

    where = f"Ray cluster {ray_address}" if ray_address else f"{jobs} local process(es)"
    tracker.message(
        f"Monte Carlo sweep {spec.source.name}: {spec.runs} runs of {spec.duration_s:g} s, "
        f"mode {spec.mode}, on {where}"
    )
    if ray_address:
        run_on_ray(tasks, ray_address, done)
    else:
        run_local(tasks, jobs, done)
    ordered = [results[t.name] for t in tasks]
    summary = summarise(spec, ordered, time.perf_counter() - t0, where)
    (out_dir / "sweep.json").write_text(
        json.dumps({**summary, "runs": ordered}, indent=2, default=json_default)
    )
    (out_dir / "sweep.md").write_text(sweep_table(spec, ordered, summary) + "\n")
    summary["figure"] = plots.scatter_figure(
        {k: [r["sample"][k] for r in ordered] for k in spec.ranges},
        [r["metrics"]["platform"]["rms_xy_mm"] for r in ordered],
        [bool(r["problems"]) for r in ordered],
        out_dir / "sweep.png",
        f"Monte Carlo sweep: {spec.runs} runs, mode {spec.mode} (red: a problem)",
        "platform sway RMS [mm]",
    ).name
    return summary


def _stats(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    return {
        "median": round(float(np.median(v)), 4),
        "p90": round(float(np.percentile(v, 90)), 4),
        "worst": round(float(v.max()), 4),
    }


def summarise(
    spec: SweepSpec, runs: Sequence[dict[str, Any]], wall_s: float, where: str
) -> dict[str, Any]:
    plat = [r["metrics"]["platform"] for r in runs]
    return {
        "sweep": str(spec.source),
        "runs_total": len(runs),
        "mode": spec.mode,
        "seed": spec.seed,
        "duration_s": spec.duration_s,
        "ranges": {k: list(v) for k, v in spec.ranges.items()},
        "where": where,
        "wall_s": round(wall_s, 1),
        "clean_runs": sum(1 for r in runs if not r["problems"]),
        "sway_rms_mm": _stats([p["rms_xy_mm"] for p in plat]),
        "sway_peak_mm": _stats([p["peak_xy_mm"] for p in plat]),
        "yaw_rms_mrad": _stats([p["rms_yaw_mrad"] for p in plat]),
        "saturated_cycles": _stats([r["metrics"]["slave"]["saturated_cycles"] for r in runs]),
    }


def sweep_table(spec: SweepSpec, runs: Sequence[dict[str, Any]], summary: dict[str, Any]) -> str:
    keys = list(spec.ranges)
    head = [
        f"# Monte Carlo sweep ({spec.source.name})",
        "",
        f"{summary['runs_total']} runs, mode {spec.mode}, {spec.duration_s:g} s each (rest "
        f"{spec.rest_s:g} s), seed {spec.seed}, on {summary['where']}, {summary['wall_s']:.0f} s "
        f"wall; {summary['clean_runs']} clean.",
        "",
        "| | median | p90 | worst |",
        "|---|---|---|---|",
    ]
    for label, key in (
        ("sway RMS [mm]", "sway_rms_mm"),
        ("sway peak [mm]", "sway_peak_mm"),
        ("yaw RMS [mrad]", "yaw_rms_mrad"),
        ("saturated cycles", "saturated_cycles"),
    ):
        s = summary[key]
        head.append(f"| {label} | {s['median']:g} | {s['p90']:g} | {s['worst']:g} |")
    cols = [f"{k} [{PARAMETERS[k][0]}]" if PARAMETERS[k][0] else k for k in keys]
    head += [
        "",
        "| run | " + " | ".join(cols) + " | sway RMS [mm] | yaw RMS [mrad] | problems |",
        "|---" * (len(cols) + 4) + "|",
    ]
    for r in runs:
        p = r["metrics"]["platform"]
        vals = " | ".join(f"{r['sample'][k]:.4g}" for k in keys)
        head.append(
            f"| {r['name']} | {vals} | {p['rms_xy_mm']:.3f} | {p['rms_yaw_mrad']:.3f} | "
            f"{', '.join(r['problems']) or '-'} |"
        )
    return "\n".join(head)
