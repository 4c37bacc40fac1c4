"""``rsi-controller report``: figures and link statistics from any controller recording.

A recording (``*.controller.parquet``) is what the service saw and did each cycle, on the
emulator or on the real cell. Time is the KRC's clock (IPOC), which is the cell's time in both
cases. When the emulator's ground truth (``<name>.truth.parquet``) lies next to it, the platform
figure shows it with the camera estimate; otherwise (real hardware) the camera estimate is all
there is, and the figure says so. Joints are the measured (AIPos) and the commanded positions.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rsi_controller.analysis import plots
from rsi_controller.analysis.metrics import (
    Truth,
    controller_metrics,
    json_default,
    limit_violations,
    link_statistics,
    load_truth,
    platform_metrics,
    recording_time,
)
from rsi_controller.config import CellConfig
from rsi_controller.errors import RsiControllerError
from rsi_controller.protocol.rsi import LATE_FRACTION
from rsi_controller.recording import LINKS, SUFFIX, RecordingCutShort, read_recording

FloatArray = NDArray[np.float64]


class ReportError(RsiControllerError, ValueError):
    """A file given to the report is not a usable recording."""


def run_name(recording: Path) -> str:
    name = recording.name
    return name[: -len(SUFFIX)] if name.endswith(SUFFIX) else recording.stem


def truth_path(recording: Path) -> Path:
    return recording.with_name(run_name(recording) + ".truth.parquet")


def camera_view(rows: np.ndarray) -> Truth | None:
    """The platform as the controller saw it (camera estimate on the slave's cycles), in the
    shape of the ground truth so the same figures draw it; cycles without a valid estimate are
    gaps (NaN). None when the recording holds no valid camera estimate at all."""
    slave = rows[rows["link"] == LINKS.index("slave")]
    if slave.size == 0 or not np.any(slave["camera_valid"]):
        return None
    valid = slave["camera_valid"]
    t = recording_time(slave["ipoc"])
    xyz = np.where(valid[:, None], slave["camera_position"], np.nan)
    yaw = np.where(valid, slave["camera_yaw"], np.nan)
    twist = np.zeros((slave.size, 6))
    vel = np.where(valid[:, None], slave["camera_velocity"], np.nan)
    twist[:, 0], twist[:, 1], twist[:, 5] = vel[:, 0], vel[:, 1], vel[:, 2]
    return Truth(
        t=t,
        xyz=xyz,
        yaw=yaw,
        twist=twist,
        master_q=np.zeros((slave.size, 6)),
        slave_q=slave["q_actual"],
        slave_qd=slave["qd_cmd"],
    )


def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else 0.0


def _camera_sway(view: Truth) -> dict[str, float]:
    ok = np.isfinite(view.xyz[:, 0]) & np.isfinite(view.yaw)
    xy = np.hypot(view.xyz[ok, 0], view.xyz[ok, 1]) * 1e3
    yaw = view.yaw[ok] * 1e3
    return {
        "rms_xy_mm": round(_rms(xy), 3),
        "peak_xy_mm": round(float(xy.max(initial=0.0)), 3),
        "rms_yaw_mrad": round(_rms(yaw), 4),
        "peak_yaw_mrad": round(float(np.abs(yaw).max(initial=0.0)), 4),
        "valid_share": round(float(np.mean(ok)), 4),
    }


def report_one(
    recording: Path,
    out_dir: Path,
    cell: CellConfig | None = None,
) -> dict[str, Any]:
    """Figures and statistics of one recording into ``out_dir`` (files prefixed by its name).

    A part of it that could not be read (a killed recorder's last) is left out: what was lost
    is under ``lost`` and the first of the notes."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = _report_one(recording, out_dir, cell)
    lost: list[str] = []
    for w in caught:
        if issubclass(w.category, RecordingCutShort):
            if str(w.message) not in lost:  # each reader of the recording warns
                lost.append(str(w.message))
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    if lost:
        out["lost"] = lost
        out["notes"][:0] = [f"lost part: {m}" for m in lost]
    return out


def _report_one(recording: Path, out_dir: Path, cell: CellConfig | None) -> dict[str, Any]:
    try:
        header, rows = read_recording(recording)
    except ValueError as exc:
        raise ReportError(str(exc)) from None
    name = run_name(recording)
    out: dict[str, Any] = {
        "recording": str(recording),
        "run": name,
        "header": {k: v for k, v in header.items() if k != "format"},
        "rows": int(rows.size),
        "figures": [],
        "notes": [],
    }
    if rows.size == 0:
        out["notes"].append("the recording holds no cycles")
        return out
    steps = [np.diff(rows[rows["link"] == i]["ipoc"].astype(np.int64)) for i in range(len(LINKS))]
    steps_all = (
        np.concatenate([s for s in steps if s.size])
        if any(s.size for s in steps)
        else np.array([12])
    )
    cycle_ms = float(np.median(steps_all[steps_all > 0])) if np.any(steps_all > 0) else 12.0
    cycle_s = cycle_ms / 1e3
    out["cycle_ms"] = cycle_ms
    out["links"] = link_statistics(rows, cycle_s, LATE_FRACTION)
    out["controller"] = controller_metrics(recording)
    slave = rows[rows["link"] == LINKS.index("slave")]
    master = rows[rows["link"] == LINKS.index("master")]

    truth_file = truth_path(recording)
    truth = load_truth(truth_file) if truth_file.is_file() else None
    view = camera_view(rows)
    if truth is not None:
        out["platform"] = {
            "source": f"emulator ground truth ({truth_file.name})",
            **platform_metrics(truth),
        }
    elif view is not None:
        out["platform"] = {
            "source": "camera estimate (no ground truth: real cell)",
            **_camera_sway(view),
        }
    else:
        out["notes"].append("no ground truth and no valid camera estimate: no platform figure")
    if view is not None:
        out["camera"] = _camera_sway(view)
    lines = []
    if truth is not None:
        lines.append(("emulator ground truth", truth))
    if view is not None:
        lines.append(("camera estimate (controller)", view))
    if lines:
        what = (
            "ground truth and camera estimate"
            if truth is not None
            else "camera estimate only (no ground truth)"
        )
        out["figures"].append(
            plots.platform_figure(
                lines, out_dir / f"{name}.platform.png", f"{name}: platform, {what}"
            ).name
        )

    limits = cell.limits if cell is not None else None
    for role, arm_rows in (("slave", slave), ("master", master)):
        if arm_rows.size == 0:
            continue
        t = recording_time(arm_rows["ipoc"])
        arm_limits = None if limits is None else getattr(limits, role)
        series = [
            (f"{role} measured (AIPos)", t, arm_rows["q_actual"]),
            (f"{role} commanded", t, arm_rows["q_cmd"]),
        ]
        out["figures"].append(
            plots.joints_figure(
                series,
                out_dir / f"{name}.{role}_joints.png",
                f"{name}: {role} joints",
                arm_limits,
                arm=role,
            ).name
        )
        if limits is not None:
            hard = getattr(limits, f"hard_{role}")
            out.setdefault("limit_violations", {})[role] = limit_violations(
                arm_rows["q_actual"], arm_rows["qd_cmd"], getattr(limits, role), hard
            )

    out["figures"].append(
        plots.link_figure(
            {
                role: (recording_time(r["ipoc"]), r["latency_us"].astype(float), r["ipoc"])
                for role, r in (("master", master), ("slave", slave))
                if r.size
            },
            out_dir / f"{name}.link.png",
            f"{name}: RSI links (receive -> send, IPOC)",
            LATE_FRACTION * cycle_ms * 1e3,
            cycle_ms,
        ).name
    )
    if slave.size:
        active = np.isin(slave["state"], ("running", "degraded"))
        t = recording_time(slave["ipoc"])
        unmet = np.linalg.norm(slave["unmet"], axis=1)
        out["figures"].append(
            plots.series_figure(
                [
                    (
                        "uncancelled momentum |(px, py, Lz)|",
                        t[active],
                        np.maximum(unmet[active], 1e-9),
                    )
                ],
                out_dir / f"{name}.unmet.png",
                f"{name}: momentum the slave could not cancel",
                "uncancelled momentum [N s, N m s]",
                log_y=True,
                xlabel="time [s] (KRC clock)",
            ).name
        )
    return out


def format_summary(entry: dict[str, Any]) -> str:
    """A few lines per recording for the terminal and ``report.txt``."""
    lines = [f"{entry['run']}: {entry['rows']} rows ({entry['recording']})"]
    for note in entry.get("notes", []):
        lines.append(f"  note: {note}")
    for role, s in entry.get("links", {}).items():
        lat = s["latency_us"]
        lines.append(
            f"  {role:6} {s['packets']} packets over {s['duration_s']:.1f} s, IPOC step "
            f"{s['ipoc_step_ms']} ms, {s['ipoc_gaps']} gaps ({s['ipoc_missing_cycles']} "
            f"cycles missing), latency p50/p99/p99.9/max {lat['p50']:.0f}/"
            f"{lat['p99']:.0f}/{lat['p999']:.0f}/{lat['max']:.0f} us, {s['late']} late "
            f"(> {s['late_threshold_us'] / 1e3:.0f} ms), Delay max {s['delay_max']}"
        )
    if "platform" in entry:
        p = entry["platform"]
        lines.append(
            f"  platform ({p['source']}): sway RMS {p['rms_xy_mm']:.3f} mm, peak "
            f"{p['peak_xy_mm']:.3f} mm; yaw RMS {p['rms_yaw_mrad']:.4f} mrad"
        )
    c = entry.get("controller")
    if c:
        lines.append(
            f"  slave solver: {c['saturated_cycles']} saturated, {c['fallback_cycles']} "
            f"fallback cycles, unmet momentum RMS {c['unmet_momentum_rms']:.3g}, solve "
            f"p50 {c['solve_us_p50']} us; states {', '.join(c['states'])}"
        )
    if "limit_violations" in entry:
        lines.append(
            "  limit violations (cycles): "
            + ", ".join(f"{k} {v}" for k, v in entry["limit_violations"].items())
        )
    if entry.get("figures"):
        lines.append("  figures: " + ", ".join(entry["figures"]))
    return "\n".join(lines)


def report(
    recordings: Sequence[Path],
    out_dir: Path,
    cell: CellConfig | None = None,
) -> dict[str, Any]:
    """Report every recording into ``out_dir``; writes ``report.json`` and ``report.txt``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [run_name(r) for r in recordings]
    if len(set(names)) != len(names):
        raise ReportError(
            "recordings with the same run name would overwrite each other's "
            "figures: " + ", ".join(sorted({n for n in names if names.count(n) > 1}))
        )
    entries = [report_one(r, out_dir, cell) for r in recordings]
    result = {"recordings": entries}
    (out_dir / "report.json").write_text(json.dumps(result, indent=2, default=json_default))
    (out_dir / "report.txt").write_text("\n\n".join(format_summary(e) for e in entries) + "\n")
    return result


__all__ = [
    "ReportError",
    "camera_view",
    "format_summary",
    "report",
    "report_one",
    "run_name",
    "truth_path",
]
