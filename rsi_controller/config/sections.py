"""One reader per section of the cell file, each returning its dataclass (or recording errors)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import yaml

from rsi_controller.config.reader import (
    _DEG,
    _bool,
    _choice,
    _choice_int,
    _float,
    _int,
    _int_list,
    _ip,
    _path_in,
    _Section,
    _str,
    _vec,
    _vec_ok,
)
from rsi_controller.config.schema import (
    CableConfig,
    CameraConfig,
    ControllerConfig,
    IdentificationConfig,
    LimitsConfig,
    MetricsConfig,
    ModelConfig,
    Payload,
    PlatformConfig,
    PreviewConfig,
    RealtimeConfig,
    RigidPart,
    SafetyConfig,
    ServiceConfig,
    TaskConfig,
)
from rsi_controller.types import (
    AXIS_NAMES,
    RSI_TYPES,
    JointLimits,
    LinkConfig,
    Pose,
    RsiField,
    Vec3,
)


def _rsi_fields(sec: _Section, key: str, receive: bool) -> tuple[RsiField, ...]:
    out: list[RsiField] = []
    for i, item, line in sec.items(key):
        path = f"{sec.key_path(key)}[{i}]"
        sub = _Section(item, path, line, sec.errors)
        tag = sub.get("tag", _str)
        default_type = {"Stop": "BOOL", "DEF_Delay": "LONG"}.get(tag or "", "DOUBLE")
        ftype = sub.get("type", _choice(*RSI_TYPES), default_type)
        default_indx = "INTERNAL" if (tag or "").startswith("DEF_") else str(len(out) + 1)
        indx = str(
            sub.get("indx", lambda v: str(_int(1, 64)(v)) if v != "INTERNAL" else v, default_indx)
        )
        holdon = sub.get("holdon", _int(0, 1), None) if receive else None
        if not receive and "holdon" in sub.data:
            sub.error("holdon", "only RECEIVE elements have HOLDON")
        sub.done()
        if tag:
            out.append(RsiField(tag=tag, type=ftype or "DOUBLE", indx=indx, holdon=holdon))
    return tuple(out)


def _link(top: _Section, name: str) -> LinkConfig | None:
    sec = top.section(name)
    role = sec.get("role", _choice("master", "slave"))
    cfg_mode = sec.get("correction_mode", _choice("relative", "absolute"), "relative")
    send = _rsi_fields(sec, "send", receive=False)
    receive_raw = _rsi_fields(sec, "receive", receive=True)
    expected_holdon = 0 if cfg_mode == "relative" else 1
    receive: list[RsiField] = []
    for i, f in enumerate(receive_raw):
        if f.tag.startswith("AK.") and f.holdon is not None and f.holdon != expected_holdon:
            sec.errors.append(
                f"{sec.key_path('receive')}[{i}].holdon (line {sec.line_of('receive')}): "
                f"must be {expected_holdon} for correction_mode {cfg_mode!r} (relative -> 0: a late "
                f"cycle applies no increment; absolute -> 1: a late cycle keeps the offset), "
                f"got {f.holdon}"
            )
        holdon = (
            f.holdon
            if f.holdon is not None
            else (expected_holdon if f.tag.startswith("AK.") else 0)
        )
        receive.append(RsiField(f.tag, f.type, f.indx, holdon))
    tags = [f.tag for f in receive]
    for axis in AXIS_NAMES:
        if f"AK.{axis}" not in tags:
            sec.error("receive", f"must contain AK.{axis} (axis corrections), it does not")
    if send and not any(f.tag == "DEF_AIPos" for f in send):
        sec.error("send", "must contain DEF_AIPos (the controller needs the actual axes)")
    for label, fields in (("send", send), ("receive", tuple(receive))):
        seen: dict[str, str] = {}
        for f in fields:
            if f.indx != "INTERNAL":
                if f.indx in seen:
                    sec.error(
                        label, f"channel INDX {f.indx} used by both {seen[f.indx]} and {f.tag}"
                    )
                seen[f.indx] = f.tag
        dup = {f.tag for f in fields if [g.tag for g in fields].count(f.tag) > 1}
        if dup:
            sec.error(label, f"tags listed twice: {sorted(dup)}")
    link = LinkConfig(
        name=name,
        role=role,
        listen_host=sec.get("listen_host", _ip, "0.0.0.0"),
        listen_port=sec.get("listen_port", _int(1, 65535)),
        krc_ip=sec.get("krc_ip", _ip),
        sentype=sec.get("sentype", _str, "ImFree"),
        cycle_ms=sec.get("cycle_ms", lambda v: int(_choice_int(4, 12)(v)), 12),
        correction_mode=cfg_mode,
        timeout_cycles=sec.get("timeout_cycles", _int(1, 10000), 100),
        precision=sec.get("precision", _int(1, 9), 6),
        send=send,
        receive=tuple(receive),
        start_pose=sec.get("start_pose_deg", _vec(6, _float(-360, 360), _DEG)),
        rsi_version=sec.get("rsi_version", _choice_int(3, 4, 5), 3),
    )
    sec.done()
    if role is not None and role != name:
        sec.error("role", f"must match the link's key {name!r}, got {role!r}")
    return link


def _pose(sec: _Section) -> Pose:
    pose = Pose(
        xyz=sec.get("xyz", _vec(3), (0.0, 0.0, 0.0)),
        rpy=sec.get("rpy_deg", _vec(3, _float(-360, 360), _DEG), (0.0, 0.0, 0.0)),
    )
    sec.done()
    return pose


def _camera(top: _Section) -> CameraConfig:
    sec = top.section("camera")
    cam = CameraConfig(
        listen_host=sec.get("listen_host", _ip, "0.0.0.0"),
        listen_port=sec.get("listen_port", _int(1, 65535)),
        source_ip=sec.get("source_ip", _ip),
        body_id=sec.get("body_id", _int(0, 10000)),
        body_to_platform=_pose(sec.section("body_to_platform", required=False)),
        period_s=sec.get("period_ms", _float(1, 1000), 80.0) / 1000.0,
        latency_s=sec.get("latency_ms", _float(0, 1000), 60.0) / 1000.0,
        velocity_filter_tau_s=sec.get("velocity_filter_tau_ms", _float(0, 2000), 80.0) / 1000.0,
        stale_after_s=sec.get("stale_after_ms", _float(1, 10000), 300.0) / 1000.0,
        frozen_after_frames=sec.get("frozen_after_frames", _int(2, 1000), 6),
    )
    sec.done()
    return cam


def _payload(sec: _Section) -> Payload:
    parts: list[RigidPart] = []
    for i, item, line in sec.items("parts"):
        sub = _Section(item, f"{sec.key_path('parts')}[{i}]", line, sec.errors)
        parts.append(
            RigidPart(
                mass=sub.get("mass", _float(0, 1000, lo_open=True)),
                com_xyz=sub.get("com_xyz", _vec(3)),
                inertia_diag=sub.get("inertia_diag", _vec(3, _float(0)), (0.0, 0.0, 0.0)),
            )
        )
        sub.done()
    payload = Payload(name=sec.get("name", _str), parts=tuple(parts))
    sec.done()
    return payload


def _box_inertia(mass: float, size: Vec3) -> Vec3:
    a, b, c = size
    return (mass * (b * b + c * c) / 12, mass * (a * a + c * c) / 12, mass * (a * a + b * b) / 12)


def _model(top: _Section, base: Path) -> ModelConfig:
    sec = top.section("model")
    psec = sec.section("platform")
    mass = psec.get("mass", _float(1, 1e6))
    size = psec.get("size", _vec(3, _float(0.01, 100)))
    platform = PlatformConfig(
        mass=mass,
        size=size,
        com_offset=psec.get("com_offset", _vec(3), (0.0, 0.0, 0.0)),
        inertia_diag=psec.get("inertia_diag", _vec(3, _float(0, lo_open=True)), None)
        or (_box_inertia(mass, size) if mass and size else (1.0, 1.0, 1.0)),
    )
    psec.done()
    csec = sec.section("cables")
    anchors = tuple(_vec(3)(a) for _, a, _ in csec.items("anchors") if _vec_ok(a))
    attachments = tuple(_vec(3)(a) for _, a, _ in csec.items("attachments") if _vec_ok(a))
    if len(anchors) != len(attachments) or len(anchors) < 3:
        csec.error(
            "anchors",
            f"must pair with attachments, at least 3 of each (got {len(anchors)} "
            f"anchors, {len(attachments)} attachments; each a list of 3 numbers)",
        )
    cables = CableConfig(
        anchors=anchors,
        attachments=attachments,
        stiffness=csec.get("stiffness", _float(1, 1e10)),
        damping=csec.get("damping", _float(0, 1e8), 0.0),
    )
    csec.done()
    mounts = sec.section("mounts")
    master_mount = _pose(mounts.section("master"))
    slave_mount = _pose(mounts.section("slave"))
    mounts.done()
    payloads = sec.section("payloads")
    master_payload = _payload(payloads.section("master"))
    slave_payload = _payload(payloads.section("slave"))
    payloads.done()
    model = ModelConfig(
        arm_file=sec.get("arm_file", _path_in(base)),
        gravity=sec.get("gravity", _float(0, 20), 9.81),
        platform=platform,
        cables=cables,
        structural_damping=sec.get("structural_damping", _vec(6, _float(0)), (0.0,) * 6),
        master_mount=master_mount,
        slave_mount=slave_mount,
        master_payload=master_payload,
        slave_payload=slave_payload,
        armature=sec.get("armature", _vec(6, _float(0)), (0.0,) * 6),
    )
    sec.done()
    return model


def _arm_limits(arm_file: Path | None, errors: list[str], where: str) -> JointLimits | None:
    if arm_file is None:
        return None
    try:
        data = yaml.safe_load(arm_file.read_text())
        joints = [data["joints"][f"joint_{i}"] for i in range(1, 7)]
        return JointLimits(
            lower=tuple(float(j["lower"]) for j in joints),  # type: ignore[arg-type]
            upper=tuple(float(j["upper"]) for j in joints),  # type: ignore[arg-type]
            velocity=tuple(float(j["velocity"]) for j in joints),  # type: ignore[arg-type]
            acceleration=tuple(float(j["acceleration"]) for j in joints),  # type: ignore[arg-type]
            increment_cap=(math.inf,) * 6,
        )
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        errors.append(f"{where}: cannot read joint limits from {arm_file}: {exc}")
        return None


def _limits(top: _Section, arm_file: Path | None, cycle_s: dict[str, float]) -> LimitsConfig | None:
    sec = top.section("limits")
    margin = sec.get("position_margin_deg", _float(0, 90), 5.0) * _DEG
    vel_frac = sec.get("velocity_fraction", _float(0, 1, lo_open=True), 0.9)
    acc_frac = sec.get("acceleration_fraction", _float(0, 10, lo_open=True), 1.0)
    hard = _arm_limits(arm_file, sec.errors, "model.arm_file")
    out: dict[str, JointLimits] = {}
    for role in ("master", "slave"):
        sub = sec.section(role, required=False)
        lower = sub.get("lower_deg", _vec(6, _float(-360, 360), _DEG), None)
        upper = sub.get("upper_deg", _vec(6, _float(-360, 360), _DEG), None)
        velocity = sub.get("velocity_deg_s", _vec(6, _float(0, 5000, lo_open=True), _DEG), None)
        accel = sub.get("acceleration_deg_s2", _vec(6, _float(0, 1e5, lo_open=True), _DEG), None)
        cap = sub.get("increment_cap_deg", _vec(6, _float(0, 10, lo_open=True), _DEG), None)
        sub.done()
        if hard is None:
            continue
        lo = lower or tuple(x + margin for x in hard.lower)
        hi = upper or tuple(x - margin for x in hard.upper)
        for i in range(6):
            if lo[i] >= hi[i]:
                sub.error(
                    "lower_deg" if lower else "<margin>",
                    f"A{i + 1}: lower {math.degrees(lo[i]):.2f} deg must be below upper "
                    f"{math.degrees(hi[i]):.2f} deg",
                )
            if (lower and lo[i] < hard.lower[i]) or (upper and hi[i] > hard.upper[i]):
                sub.error(
                    "lower_deg" if lower else "upper_deg",
                    f"A{i + 1}: must stay inside the arm's limits "
                    f"[{math.degrees(hard.lower[i]):.2f}, {math.degrees(hard.upper[i]):.2f}] deg",
                )
        vel = velocity or tuple(v * vel_frac for v in hard.velocity)
        acc = accel or tuple(a * acc_frac for a in hard.acceleration)
        for i in range(6):
            if velocity and velocity[i] > hard.velocity[i]:
                sub.error(
                    "velocity_deg_s",
                    f"A{i + 1}: must not exceed the arm's "
                    f"{math.degrees(hard.velocity[i]):.1f} deg/s",
                )
        dt = cycle_s.get(role, 0.012)
        # The cap is the last clip: slightly above one cycle at full velocity, so the
        # planner's own velocity box binds first and the cap only catches bugs.
        inc = cap or tuple(v * dt * 1.05 for v in vel)
        out[role] = JointLimits(
            lower=lo, upper=hi, velocity=vel, acceleration=acc, increment_cap=inc
        )
    sec.done()
    if hard is None or len(out) != 2:
        return None
    return LimitsConfig(
        position_margin=margin,
        velocity_fraction=vel_frac,
        acceleration_fraction=acc_frac,
        master=out["master"],
        slave=out["slave"],
        hard_master=hard,
        hard_slave=hard,
    )


def _controller(top: _Section) -> ControllerConfig:
    sec = top.section("controller")
    ctl = ControllerConfig(
        mode=sec.get("mode", _choice("none", "ff", "fb", "ff+fb"), "ff+fb"),
        variant=sec.get("variant", _choice("decoupled", "3joint", "full"), "decoupled"),
        combine=sec.get("combine", _choice("sum", "qp"), "qp"),
        kd=sec.get("kd", _vec(3, _float(0)), (1000.0, 1000.0, 300.0)),
        anti_windup=sec.get("anti_windup", _bool, True),
        feedback_leak_per_s=sec.get("feedback_leak_per_s", _float(0, 100), 0.2),
        slack_weight=sec.get("slack_weight", _float(1, 1e12), 1e6),
        rotation_weight=sec.get("rotation_weight", _float(0, 1e6, lo_open=True), 0.01),
        homing_time_constant_s=sec.get("homing_time_constant_s", _float(0, 1e6), 0.0),
        homing_momentum_limit=sec.get(
            "homing_momentum_limit", _vec(3, _float(0, 100)), (0.3, 0.3, 0.1)
        ),
        homing_while_moving=sec.get("homing_while_moving", _bool, False),
        feedback_rest_gain=sec.get("feedback_rest_gain", _float(0, 1, lo_open=True), 1.0),
        feedback_frame_integration=sec.get("feedback_frame_integration", _bool, False),
        observer=sec.get("observer", _bool, False),
        observer_camera_noise=sec.get(
            "observer_camera_noise", _vec(3, _float(0, 1, lo_open=True)), (3e-4, 3e-4, 2e-4)
        ),
        observer_force_noise=sec.get(
            "observer_force_noise", _vec(3, _float(0, 1e6, lo_open=True)), (1.0, 1.0, 0.5)
        ),
        identification=_identification(sec),
    )
    sec.done()
    if ctl.identification.enabled and ctl.mode is not None and ctl.mode not in ("ff", "ff+fb"):
        # Identification corrects the feedforward's model: in a mode without one it has nothing
        # to do (a cell written out from a run in such a mode still says enabled, the default).
        off = dataclasses.replace(ctl.identification, enabled=False)
        ctl = dataclasses.replace(ctl, identification=off)
    return ctl


def _identification(controller: _Section) -> IdentificationConfig:
    sec = controller.section("identification", required=False)
    d = IdentificationConfig()
    out = IdentificationConfig(
        enabled=sec.get("enabled", _bool, d.enabled),
        payload_mass_range=sec.get("payload_mass_range", _float(0.0, 0.9), d.payload_mass_range),
        payload_com_range_m=sec.get("payload_com_range_m", _float(0.0, 1.0), d.payload_com_range_m),
        link_mass_range=sec.get("link_mass_range", _float(0.0, 0.5), d.link_mass_range),
        camera_noise=sec.get("camera_noise", _vec(3, _float(0, 1, lo_open=True)), d.camera_noise),
        force_noise=sec.get("force_noise", _vec(3, _float(0, 1e6, lo_open=True)), d.force_noise),
        drift_per_s=sec.get("drift_per_s", _float(0.0, 1.0), d.drift_per_s),
        rate_limit_per_s=sec.get(
            "rate_limit_per_s", _float(0.0, 1.0, lo_open=True), d.rate_limit_per_s
        ),
        gate=sec.get("gate", _float(1.0, 1e6), d.gate),
        min_excitation=sec.get("min_excitation", _float(0.0, 1e6), d.min_excitation),
        max_frame_gap_s=sec.get("max_frame_gap_s", _float(0.01, 10.0), d.max_frame_gap_s),
    )
    sec.done()
    if (
        out.enabled
        and out.payload_mass_range == out.payload_com_range_m == out.link_mass_range == 0
    ):
        sec.error("enabled", "no parameter to identify: every range is 0")
    return out


def _task(top: _Section, base: Path) -> TaskConfig:
    sec = top.section("task")
    task = TaskConfig(
        file=sec.get("file", _path_in(base)),
        source=sec.get("source", _choice("stream", "krc"), "stream"),
        rest_s=sec.get("rest_s", _float(0, 3600), 30.0),
    )
    sec.done()
    return task


def _preview(top: _Section) -> PreviewConfig:
    sec = top.section("preview", required=False)
    preview = PreviewConfig(
        enabled=sec.get("enabled", _bool, False),
        horizon_s=sec.get("horizon_s", _float(0.1, 10.0), 1.5),
        commit_s=sec.get("commit_s", _float(0.012, 10.0), 0.25),
        box_fraction=sec.get("box_fraction", _float(0.1, 1.0), 0.85),
        tolerance_deg=sec.get("tolerance_deg", _float(0.0, 45.0, lo_open=True), 3.0),
        replan=sec.get("replan", _bool, False),
    )
    sec.done()
    if preview.commit_s > preview.horizon_s:
        sec.error("commit_s", f"must not exceed horizon_s ({preview.horizon_s:g})")
    return preview


def _safety(top: _Section) -> SafetyConfig:
    sec = top.section("safety", required=False)
    s = SafetyConfig(
        ramp_down_cycles=sec.get("ramp_down_cycles", _int(1, 10000), 50),
        link_silent_cycles=sec.get("link_silent_cycles", _int(1, 10000), 25),
        max_solver_failures=sec.get("max_solver_failures", _int(1, 10000), 5),
        servo_delay_cycles=sec.get("servo_delay_cycles", _int(0, 50), 1),
        servo_lag_s=sec.get("servo_lag_ms", _float(0.0, 1000.0), 12.0) / 1000.0,
        following_margin=math.radians(
            sec.get("following_margin_deg", _float(0.0, 90.0, lo_open=True), 0.25)
        ),
        master_braking_fraction=sec.get(
            "master_braking_fraction", _float(0.0, 1.0, lo_open=True), 1.0
        ),
    )
    sec.done()
    return s


def _service(top: _Section, base: Path) -> ServiceConfig:
    sec = top.section("service", required=False)
    rt = sec.section("realtime", required=False)
    realtime = RealtimeConfig(
        gc_freeze=rt.get("gc_freeze", _bool, True),
        sched_fifo_priority=rt.get("sched_fifo_priority", _int(0, 99), 0),
        cpu_affinity=tuple(int(c) for c in rt.get("cpu_affinity", lambda v: _int_list(v), ())),
        lock_memory=rt.get("lock_memory", _bool, True),
        cpu_dma_latency=rt.get("cpu_dma_latency", _bool, True),
        event_loop=rt.get("event_loop", _choice("uvloop", "asyncio"), "uvloop"),
        poll_lead_ms=rt.get("poll_lead_ms", _float(0.0, 1.0), 0.3),
        poll_tail_ms=rt.get("poll_tail_ms", _float(0.0, 1.0), 0.5),
        poll_warm=rt.get("poll_warm", _bool, True),
    )
    rt.done()
    metrics = None
    if "metrics" in sec.data:
        ms = sec.section("metrics")
        metrics = MetricsConfig(
            host=ms.get("host", _ip, "127.0.0.1"), port=ms.get("port", _int(0, 65535), 9464)
        )
        ms.done()
    record = sec.get("record_path", _str, None)
    svc = ServiceConfig(
        log_format=sec.get("log_format", _choice("json", "console"), "json"),
        log_level=sec.get("log_level", _choice("debug", "info", "warning", "error"), "info"),
        summary_period_s=sec.get("summary_period_s", _float(0.1, 3600), 1.0),
        record_path=(Path(record) if Path(record).is_absolute() else base / record)
        if record
        else None,
        record_max_cycles=sec.get("record_max_cycles", _int(10, 10_000_000), 1000),
        record_part_s=sec.get("record_part_s", _float(0.1, 86400), 30.0),
        realtime=realtime,
        metrics=metrics,
    )
    sec.done()
    return svc
