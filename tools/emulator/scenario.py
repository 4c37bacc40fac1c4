"""Scenarios: what the emulated cell does and what goes wrong, as a YAML data file.

Format (every key optional; units in the key names; see ``scenarios/*.yaml``)::

    name: faults
    description: free text
    duration_s: 90.0                 # default run length (the CLI's --duration overrides)
    master_source: stream            # stream: the controller streams the master task;
                                     # krc: the master KRC runs the task itself (RSI observes);
                                     # omitted: the cell's task.source
    task_file: path.yaml             # the master KRC's program (default: the cell's task.file)
    krc:
      ipoc_start: null               # null: drawn from the seed (a large arbitrary value)
      ipoc_step_ms: null             # null: the cycle
      timeout_counting: total        # total (the worse, default) | consecutive late/invalid cycles vs Timeout
      reply_deadline_ms: null        # null: one cycle after the packet
      lockstep_timeout_ms: 1000      # lockstep: wall-clock wait for replies per cycle
      timeout_cycles: null           # override the deployed Timeout (tests)
      first_packet_ipoc_only: false  # RSI 2.x: the first packet holds only <IPOC>
    plant:
      substep_ms: 4.0                # fixed RK4 step; must divide the cycle (1.0 for reference runs)
      run_on_after_rsi: false        # keep the platform (and the truth record) going once both
                                     # KRCs ended RSI, to the duration: how a stop settles
      mass_matrix: substep           # stage | substep | cycle (see plant.py for the error of each)
    servo:
      delay_cycles: 1                # whole interpolation cycles before the drives see a setpoint
      lag_ms: 12.0                   # first-order lag of the position loop
      drive_limit_scale: 1.0         # drive velocity/acceleration limits = arm data x scale
    initial:                         # the platform at t = 0 (initial swing)
      platform_xyz_mm: [0, 0, 0]
      platform_rpy_deg: [0, 0, 0]
      platform_velocity_mm_s: [0, 0, 0]
      platform_rate_deg_s: [0, 0, 0]
    model_error:                     # the plant's truth vs the cell file (the controller's model)
      master_payload_mass_scale: 1.0
      slave_payload_mass_scale: 1.0
      platform_mass_scale: 1.0
      platform_com_offset_mm: [0, 0, 0]
      cable_stiffness_scale: 1.0
    camera:
      period_ms: null                # null: the cell's camera period
      latency_ms: null
      noise_mm: 0.3                  # standard deviation per position axis
      noise_mrad: 0.2                # standard deviation per rotation axis (small-angle)
    faults:                          # each active in [start_s, end_s) unless it has at_s
      - {kind: loss, link: master, direction: both, start_s: 40, end_s: 41, probability: 0.2}
      - {kind: delay, link: slave, direction: to_krc, start_s: 50, end_s: 50.5, delay_ms: 30}
      - {kind: duplicate, link: both, direction: from_krc, start_s: 55, end_s: 56, probability: 0.5}
      - {kind: reorder, link: master, direction: from_krc, start_s: 57, end_s: 58, probability: 0.5}
      - {kind: camera_dropout, start_s: 60, end_s: 61}
      - {kind: camera_frozen, start_s: 62, end_s: 63}
      - {kind: krc_restart, link: slave, at_s: 65, ipoc_jump: 100000}
      - {kind: silent, link: master, start_s: 70, end_s: 70.5}
      - {kind: camera_restart, start_s: 75, end_s: 76}    # tracker down, then fr and ts restart
      - {kind: poison, link: slave, at_s: 78, ipoc: 9223372036854775813}  # one stray datagram
      - {kind: poison, link: master, at_s: 79, delay: 3000000000}
      - {kind: junk_flood, link: all, start_s: 80, end_s: 82, rate_hz: 1000, size_bytes: 512}

``link``: master | slave | both (camera faults need none; ``loss``/``delay`` also take
``link: camera``; ``junk_flood`` also ``camera`` and ``all``). ``direction``: from_krc
(KRC -> sensor PC) | to_krc | both.

``camera_restart``: the tracker is down in [start_s, end_s), then its frame counter starts again
from 1 and its clock from the value it had at the start of the run (counter and timestamp go
back). ``poison``: one extra datagram right after the KRC's packet, from the KRC's own socket,
a copy of that packet with ``ipoc`` and/or ``delay`` replaced (raw integers, any size); with
``at_s`` once, else every cycle of the window with ``probability``. ``junk_flood``: datagrams
of up to ``size_bytes`` (random bytes, broken RSI XML, huge DTrack lines) at ``rate_hz`` to the
controller's ports, from the KRC's socket (so they pass a source-address filter) and from the
camera's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import yaml

#: The bundled scenarios, package data of this package (a directory on disk once pip installed it).
SCENARIO_DIR = Path(str(files(__package__ or "rsi_emulator") / "scenarios"))
FAULT_KINDS = (
    "loss",
    "delay",
    "duplicate",
    "reorder",
    "camera_dropout",
    "camera_frozen",
    "krc_restart",
    "silent",
    "camera_restart",
    "poison",
    "junk_flood",
)


class ScenarioError(Exception):
    """A scenario file is malformed; ``errors`` lists every problem with its key path."""

    def __init__(self, source: str, errors: list[str]) -> None:
        self.source = source
        self.errors = errors
        super().__init__(f"{source}: " + "; ".join(errors))


@dataclass(frozen=True)
class Fault:
    kind: str
    link: str = "both"
    direction: str = "both"
    start_s: float = 0.0
    end_s: float = math.inf
    probability: float = 1.0
    delay_s: float = 0.0
    ipoc_jump: int = 0
    poison_ipoc: int | None = None  # poison: the IPOC written instead of the packet's
    poison_delay: int | None = None  # poison: the Delay written instead
    rate_hz: float = 0.0  # junk_flood
    size_bytes: int = 0  # junk_flood: the largest datagram

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def applies(self, link: str, direction: str) -> bool:
        link_ok = (
            self.link == link
            or (self.link == "both" and link in ("master", "slave"))
            or self.link == "all"
        )
        return link_ok and self.direction in (direction, "both")


@dataclass(frozen=True)
class Scenario:
    name: str = "default"
    description: str = ""
    source: str = "<built-in>"
    duration_s: float = 90.0
    master_source: str | None = None
    task_file: Path | None = None
    ipoc_start: int | None = None
    ipoc_step_ms: int | None = None
    timeout_counting: str = "total"
    reply_deadline_s: float | None = None
    lockstep_timeout_s: float = 1.0
    timeout_cycles: int | None = None
    first_packet_ipoc_only: bool = False
    plant_substep_s: float = 0.004
    plant_mass_matrix: str = "substep"
    plant_run_on_after_rsi: bool = False
    servo_delay_cycles: int = 1
    servo_lag_s: float = 0.012
    drive_limit_scale: float = 1.0
    initial_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m
    initial_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad
    initial_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s
    initial_rate: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s
    master_payload_mass_scale: float = 1.0
    slave_payload_mass_scale: float = 1.0
    platform_mass_scale: float = 1.0
    platform_com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m
    cable_stiffness_scale: float = 1.0
    camera_period_s: float | None = None
    camera_latency_s: float | None = None
    camera_noise_m: float = 0.0003
    camera_noise_rad: float = 0.0002
    faults: tuple[Fault, ...] = field(default_factory=tuple)


class _Reader:
    def __init__(self, data: Any, path: str, errors: list[str]) -> None:
        self.path, self.errors = path, errors
        if data is None:
            data = {}
        if not isinstance(data, dict):
            errors.append(f"{path or '<top>'}: must be a mapping")
            data = {}
        self.data: dict[str, Any] = data
        self.seen: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def sub(self, key: str) -> _Reader:
        self.seen.add(key)
        return _Reader(self.data.get(key), self.where(key), self.errors)

    def num(
        self,
        key: str,
        default: float | None,
        lo: float = -math.inf,
        hi: float = math.inf,
        scale: float = 1.0,
    ) -> float | None:
        self.seen.add(key)
        v = self.data.get(key, default)
        if v is None:
            return None
        if (
            isinstance(v, bool)
            or not isinstance(v, int | float)
            or not math.isfinite(v)
            or not lo <= v <= hi
        ):
            self.errors.append(
                f"{self.where(key)}: must be a number in [{lo:g}, {hi:g}], got {v!r}"
            )
            return default if default is None else default * scale
        return float(v) * scale

    def integer(self, key: str, default: int | None, lo: int, hi: int) -> int | None:
        self.seen.add(key)
        v = self.data.get(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            self.errors.append(f"{self.where(key)}: must be an integer in {lo}..{hi}, got {v!r}")
            return default
        return v

    def vec3(self, key: str, scale: float) -> tuple[float, float, float]:
        self.seen.add(key)
        v = self.data.get(key, [0.0, 0.0, 0.0])
        if (
            not isinstance(v, list)
            or len(v) != 3
            or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in v
            )
        ):
            self.errors.append(f"{self.where(key)}: must be a list of 3 numbers, got {v!r}")
            return (0.0, 0.0, 0.0)
        return (float(v[0]) * scale, float(v[1]) * scale, float(v[2]) * scale)

    def choice(self, key: str, default: str | None, options: tuple[str, ...]) -> str | None:
        self.seen.add(key)
        v = self.data.get(key, default)
        if v is None:
            return None
        if v not in options:
            self.errors.append(f"{self.where(key)}: must be one of {', '.join(options)}, got {v!r}")
            return default
        return str(v)

    def text(self, key: str, default: str) -> str:
        self.seen.add(key)
        v = self.data.get(key, default)
        if not isinstance(v, str):
            self.errors.append(f"{self.where(key)}: must be a string, got {v!r}")
            return default
        return v

    def flag(self, key: str, default: bool) -> bool:
        self.seen.add(key)
        v = self.data.get(key, default)
        if not isinstance(v, bool):
            self.errors.append(f"{self.where(key)}: must be true or false, got {v!r}")
            return default
        return v

    def done(self) -> None:
        for key in self.data:
            if key not in self.seen:
                self.errors.append(f"{self.where(str(key))}: unknown key (typo?)")


def _fault(item: Any, path: str, errors: list[str]) -> Fault | None:
    r = _Reader(item, path, errors)
    kind = r.choice("kind", None, FAULT_KINDS)
    if kind is None:
        errors.append(f"{path}.kind: is required (one of {', '.join(FAULT_KINDS)})")
        return None
    camera_only = kind in ("camera_dropout", "camera_frozen", "camera_restart")
    links: tuple[str, ...] = ("master", "slave", "both")
    if kind in ("loss", "delay"):
        links = (*links, "camera")
    elif kind == "junk_flood":
        links = (*links, "camera", "all")
    link = "camera" if camera_only else r.choice("link", "both", links) or "both"
    if camera_only:
        r.seen.add("link")
    direction = r.choice("direction", "both", ("from_krc", "to_krc", "both")) or "both"
    if kind == "krc_restart":
        at = r.num("at_s", None, 0.0)
        if at is None:
            errors.append(f"{path}.at_s: is required for krc_restart")
            at = 0.0
        start, end = at, at
        jump = r.integer("ipoc_jump", 100000, -(2**40), 2**40) or 0
    elif kind == "poison" and "at_s" in r.data:
        start = r.num("at_s", 0.0, 0.0) or 0.0
        end = start
        jump = 0
    else:
        start = r.num("start_s", 0.0, 0.0) or 0.0
        end = r.num("end_s", math.inf, 0.0)
        end = math.inf if end is None else end
        if end <= start:
            errors.append(f"{path}: end_s must be after start_s")
        jump = 0
    probability = r.num("probability", 1.0, 0.0, 1.0) or 0.0
    delay = r.num("delay_ms", 0.0 if kind != "delay" else None, 0.0, 10000.0, scale=1e-3)
    if kind == "delay" and delay is None:
        errors.append(f"{path}.delay_ms: is required for delay")
    poison_ipoc = poison_delay = None
    if kind == "poison":
        poison_ipoc = r.integer("ipoc", None, 0, 10**40)
        poison_delay = r.integer("delay", None, -(10**40), 10**40)
        if poison_ipoc is None and poison_delay is None:
            errors.append(f"{path}: poison needs ipoc and/or delay")
    rate = r.num("rate_hz", 1000.0, 0.0, 100000.0) if kind == "junk_flood" else 0.0
    size = r.integer("size_bytes", 512, 1, 65507) if kind == "junk_flood" else 0
    r.done()
    return Fault(
        kind=kind,
        link=link,
        direction=direction,
        start_s=start,
        end_s=end,
        probability=probability,
        delay_s=delay or 0.0,
        ipoc_jump=jump,
        poison_ipoc=poison_ipoc,
        poison_delay=poison_delay,
        rate_hz=rate or 0.0,
        size_bytes=size or 0,
    )


def parse_scenario(data: Any, source: str = "<scenario>", base: Path | None = None) -> Scenario:
    errors: list[str] = []
    top = _Reader(data, "", errors)
    krc = top.sub("krc")
    servo = top.sub("servo")
    plant = top.sub("plant")
    init = top.sub("initial")
    err = top.sub("model_error")
    cam = top.sub("camera")
    task_file = top.data.get("task_file")
    top.seen.add("task_file")
    task_path: Path | None = None
    if task_file is not None:
        if not isinstance(task_file, str):
            errors.append("task_file: must be a path")
        else:
            task_path = Path(task_file)
            if not task_path.is_absolute():
                task_path = (base or Path.cwd()) / task_path
            if not task_path.is_file():
                errors.append(f"task_file: no such file {task_path}")
    faults: list[Fault] = []
    top.seen.add("faults")
    raw_faults = top.data.get("faults") or []
    if not isinstance(raw_faults, list):
        errors.append("faults: must be a list")
        raw_faults = []
    for i, item in enumerate(raw_faults):
        f = _fault(item, f"faults[{i}]", errors)
        if f is not None:
            faults.append(f)
    deg = math.pi / 180.0
    sc = Scenario(
        name=top.text("name", "default"),
        description=top.text("description", ""),
        source=source,
        duration_s=top.num("duration_s", 90.0, 0.0, 1e6) or 90.0,
        master_source=top.choice("master_source", None, ("stream", "krc")),
        task_file=task_path,
        ipoc_start=krc.integer("ipoc_start", None, 0, 2**62),
        ipoc_step_ms=krc.integer("ipoc_step_ms", None, 1, 1000),
        timeout_counting=krc.choice("timeout_counting", "total", ("consecutive", "total"))
        or "total",
        reply_deadline_s=krc.num("reply_deadline_ms", None, 0.1, 1000.0, scale=1e-3),
        lockstep_timeout_s=krc.num("lockstep_timeout_ms", 1000.0, 1.0, 600000.0, scale=1e-3) or 1.0,
        timeout_cycles=krc.integer("timeout_cycles", None, 1, 100000),
        first_packet_ipoc_only=krc.flag("first_packet_ipoc_only", False),
        plant_substep_s=plant.num("substep_ms", 4.0, 0.1, 12.0, scale=1e-3) or 0.004,
        plant_mass_matrix=plant.choice("mass_matrix", "substep", ("stage", "substep", "cycle"))
        or "substep",
        plant_run_on_after_rsi=plant.flag("run_on_after_rsi", False),
        servo_delay_cycles=servo.integer("delay_cycles", 1, 0, 50) or 0,
        servo_lag_s=servo.num("lag_ms", 12.0, 0.0, 1000.0, scale=1e-3) or 0.0,
        drive_limit_scale=servo.num("drive_limit_scale", 1.0, 0.01, 100.0) or 1.0,
        initial_xyz=init.vec3("platform_xyz_mm", 1e-3),
        initial_rpy=init.vec3("platform_rpy_deg", deg),
        initial_velocity=init.vec3("platform_velocity_mm_s", 1e-3),
        initial_rate=init.vec3("platform_rate_deg_s", deg),
        master_payload_mass_scale=err.num("master_payload_mass_scale", 1.0, 0.0, 100.0) or 0.0,
        slave_payload_mass_scale=err.num("slave_payload_mass_scale", 1.0, 0.0, 100.0) or 0.0,
        platform_mass_scale=err.num("platform_mass_scale", 1.0, 0.01, 100.0) or 1.0,
        platform_com_offset=err.vec3("platform_com_offset_mm", 1e-3),
        cable_stiffness_scale=err.num("cable_stiffness_scale", 1.0, 1e-4, 1e4) or 1.0,
        camera_period_s=cam.num("period_ms", None, 1.0, 10000.0, scale=1e-3),
        camera_latency_s=cam.num("latency_ms", None, 0.0, 10000.0, scale=1e-3),
        camera_noise_m=cam.num("noise_mm", 0.3, 0.0, 1000.0, scale=1e-3) or 0.0,
        camera_noise_rad=cam.num("noise_mrad", 0.2, 0.0, 1000.0, scale=1e-3) or 0.0,
        faults=tuple(faults),
    )
    for r in (krc, servo, plant, init, err, cam, top):
        r.done()
    if errors:
        raise ScenarioError(source, errors)
    return sc


def load_scenario(path: str | Path | None) -> Scenario:
    """A scenario file, a bundled scenario's name (``faults``), or None for the default."""
    if path is None:
        return Scenario()
    p = Path(path)
    if not p.is_file() and (SCENARIO_DIR / f"{p}.yaml").is_file():
        p = SCENARIO_DIR / f"{p}.yaml"
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(str(p), ["no such file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(p), [f"cannot read: {exc}"]) from None
    except yaml.YAMLError as exc:
        raise ScenarioError(str(p), [f"not valid YAML: {exc}"]) from None
    return parse_scenario(data, source=str(p), base=p.resolve().parent)
