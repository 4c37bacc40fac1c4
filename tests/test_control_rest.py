"""The master at rest: the feedback's gain at the camera's noise floor, and homing that keeps
its null-space part while the master moves."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_control_homing import CELL, DT, _cell, _rotz, idle_posture

from rsi_controller.control.estimator import PlatformEstimate, PlatformEstimator
from rsi_controller.control.feedback import PassivityFeedback
from rsi_controller.control.feedforward import selection_matrix
from rsi_controller.control.homing import PostureHoming
from rsi_controller.control.rest import REST_DWELL_S, MasterRest, NoiseFloorGain
from rsi_controller.dynamics import CellModel

NOISE = (3e-4, 3e-4, 2e-4)
PERIOD = 0.08


@pytest.fixture(scope="module")
def model() -> CellModel:
    return CellModel(CELL.model, gravity=True)


def _gains(
    seconds: float, sway: tuple[float, float, float], resting: bool = True, seed: int = 0
) -> np.ndarray:
    """The gain per cycle for a platform swaying with amplitudes ``sway`` (m, m, rad; 3.5 s in
    x/y, 2 s in yaw) seen through the bundled camera's noise."""
    rng = np.random.default_rng(seed)
    gain = NoiseFloorGain(0.2, NOISE)
    est = PlatformEstimator(0.08, 0.3, 6)
    n = int(seconds / DT)
    out = np.zeros((n, 3))
    next_frame, frame = 0.0, 0
    for k in range(n):
        t = k * DT
        while t >= next_frame:
            frame += 1
            x = sway[0] * math.sin(2 * math.pi * t / 3.5) + rng.normal(0.0, NOISE[0])
            y = sway[1] * math.cos(2 * math.pi * t / 3.5) + rng.normal(0.0, NOISE[1])
            yaw = sway[2] * math.sin(2 * math.pi * t / 2.0) + rng.normal(0.0, NOISE[2])
            est.update(frame, frame * PERIOD, np.array([x, y, 0.0]), _rotz(yaw), t)
            next_frame += PERIOD
        out[k] = gain.step(est.estimate(t), resting, DT)
    return out


def test_noise_alone_brings_the_gain_down_to_its_rest_value():
    g = _gains(120.0, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(g[-int(60 / DT) :], 0.2, atol=1e-4)


def test_a_swing_above_the_noise_floor_gets_the_full_gain():
    # 2 mm and 1 mrad: a few noise sigmas, a swing worth damping at full strength.
    g = _gains(60.0, (2e-3, 2e-3, 1e-3))
    assert np.all(g[-int(40 / DT) :] > 0.99)


def test_a_swing_only_in_yaw_raises_only_the_yaw_gain():
    g = _gains(60.0, (0.0, 0.0, 1e-3))
    tail = g[-int(30 / DT) :]
    assert np.all(tail[:, 2] > 0.99)
    assert np.all(tail[:, :2] < 0.5)


def test_the_gain_is_full_while_the_master_moves():
    g = _gains(30.0, (0.0, 0.0, 0.0), resting=False)
    assert np.all(g == 1.0)


def test_the_gain_is_held_without_a_valid_estimate():
    gain = NoiseFloorGain(0.2, NOISE)
    for _ in range(int(60 / DT)):
        g = gain.step(None, True, DT)
    # No evidence of motion: the noise-level default, the gain at rest.
    assert g.tolist() == pytest.approx([0.2, 0.2, 0.2], abs=1e-4)
    invalid = PlatformEstimate(False, np.zeros(3), np.array([5.0, 5.0, 0.0]), np.eye(3), 1.0, 7)
    gain.step(invalid, True, DT)
    assert gain.evidence.tolist() == [1.0, 1.0, 1.0]


def test_the_rest_gain_scales_the_increments_and_never_steps_the_integral():
    fb = PassivityFeedback(np.array([1000.0, 1000.0, 300.0]))
    v = np.array([0.002, -0.001, 0.0005])
    fb.step(v, DT)
    before = fb.momentum.copy()
    fb.step(v, DT, increment_gain=np.array([0.2, 0.5, 1.0]))
    np.testing.assert_allclose(fb.momentum - before, [0.2 * 2.0 * DT, -0.5 * DT, 0.15 * DT])


def test_master_rest_needs_the_dwell():
    rest = MasterRest()
    assert not any(rest.step(0.0, DT) for _ in range(int(0.9 * REST_DWELL_S / DT)))
    assert any(rest.step(0.0, DT) for _ in range(int(0.2 * REST_DWELL_S / DT)))
    assert not rest.step(0.01, DT)


def test_bad_rest_gain_settings_are_refused():
    with pytest.raises(ValueError):
        NoiseFloorGain(0.0, NOISE)
    with pytest.raises(ValueError):
        NoiseFloorGain(1.5, NOISE)
    with pytest.raises(ValueError):
        NoiseFloorGain(0.2, (3e-4, 0.0, 2e-4))


def test_at_rest_the_rest_gain_keeps_camera_noise_out_of_the_slave_posture(model):
    """The master at rest, camera noise only: the full feedback walks A1-A3 with the noise
    (x/y damping of a platform that does not move); the rest gain takes most of it away."""
    full, _ = idle_posture(model, _cell(homing_time_constant_s=10.0), 120.0)
    rest, _ = idle_posture(model, _cell(homing_time_constant_s=10.0, feedback_rest_gain=0.2), 120.0)
    tail = slice(int(30 / DT), None)
    rms_full = np.sqrt((full[tail, :3] ** 2).mean(axis=0))
    rms_rest = np.sqrt((rest[tail, :3] ** 2).mean(axis=0))
    assert np.all(rms_full > 0.05)  # there is a noise walk to take away
    # (This platform has no damping but the feedback's, so less feedback lets its own sway
    # grow until the evidence raises the gain: the lockstep emulator shows a larger cut.)
    assert np.all(rms_rest < 0.65 * rms_full)


def test_homing_while_moving_keeps_only_its_null_space_part():
    """While the master moves, the homing keeps returning the slave, with motion that pushes
    no momentum (once the part it had at rest has faded out)."""
    s = selection_matrix("decoupled")
    q_home = np.asarray(CELL.slave.start_pose)
    coupling = np.random.default_rng(4).normal(size=(3, 6))
    q = q_home + s @ np.array([0.02, -0.01, 0.03, 0.05])
    plain = PostureHoming(s, 10.0, (0.3, 0.3, 0.1), smoothing_s=0.5)
    moving = PostureHoming(s, 10.0, (0.3, 0.3, 0.1), smoothing_s=0.5, while_moving=True)
    for h in (plain, moving):
        h.reset(q_home)
        for _ in range(int(3 * REST_DWELL_S / DT)):  # at rest: the full homing
            h.step(q, coupling, DT)
    assert np.linalg.norm(moving.last_momentum) > 1e-3  # it did push, at rest
    for _ in range(int(10.0 / DT)):  # the master moves for 10 s (20 smoothing times)
        r_plain = plain.step(q, coupling, DT, master_rate=0.1)
        r_moving = moving.step(q, coupling, DT, master_rate=0.1)
    assert r_plain is None or np.linalg.norm(r_plain) < 1e-9
    assert r_moving is not None and np.linalg.norm(r_moving) > 1e-5
    np.testing.assert_allclose(coupling @ r_moving, 0.0, atol=1e-9)
    # It moves towards home: the rate has a positive share along minus the error.
    assert float(r_moving @ (q_home - q)) > 0.0
