"""Soak: the controller against the emulator in real time for an hour; memory, lateness, drift.

Run from the repository root (it takes ``--duration`` seconds of wall time):

    nice -n 10 python3 benchmarks/soak.py [--duration 3600] [--motion-s 1800]
                                          [--sched-fifo 80] [--set controller.KEY=VALUE ...]
                                          [--out benchmarks/results/soak.json]

One session, the way a cell runs it: ``rsi-controller run CELL --record FILE --log-format json``
in its own process against ``python -m rsi_emulator CELL --realtime`` in another, on a copy of
the default cell on free loopback ports, controller mode ``ff+fb`` (the slave solves its QP and
uses the camera on every packet). The master first repeats the car-dusting task for
``--motion-s`` seconds, then rests until the end, so both the moving and the resting service
are soaked.

Measured and saved:

* late replies, invalid replies and break-offs as the emulated KRCs count them (reply after the
  one-cycle deadline), with the latency percentiles of the whole run;
* the controller's resident memory (VmRSS from /proc) sampled every ``--rss-every`` seconds:
  at start (after ``--warmup-s`` of running, when the pools and caches are filled), at the end
  and its peak; the target is a growth under 1 MB;
* slave joint drift on the emulator's ground truth: the slave's joint positions at the end of
  the master's motion and at the end of the run (the resting master should leave the slave
  where it was), and against the slave's start pose;
* the platform's peak and RMS sway, the safety transitions and the final state.

The machine is shared with other work during a soak; the load average before and after (and
every minute) is saved with the figures so lateness can be judged against it. On a starved
machine a real KRC's Timeout (100 late cycles in a row) and the service's link-silence check
(80 cycles here) end the session long before the hour; ``--krc-timeout-cycles`` and
``--link-silent-cycles`` raise them so the soak measures memory and drift over the whole hour,
and every late reply is still counted as the KRC sees it.

``--sched-fifo PRIO`` runs the soak the way the sensor PC runs the service: the copied cell asks
for ``service.realtime.sched_fifo_priority: PRIO`` (the service applies it itself and logs what
was granted), and the emulator, which plays the two KRCs (real-time machines of their own in a
cell), runs under ``chrt -f PRIO``. Both wait in ``select`` between packets, so neither can hold a
core; the kernel's real-time throttling leaves the rest of the machine its share regardless.
Needs ``CAP_SYS_NICE``. ``--set SECTION.KEY=VALUE`` (repeatable; the value is read as YAML)
changes one setting of the copied cell, e.g. ``--set controller.homing_time_constant_s=10``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rsi_controller.analysis.metrics import open_truth

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_latency import (  # noqa: E402  (the same process handling as the latency benchmark)
    CONTROLLER_CMD,
    BenchError,
    _controller_log,
    _spawn,
    _terminate,
    _wait_for,
)
from e2e_helpers import write_cell  # noqa: E402

from rsi_controller.config import default_cell_path, load_cell  # noqa: E402

RSS_TARGET_KB = 1024
#: The master counts as resting below this joint speed (ground truth), rad/s.
MASTER_AT_REST_RAD_S = 1e-4
#: The car-dusting manoeuvre's length (krc_config/tasks/car_dusting.yaml) plus a pause.
TASK_FILE = REPO / "krc_config" / "tasks" / "car_dusting.yaml"
REST_S = 5.0


def repeated_task(path: Path, motion_s: float) -> float:
    """A keyframe task repeating the car-dusting manoeuvre for about ``motion_s``; its length."""
    data = yaml.safe_load(TASK_FILE.read_text())
    frames = data["keyframes"]
    one = float(frames[-1]["t"])
    pause = 2.0
    reps = max(1, int(motion_s // (one + pause)))
    out = []
    for r in range(reps):
        base = r * (one + pause)
        out.extend({"t": round(base + float(f["t"]), 6), "q_deg": f["q_deg"]} for f in frames)
    path.write_text(yaml.safe_dump({"format": "keyframes", "keyframes": out}, sort_keys=False))
    return float(out[-1]["t"])


def parse_setting(text: str) -> tuple[list[str], Any]:
    """``"controller.homing_time_constant_s=10"`` -> (["controller", "homing_time_constant_s"], 10)."""
    key, sep, value = text.partition("=")
    path = key.strip().split(".")
    if not sep or len(path) < 2 or not all(path):
        raise argparse.ArgumentTypeError(f"expected SECTION.KEY=VALUE, got {text!r}")
    return path, yaml.safe_load(value)


def apply_setting(data: dict[str, Any], path: list[str], value: Any) -> None:
    """Set one existing setting of a cell file; a misspelt key is an error, not a new key."""
    node: Any = data
    for part in path[:-1]:
        if not isinstance(node, dict) or part not in node:
            raise BenchError(f"--set {'.'.join(path)}: the cell has no section {part!r}")
        node = node[part]
    if not isinstance(node, dict):
        raise BenchError(f"--set {'.'.join(path)}: {path[-2]!r} is not a section")
    node[path[-1]] = value


def make_cell(
    work: Path,
    motion_s: float,
    link_silent_cycles: int | None,
    mode: str = "ff+fb",
    settings: Sequence[tuple[list[str], Any]] = (),
    sched_fifo: int = 0,
) -> tuple[Path, float]:
    default_silence = yaml.safe_load(default_cell_path().read_text())["safety"][
        "link_silent_cycles"
    ]
    write_cell(
        work,
        rest_s=REST_S,
        task="default",
        controller={"mode": mode},
        safety={"link_silent_cycles": link_silent_cycles or default_silence},
    )
    path = work / "cell.yaml"
    data = yaml.safe_load(path.read_text())
    task_path = work / "soak_task.yaml"
    length = repeated_task(task_path, motion_s)
    data["task"]["file"] = str(task_path)
    if sched_fifo:
        data["service"]["realtime"]["sched_fifo_priority"] = sched_fifo
    for key, value in settings:
        apply_setting(data, key, value)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    load_cell(path)  # a setting the cell refuses fails here, before anything runs
    return path, length


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def drift_figures(truth: Path, motion_end_s: float, slave_start_deg: list[float]) -> dict[str, Any]:
    with open_truth(truth) as rec:
        t = np.asarray(rec["t"], dtype=float)
        slave = np.degrees(np.asarray(rec["slave_q"], dtype=float))
        master_qd = np.asarray(rec["master_qd"], dtype=float)
        pq = np.asarray(rec["platform_q"], dtype=float)
    if t.size == 0:
        return {}
    # The task advances per answered master packet, so on a starved machine it ends later than
    # planned: the rest begins where the master really stopped moving (ground truth).
    moving = np.flatnonzero(np.abs(master_qd).max(axis=1) > MASTER_AT_REST_RAD_S)
    k_end_motion = int(moving[-1] + 1) if moving.size else 0
    k_end_motion = min(max(k_end_motion, int(np.searchsorted(t, motion_end_s))), t.size - 1)
    rest_drift = slave[-1] - slave[k_end_motion]
    rest_s = float(t[-1] - t[k_end_motion])
    xy = np.hypot(pq[:, 0], pq[:, 1]) * 1e3
    return {
        "run_s": float(t[-1]),
        "motion_end_s": float(t[k_end_motion]),
        "rest_s": rest_s,
        "slave_deg_at_motion_end": [round(float(x), 4) for x in slave[k_end_motion]],
        "slave_deg_at_end": [round(float(x), 4) for x in slave[-1]],
        "slave_drift_while_master_rests_deg": [round(float(x), 4) for x in rest_drift],
        "slave_drift_rate_deg_per_min": [
            round(float(x) / max(rest_s / 60.0, 1e-9), 5) for x in rest_drift
        ],
        "slave_end_minus_start_pose_deg": [
            round(float(a - b), 4) for a, b in zip(slave[-1], slave_start_deg, strict=True)
        ],
        "platform_xy_peak_mm": round(float(xy.max()), 4),
        "platform_xy_rms_mm": round(float(np.sqrt(np.mean(xy**2))), 4),
        "platform_xy_peak_last_10min_mm": round(float(xy[t >= t[-1] - 600.0].max()), 4),
    }


def run_soak(
    duration_s: float,
    motion_s: float,
    work: Path,
    rss_every_s: float,
    warmup_s: float,
    link_silent_cycles: int | None = None,
    krc_timeout_cycles: int | None = None,
    mode: str = "ff+fb",
    settings: Sequence[tuple[list[str], Any]] = (),
    sched_fifo: int = 0,
) -> dict[str, Any]:
    cell, motion_len = make_cell(work, motion_s, link_silent_cycles, mode, settings, sched_fifo)
    scenario = work / "soak_scenario.yaml"
    scenario.write_text(
        "name: soak\ncamera: {noise_mm: 0.3, noise_mrad: 0.2}\n"
        + (f"krc: {{timeout_cycles: {krc_timeout_cycles}}}\n" if krc_timeout_cycles else "")
    )
    cell_data = yaml.safe_load(cell.read_text())
    slave_start = [float(x) for x in cell_data["links"]["slave"]["start_pose_deg"]]
    summary_path, truth = work / "emulator.json", work / "truth.parquet"
    ctrl_log, emu_log, recording = work / "controller.log", work / "emulator.log", work / "soak.rec"
    result: dict[str, Any] = {
        "duration_s": duration_s,
        "motion_s": round(motion_len + REST_S, 3),
        "controller_mode": mode,
        "settings": {".".join(k): v for k, v in settings},
        "sched_fifo_priority": sched_fifo,
        "link_silent_cycles": cell_data["safety"]["link_silent_cycles"],
        "krc_timeout_cycles": krc_timeout_cycles,
        "load_avg_before": list(os.getloadavg()),
        "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    controller = _spawn(
        [
            sys.executable,
            "-c",
            CONTROLLER_CMD,
            "run",
            str(cell),
            "--record",
            str(recording),
            "--log-format",
            "json",
        ],
        ctrl_log,
    )
    samples: list[tuple[float, int]] = []
    loads: list[tuple[float, float]] = []
    try:
        _wait_for(controller, ctrl_log, '"event": "listening"', timeout_s=120.0)
        emulator = _spawn(
            [
                *(["chrt", "-f", str(sched_fifo)] if sched_fifo else []),
                sys.executable,
                "-m",
                "rsi_emulator",
                str(cell),
                "--realtime",
                "--scenario",
                str(scenario),
                "--duration",
                f"{duration_s:g}",
                "--summary",
                str(summary_path),
                "--record",
                str(truth),
                "--log-level",
                "warning",
            ],
            emu_log,
        )
        t0 = time.monotonic()
        while emulator.poll() is None:
            kb = rss_kb(controller.pid)
            now = round(time.monotonic() - t0, 1)
            if kb is not None:
                samples.append((now, kb))
            if not loads or now - loads[-1][0] >= 60.0:
                loads.append((now, os.getloadavg()[0]))
            if time.monotonic() - t0 > duration_s + 600.0:
                _terminate(emulator, 10.0)
                raise BenchError("the emulator did not finish in time")
            time.sleep(rss_every_s)
        result["emulator_rc"] = emulator.returncode
        kb = rss_kb(controller.pid)
        if kb is not None:
            samples.append((round(time.monotonic() - t0, 1), kb))
    finally:
        result["controller_rc"] = _terminate(controller, 30.0)
    result["finished_utc"] = datetime.now(UTC).isoformat(timespec="seconds")
    result["load_avg_after"] = list(os.getloadavg())
    if not summary_path.is_file():
        raise BenchError(f"no emulator summary:\n{emu_log.read_text(errors='replace')[-2000:]}")
    summary = json.loads(summary_path.read_text())
    result["krc"] = {
        role: {
            k: summary["links"][role].get(k)
            for k in ("packets", "replies", "late", "invalid", "broke_off", "reason", "latency_us")
        }
        for role in ("master", "slave")
    }
    result["emulator_cycles"] = summary.get("cycles")
    result["controller"] = _controller_log(ctrl_log)
    after_warmup = [kb for t, kb in samples if t >= warmup_s]
    if after_warmup:
        result["rss_kb"] = {
            "start": after_warmup[0],
            "end": after_warmup[-1],
            "peak": max(after_warmup),
            "growth": after_warmup[-1] - after_warmup[0],
            "target_growth_under": RSS_TARGET_KB,
            "warmup_s": warmup_s,
            "first_sample": samples[0][1],
        }
    result["rss_samples"] = samples[:: max(1, len(samples) // 200)]
    result["load_avg_1min_every_minute"] = loads
    if truth.is_file():
        result["truth"] = drift_figures(truth, motion_len + REST_S, slave_start)
    return result


def print_result(r: dict[str, Any]) -> None:
    print(f"soak: {r['duration_s']:g} s, master moving for the first {r['motion_s']:g} s")
    for role, k in r["krc"].items():
        print(
            f"  {role:6s} packets {k['packets']}  replies {k['replies']}  late {k['late']}  "
            f"invalid {k['invalid']}  broke off {k['broke_off']}  latency_us {k['latency_us']}"
        )
    rss = r.get("rss_kb", {})
    if rss:
        verdict = "ok" if rss["growth"] < RSS_TARGET_KB else "OVER TARGET"
        print(
            f"  controller RSS: start {rss['start']} kB, end {rss['end']} kB, peak {rss['peak']}"
            f" kB, growth {rss['growth']} kB ({verdict}, target < {RSS_TARGET_KB} kB)"
        )
    tr = r.get("truth", {})
    if tr:
        print(f"  slave drift while the master rests ({tr['rest_s']:.0f} s), deg:")
        print(f"    {tr['slave_drift_while_master_rests_deg']}")
        print(f"  slave end minus start pose, deg: {tr['slave_end_minus_start_pose_deg']}")
        print(
            f"  platform sway: peak {tr['platform_xy_peak_mm']} mm, rms {tr['platform_xy_rms_mm']}"
            f" mm, peak in the last 10 min {tr['platform_xy_peak_last_10min_mm']} mm"
        )
    c = r["controller"]
    print(f"  controller final state {c['state']} ({c['cause']}), late {c['own_late']}")
    print(f"  load average before {r['load_avg_before']}, after {r['load_avg_after']}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="seconds (default 3600)")
    ap.add_argument(
        "--motion-s", type=float, default=None, help="master motion (default: half the duration)"
    )
    ap.add_argument("--rss-every", type=float, default=5.0, help="RSS sample period, s")
    ap.add_argument("--warmup-s", type=float, default=60.0, help="RSS start is taken after this")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "soak.json")
    ap.add_argument("--work", type=Path, default=None, help="keep the run's files here")
    ap.add_argument(
        "--link-silent-cycles", type=int, default=None, help="default: the default cell's"
    )
    ap.add_argument(
        "--reanalyse",
        action="store_true",
        help="recompute the drift of --out from --work/truth.npz",
    )
    ap.add_argument("--mode", default="ff+fb", choices=("ff", "fb", "ff+fb"), help="controller")
    ap.add_argument(
        "--krc-timeout-cycles", type=int, default=None, help="the KRCs' Timeout (default: 100)"
    )
    ap.add_argument(
        "--sched-fifo",
        type=int,
        default=0,
        metavar="PRIO",
        help="run the service and the emulator under SCHED_FIFO at PRIO (needs CAP_SYS_NICE)",
    )
    ap.add_argument(
        "--set",
        dest="settings",
        type=parse_setting,
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change one setting of the copied cell (repeatable; VALUE is YAML)",
    )
    args = ap.parse_args(argv)
    motion = args.motion_s if args.motion_s is not None else args.duration / 2
    if args.reanalyse:
        saved = json.loads(args.out.read_text())
        cell = yaml.safe_load((args.work / "cell.yaml").read_text())
        start = [float(x) for x in cell["links"]["slave"]["start_pose_deg"]]
        saved["truth"] = drift_figures(args.work / "truth.npz", saved["motion_s"], start)
        args.out.write_text(json.dumps(saved, indent=2, default=_json_default) + "\n")
        print_result(saved)
        return 0
    work = args.work or Path(tempfile.mkdtemp(prefix="rsi-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        result = run_soak(
            args.duration,
            motion,
            work,
            args.rss_every,
            args.warmup_s,
            args.link_silent_cycles,
            args.krc_timeout_cycles,
            args.mode,
            args.settings,
            args.sched_fifo,
        )
    except BenchError as exc:
        print(f"soak: {exc}", file=sys.stderr)
        return 2
    result["command"] = " ".join(["python3", "benchmarks/soak.py", *(argv or sys.argv[1:])])
    result["machine"] = {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    result["work_dir"] = str(work)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=_json_default) + "\n")
    print_result(result)
    print(f"saved {args.out}")
    return 0


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    raise TypeError(type(obj).__name__)


if __name__ == "__main__":
    sys.exit(main())
