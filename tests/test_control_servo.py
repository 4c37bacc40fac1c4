"""The servo model of the drives (control/servo.py): the same numbers as its array form."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from rsi_controller.control.servo import SUBSTEPS, ServoModel, ServoTracker


def reference_advance(
    model: ServoModel, setpoints: list[np.ndarray], q: np.ndarray, qd: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The model as written with arrays (the definition the plain-float loop must reproduce)."""
    older = setpoints[-3 - model.delay_cycles]
    newer = setpoints[-2 - model.delay_cycles]
    h = model.cycle_s / SUBSTEPS
    gain = 1.0 / (model.lag_s + h)
    vmax = np.asarray(model.velocity_limit, dtype=float)
    amax = np.asarray(model.acceleration_limit, dtype=float)
    for i in range(1, SUBSTEPS + 1):
        target = older + (newer - older) * (i / SUBSTEPS)
        v_want = np.clip((target - q) * gain, -vmax, vmax)
        qd1 = np.clip(qd + np.clip((v_want - qd) / h, -amax, amax) * h, -vmax, vmax)
        q = q + 0.5 * (qd + qd1) * h
        qd = qd1
    return q, qd


@pytest.mark.parametrize("delay_cycles", [0, 1, 3])
@pytest.mark.parametrize("limited", [True, False])
@pytest.mark.parametrize("prepared", [False, True])
def test_the_tracker_matches_the_array_form_bit_for_bit(
    delay_cycles: int, limited: bool, prepared: bool
) -> None:
    """Also with the next prediction prepared ahead (most cycles, some twice, some not)."""
    rng = np.random.default_rng(delay_cycles + 10 * limited)
    model = ServoModel(
        cycle_s=0.012,
        delay_cycles=delay_cycles,
        lag_s=0.012,
        velocity_limit=tuple(rng.uniform(0.5, 2.0, 6)) if limited else (math.inf,) * 6,
        acceleration_limit=tuple(rng.uniform(2.0, 10.0, 6)) if limited else (math.inf,) * 6,
    )
    q0 = rng.uniform(-1, 1, 6)
    tracker = ServoTracker(model, q0)
    setpoints = [q0.copy() for _ in range(delay_cycles + 3)]
    q, qd = q0.copy(), np.zeros(6)
    setpoint = q0.copy()
    binding = 0
    for k in range(400):
        # Smooth motion with now and then a jump far beyond one cycle's reach (limits bind).
        setpoint = setpoint + rng.normal(0, 0.002, 6)
        if k % 50 == 25:
            setpoint = setpoint + rng.uniform(-0.5, 0.5, 6)
        setpoints.append(setpoint.copy())
        if prepared and k % 5:
            for _ in range(1 + (k % 7 == 0)):
                tracker.prepare()
            # Preparing predicts the next cycle; the current prediction stands until then.
            assert np.array_equal(tracker.q, q) and np.array_equal(tracker.qd, qd)
        q, qd = reference_advance(model, setpoints, q, qd)
        got = tracker.advance(setpoint)
        assert np.array_equal(got, q) and np.array_equal(tracker.q, q)
        assert np.array_equal(tracker.qd, qd)
        binding += bool(limited and np.any(np.abs(qd) >= np.asarray(model.velocity_limit)))
    assert binding > 0 or not limited  # the limits did bind somewhere


def test_a_copy_runs_on_its_own() -> None:
    model = ServoModel(cycle_s=0.012, velocity_limit=(1.0,) * 6, acceleration_limit=(5.0,) * 6)
    tracker = ServoTracker(model, np.zeros(6))
    for _ in range(4):
        tracker.advance(np.full(6, 0.1))
    before = tracker.q
    twin = copy.deepcopy(tracker)
    for _ in range(3):
        twin.advance(np.full(6, 0.5))
    assert np.array_equal(tracker.q, before) and not np.array_equal(twin.q, tracker.q)
    again = copy.deepcopy(tracker)
    for _ in range(3):
        again.advance(np.full(6, 0.5))
    assert np.array_equal(again.q, twin.q) and np.array_equal(again.qd, twin.qd)


def test_limits_of_the_wrong_length_are_refused() -> None:
    model = ServoModel(cycle_s=0.012, velocity_limit=(1.0,) * 5)
    with pytest.raises(ValueError, match="6 axes"):
        ServoTracker(model, np.zeros(6))
