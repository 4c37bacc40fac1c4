"""The cell configuration: one YAML file -> frozen dataclasses in SI units.

``schema`` holds the dataclasses, ``reader`` the line-keeping YAML loader and value parsers,
``sections`` one reader per section, ``loader`` the entry points. The link, pose and
joint-limit types belong to the wire layer (``rsi_controller.types``) and are re-exported.
Every validation error names the YAML path and line, and all errors are collected before
raising, so a user fixes a broken cell file in one pass.
"""

from rsi_controller.config.loader import default_cell_path, load_cell, parse_cell
from rsi_controller.config.schema import (
    CableConfig,
    CameraConfig,
    CellConfig,
    Combine,
    ConfigError,
    ControllerConfig,
    ControlMode,
    IdentificationConfig,
    LimitsConfig,
    MasterSource,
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
    Variant,
)
from rsi_controller.types import (
    AXIS_NAMES,
    BUILTIN_SEND_TAGS,
    RSI_TYPES,
    CorrectionMode,
    JointLimits,
    LinkConfig,
    Pose,
    Role,
    RsiField,
    Vec3,
    Vec6,
)

__all__ = [
    "AXIS_NAMES",
    "BUILTIN_SEND_TAGS",
    "RSI_TYPES",
    "CableConfig",
    "CameraConfig",
    "CellConfig",
    "Combine",
    "ConfigError",
    "ControlMode",
    "ControllerConfig",
    "CorrectionMode",
    "IdentificationConfig",
    "JointLimits",
    "LimitsConfig",
    "LinkConfig",
    "MasterSource",
    "MetricsConfig",
    "ModelConfig",
    "Payload",
    "PlatformConfig",
    "Pose",
    "PreviewConfig",
    "RealtimeConfig",
    "RigidPart",
    "Role",
    "RsiField",
    "SafetyConfig",
    "ServiceConfig",
    "TaskConfig",
    "Variant",
    "Vec3",
    "Vec6",
    "default_cell_path",
    "load_cell",
    "parse_cell",
]
