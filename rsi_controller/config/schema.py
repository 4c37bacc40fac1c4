"""The cell's schema: frozen dataclasses in SI units, one per section of the cell file.

Keys that carry a non-SI unit say so in their name in the YAML (``cycle_ms``,
``position_margin_deg``); the dataclasses hold SI values only. The link, pose and joint-limit
types are the wire layer's own (``rsi_controller.types``) and re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from rsi_controller.errors import RsiControllerError
from rsi_controller.types import JointLimits, LinkConfig, Pose, Vec3, Vec6

ControlMode = Literal["none", "ff", "fb", "ff+fb"]
Variant = Literal["decoupled", "3joint", "full"]
Combine = Literal["sum", "qp"]
MasterSource = Literal["stream", "krc"]


class ConfigError(RsiControllerError):
    """One or more problems in a cell file; ``errors`` lists each with path and line."""

    def __init__(self, source: str, errors: list[str]) -> None:
        self.source = source
        self.errors = list(errors)
        super().__init__(
            f"{source}: {len(errors)} error(s)\n" + "\n".join(f"  {e}" for e in errors)
        )


@dataclass(frozen=True)
class CameraConfig:
    listen_host: str
    listen_port: int
    source_ip: str
    body_id: int  # as on the wire: DTrack2 output counts bodies from 0 (its GUI from 1)
    body_to_platform: Pose  # platform frame expressed in the tracked body's frame
    period_s: float
    latency_s: float
    velocity_filter_tau_s: float  # first-order low-pass on the differentiated pose
    stale_after_s: float  # no new frame for this long -> camera stale
    frozen_after_frames: int  # this many identical poses in a row -> camera frozen


@dataclass(frozen=True)
class RigidPart:
    """A rigid body part of a payload, in the arm's tool0 frame (z out of the flange)."""

    mass: float  # kg
    com_xyz: Vec3  # m
    inertia_diag: Vec3 = (0.0, 0.0, 0.0)  # kg m^2 about the part's com, flange axes


@dataclass(frozen=True)
class Payload:
    name: str
    parts: tuple[RigidPart, ...]

    @property
    def mass(self) -> float:
        return sum(p.mass for p in self.parts)


@dataclass(frozen=True)
class PlatformConfig:
    mass: float
    size: Vec3  # m, box x y z
    com_offset: Vec3  # m, from the box centre
    inertia_diag: Vec3  # kg m^2 about the com; from the box when not given


@dataclass(frozen=True)
class CableConfig:
    anchors: tuple[Vec3, ...]  # inertial frame, m (the platform's nominal centre is the origin)
    attachments: tuple[Vec3, ...]  # platform frame, m, paired with anchors
    stiffness: float  # N/m per cable (axial, tension only)
    damping: float  # N s/m per cable (axial)


@dataclass(frozen=True)
class ModelConfig:
    arm_file: Path
    gravity: float
    platform: PlatformConfig
    cables: CableConfig
    structural_damping: Vec6  # platform twist damping: N s/m (x y z), N m s/rad (rx ry rz)
    master_mount: Pose  # in the platform frame
    slave_mount: Pose
    master_payload: Payload
    slave_payload: Payload
    armature: Vec6  # kg m^2 reflected rotor inertia per joint (unpublished: default 0)


@dataclass(frozen=True)
class LimitsConfig:
    position_margin: float  # rad kept free inside the arm's software limits
    velocity_fraction: float
    acceleration_fraction: float
    master: JointLimits
    slave: JointLimits
    hard_master: JointLimits  # the arm's own limits, before margins
    hard_slave: JointLimits


@dataclass(frozen=True)
class IdentificationConfig:
    """Online identification of the arms' inertial parameters (control/identify.py); on by
    default, it acts only in the modes with feedforward."""

    enabled: bool = True
    payload_mass_range: float = 0.5  # payload mass (and inertia) within +-50 % of the cell's
    payload_com_range_m: float = 0.05  # payload centre of mass within 50 mm of the cell's
    link_mass_range: float = 0.1  # each arm link within +-10 % of the arm data
    camera_noise: Vec3 = (3e-4, 3e-4, 2e-4)  # m, m, rad per frame
    force_noise: Vec3 = (0.1, 0.1, 0.03)  # N, N, N m per sqrt(s): what the sway model leaves out
    drift_per_s: float = 0.005  # random walk of the parameters, in prior standard deviations
    rate_limit_per_s: float = 0.02  # applied estimate: at most this share of a range per second
    gate: float = 16.3  # chi-square (3 dof, 99.9 %) above which a frame is inconsistent
    min_excitation: float = 1e-4  # share of the prior variance a frame must remove, to be used
    max_frame_gap_s: float = 0.3  # a longer gap between frames restarts the filters


@dataclass(frozen=True)
class ControllerConfig:
    mode: ControlMode
    variant: Variant
    combine: Combine
    kd: Vec3  # Eq. 22 damping on platform (vx, vy, wz): N s/m, N s/m, N m s/rad
    anti_windup: bool
    feedback_leak_per_s: float  # bleeds the integrated feedback velocity toward zero
    slack_weight: float  # weight of unmet momentum in the QP objective
    rotation_weight: float  # relative weight of yaw momentum vs translation (translation first)
    # Slow return to the start pose (control/homing.py): time constant (0: off) and the largest
    # platform momentum it may cause (x, y N s; yaw N m s), below what the camera can see.
    homing_time_constant_s: float = 0.0
    homing_momentum_limit: Vec3 = (0.3, 0.3, 0.1)
    # Keep the null-space part of the homing (moves the slave, pushes nothing) during the task.
    homing_while_moving: bool = False
    # The feedback's gain while the master rests and the camera sees only its own noise
    # (control/rest.py); 1: the full gain always.
    feedback_rest_gain: float = 1.0
    # Integrate each camera sample over the tracker time it spans (control/feedback.py), not
    # over the cycles it happened to be held (off: the older law, what the demo was measured with).
    feedback_frame_integration: bool = False
    # Sway observer (control/observer.py): the feedback's velocity brought to the present from
    # the late camera and the commanded momentum. Noise levels: camera (m, m, rad) and the
    # momentum the model mispredicts (N, N, N m: force noise density per sqrt(s)). The camera
    # noise is also the floor the rest gain compares the measured motion with.
    observer: bool = False
    observer_camera_noise: Vec3 = (3e-4, 3e-4, 2e-4)
    observer_force_noise: Vec3 = (1.0, 1.0, 0.5)
    identification: IdentificationConfig = field(default_factory=IdentificationConfig)


@dataclass(frozen=True)
class TaskConfig:
    file: Path
    source: MasterSource
    rest_s: float  # master at rest at the start (the paper: 30 s)


@dataclass(frozen=True)
class PreviewConfig:
    """The slave's feedforward planned ahead over the streamed task (control/preview.py)."""

    enabled: bool = False
    horizon_s: float = 1.5  # each receding-horizon window looks this far ahead
    commit_s: float = 0.25  # and keeps this much of its plan
    box_fraction: float = 0.85  # of the slave's velocity/acceleration boxes; the rest: feedback
    tolerance_deg: float = 3.0  # slave farther than this from the planned pose: plan stale
    # Re-plan one horizon from the slave's measured state every commit_s (in a process of its
    # own, service/replan.py) instead of planning the whole task once from the start pose.
    replan: bool = False


@dataclass(frozen=True)
class SafetyConfig:
    ramp_down_cycles: int  # from any velocity to zero
    link_silent_cycles: int  # no packet for this many cycles -> the link is down
    max_solver_failures: int  # consecutive failed solves before fault
    # The KRC's servo as the service models it (predicts AIPos from what was commanded).
    servo_delay_cycles: int  # whole interpolation cycles between a setpoint and the drives
    servo_lag_s: float  # first-order lag of the position loop
    following_margin: float  # rad: AIPos may differ from the servo model's prediction by this
    # On a master link loss the master's KRC brakes from its last motion at this fraction of the
    # arm's rated acceleration (the slave compensates that assumed profile).
    master_braking_fraction: float


@dataclass(frozen=True)
class RealtimeConfig:
    gc_freeze: bool
    sched_fifo_priority: int  # 0: do not ask for SCHED_FIFO
    cpu_affinity: tuple[int, ...]  # empty: leave placement to the OS
    lock_memory: bool = True  # mlockall when permitted (service/realtime.py)
    cpu_dma_latency: bool = True  # hold /dev/cpu_dma_latency at 0 when permitted
    event_loop: Literal["uvloop", "asyncio"] = "uvloop"
    # The socket poll window around the instant the next KRC packet is due
    # (service/poll_window.py): open this long before (0: off), close this long after; it runs
    # only when the realtime set-up granted SCHED_FIFO (service/realtime.py).
    poll_lead_ms: float = 0.3  # docs/design.md section 6
    poll_tail_ms: float = 0.5
    poll_warm: bool = True  # parse and encode the last packet once as the window opens


@dataclass(frozen=True)
class MetricsConfig:
    """The Prometheus endpoint (opt-in: no ``service.metrics`` section, no endpoint)."""

    host: str
    port: int  # 0: any free port (tests)


@dataclass(frozen=True)
class ServiceConfig:
    log_format: Literal["json", "console"]
    log_level: str
    summary_period_s: float
    record_path: Path | None
    record_max_cycles: int  # ring bound in memory before a flush to the file
    realtime: RealtimeConfig
    metrics: MetricsConfig | None = None
    # A recording's part is closed this long after its first row group (service/recorder.py).
    record_part_s: float = 30.0


@dataclass(frozen=True)
class CellConfig:
    source: Path
    master: LinkConfig
    slave: LinkConfig
    camera: CameraConfig
    model: ModelConfig
    limits: LimitsConfig
    controller: ControllerConfig
    task: TaskConfig
    safety: SafetyConfig
    service: ServiceConfig
    preview: PreviewConfig = field(default_factory=PreviewConfig)

    @property
    def links(self) -> tuple[LinkConfig, LinkConfig]:
        return (self.master, self.slave)
