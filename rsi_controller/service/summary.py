"""The service's state in one summary (logged every summary period and at the end)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from rsi_controller.service.ahead import ahead_summary

if TYPE_CHECKING:
    from rsi_controller.service.core import ServiceCore


def core_summary(core: ServiceCore) -> dict[str, Any]:
    est = core.estimator
    diag = core.last_diag
    platform = {}
    if est.frames:
        view = est.estimate(0.0)
        platform = {
            "x_mm": round(float(view.position[0]) * 1e3, 2),
            "y_mm": round(float(view.position[1]) * 1e3, 2),
            "yaw_mrad": round(view.yaw * 1e3, 3),
            "speed_mm_s": round(float(np.hypot(*view.velocity[:2])) * 1e3, 2),
        }
    return {
        "state": core.safety.state.value,
        "platform": platform,
        "cause": core.safety.first_cause,
        "task_t_s": round(core.task_t, 3),
        "camera": {
            "ok": core.camera_ok,
            "frames": est.frames,
            "invalid": core.camera_invalid,
            "rejected": est.rejected,
            "implausible": core.camera_sequence.implausible,
            "restarts": core.camera_sequence.restarts,
            "feedback_scale": round(core.feedback_scale, 3),
        },
        "solver": {
            "status": getattr(diag, "status", None),
            "solve_us": round(getattr(diag, "solve_time_s", 0.0) * 1e6, 1),
            "unmet_rms": round(math.sqrt(core.unmet_sq_sum / max(core.unmet_n, 1)), 6),
            "saturated_cycles": core.saturated_cycles,
            "fallback_cycles": core.fallback_cycles,
            "guard_check_failures": core.guard_problems,
            "preview": pv.summary() if (pv := core.compensator.preview) else None,
            "replan": rp.summary() if (rp := core.replanner) else None,
            "identification": core.compensator.identification_summary(),
        },
        "links": {name: ch.monitor.summary() for name, ch in core.channels.items()},
        "compute_ahead": ahead_summary(core),
    }
