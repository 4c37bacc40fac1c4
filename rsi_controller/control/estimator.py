"""Platform velocity from camera poses (DTrack sends poses only).

The velocity is the finite difference of successive poses over the tracker's own timestamps,
then a first-order low-pass with time constant ``tau``. Its lag behind the true velocity, for
motions much slower than the camera rate, is about

    latency + period / 2 + tau       (60 + 40 + 80 = 180 ms with the default cell)

which is 18 degrees of phase at the 3.5 s sway period: small enough for the passivity feedback
of Eq. 28 (the paper relies on the same ratio of delay to oscillation period). Between frames
(80 ms) the 12 ms control loop holds the latest estimate; ``age_s`` tells how old it is.

Pure: every time arrives as an argument (``now_s`` is the caller's monotonic clock at arrival).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PlatformEstimate:
    """The platform's state as the controller sees it, from the camera."""

    valid: bool
    velocity: FloatArray  # vx, vy (m/s), wz (rad/s), inertial axes
    position: FloatArray  # m
    rotation: FloatArray  # 3x3, platform -> world
    age_s: float  # since the newest frame arrived
    frame_count: int = 0  # frames accepted so far: a new value means a new velocity sample
    frame_dt_s: float = 0.0  # tracker time the velocity sample spans (0: no difference yet)

    @property
    def yaw(self) -> float:
        return math.atan2(float(self.rotation[1, 0]), float(self.rotation[0, 0]))


class PlatformEstimator:
    """Turns camera frames into a filtered planar velocity, and watches for stale or frozen input."""

    def __init__(
        self,
        tau_s: float,
        stale_after_s: float,
        frozen_after_frames: int,
        max_frame_gap_s: float = 0.5,
    ) -> None:
        self.tau_s = tau_s
        self.stale_after_s = stale_after_s
        self.frozen_after_frames = frozen_after_frames
        self.max_frame_gap_s = max_frame_gap_s
        self._velocity = np.zeros(3)
        self._position = np.zeros(3)
        self._rotation = np.eye(3)
        self._last_ts: float | None = None
        self._last_frame: int | None = None
        self._last_arrival: float | None = None
        self._identical = 0
        self._primed = False  # one difference taken since the last reset
        self._frame_dt = 0.0
        self.frames = 0
        self.rejected = 0
        self.revision = 0  # counts every change of the estimator's state (update, reset)

    def reset(self) -> None:
        self.revision += 1
        self._last_ts = None
        self._primed = False
        self._identical = 0
        self._velocity[:] = 0.0
        self._frame_dt = 0.0

    def update(
        self,
        frame: int,
        timestamp_s: float,
        position: FloatArray,
        rotation: FloatArray,
        now_s: float,
    ) -> bool:
        """Feed one frame; returns False (and keeps the old estimate) for a stale or reordered one."""
        self.revision += 1
        if self._last_frame is not None and frame <= self._last_frame and self._last_ts is not None:
            # DTrack counts frames up; an older or repeated frame is a reordered datagram.
            self.rejected += 1
            return False
        self.frames += 1
        same = (
            self._last_ts is not None
            and np.array_equal(position, self._position)
            and np.array_equal(rotation, self._rotation)
        )
        self._identical = self._identical + 1 if same else 0
        if self._last_ts is not None:
            dt = timestamp_s - self._last_ts
            if dt < -43200.0:  # the tracker's clock passed midnight
                dt += 86400.0
            if 0.0 < dt <= self.max_frame_gap_s:
                raw = np.array(
                    [
                        (position[0] - self._position[0]) / dt,
                        (position[1] - self._position[1]) / dt,
                        _yaw_step(self._rotation, rotation) / dt,
                    ]
                )
                self._frame_dt = dt
                if self._primed:
                    alpha = dt / (self.tau_s + dt) if self.tau_s > 0 else 1.0
                    self._velocity += alpha * (raw - self._velocity)
                else:
                    self._velocity[:] = raw
                    self._primed = True
            else:
                # A gap (dropout) or a clock jump: restart the difference, do not trust old data.
                self._primed = False
                self._velocity[:] = 0.0
                self._frame_dt = 0.0
        self._position = np.array(position, dtype=float)
        self._rotation = np.array(rotation, dtype=float).reshape(3, 3)
        self._last_ts = timestamp_s
        self._last_frame = frame
        self._last_arrival = now_s
        return True

    def stale(self, now_s: float) -> bool:
        return self._last_arrival is None or now_s - self._last_arrival > self.stale_after_s

    def frozen(self) -> bool:
        return self._identical + 1 >= self.frozen_after_frames

    def healthy(self, now_s: float) -> bool:
        return self._primed and not self.stale(now_s) and not self.frozen()

    def estimate(self, now_s: float) -> PlatformEstimate:
        age = math.inf if self._last_arrival is None else now_s - self._last_arrival
        return PlatformEstimate(
            valid=self.healthy(now_s),
            velocity=self._velocity.copy(),
            position=self._position.copy(),
            rotation=self._rotation.copy(),
            age_s=age,
            frame_count=self.frames,
            frame_dt_s=self._frame_dt,
        )


def _yaw_step(r_old: FloatArray, r_new: FloatArray) -> float:
    """Rotation about the world z axis from r_old to r_new, wrapped to (-pi, pi]."""
    d = np.asarray(r_new) @ np.asarray(r_old).T
    return math.atan2(float(d[1, 0] - d[0, 1]), float(d[0, 0] + d[1, 1]))
