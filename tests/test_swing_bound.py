"""benchmarks/swing_program.py: the least sway integral from an initial swing, on cases with a
known answer (no input: the free swing, analytic on an undamped oscillator and from the
Gramian on the plant; a huge input box: next to nothing), the linearisation against the
emulator's own plant, and the momentum box as an outer bound of what the slave's boxes give."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import swing_program as sp


def _box(momentum: float, rate: float) -> sp.MomentumBox:
    return sp.MomentumBox(
        times_s=np.zeros(1),
        momentum=np.full((1, 6), momentum),
        momentum_xy=np.full(1, momentum),
        rate=np.full(6, rate),
        rate_xy=rate,
    )


def _oscillator(mass: float = 1000.0, period_s: float = 3.0) -> sp.LinearPlatform:
    """Six uncoupled undamped oscillators of one period (translation and rotation alike)."""
    k = mass * (2 * math.pi / period_s) ** 2
    return sp.LinearPlatform(
        mass=np.eye(6) * mass, stiffness=np.eye(6) * k, damping=np.zeros((6, 6))
    )


@pytest.fixture(scope="module")
def plant_model():  # type: ignore[no-untyped-def]
    cell, _, plant = sp.tight_case_plant()
    return cell, plant, sp.linearise(plant)


def test_no_input_gives_the_free_oscillations_integral_analytically() -> None:
    lin = _oscillator()
    omega = 2 * math.pi / 3.0
    duration = 2.0
    z0 = sp.initial_state(lin, np.array([0.02, -0.015, 0.0]), np.zeros(3))
    opt = sp.minimum_integral(lin, z0, _box(0.0, 0.0), duration, 0.012, "xy")
    # x = A cos(wt): the integral of x^2 over [0, T] is A^2 (T/2 + sin(2wT) / (4w)).
    analytic = 25.0**2 * (duration / 2 + math.sin(2 * omega * duration) / (4 * omega))
    assert opt.integral == pytest.approx(analytic, rel=1e-6)
    # The step's length does not matter without an input: the discretisation is exact.
    coarse = sp.minimum_integral(lin, z0, _box(0.0, 0.0), duration, 0.048, "xy")
    assert coarse.integral == pytest.approx(analytic, rel=1e-6)


def test_no_input_on_the_plant_gives_its_free_swing_from_the_gramian(plant_model) -> None:  # type: ignore[no-untyped-def]
    _, _, lin = plant_model
    z0 = sp.initial_state(lin, np.array([0.02, -0.015, 0.0]), np.radians([0.0, 0.0, 0.3]))
    for output in ("xy", "yaw"):
        opt = sp.minimum_integral(lin, z0, _box(0.0, 0.0), 3.0, 0.012, output)
        assert opt.status == "Solved"
        assert opt.integral == pytest.approx(sp.free_integral(lin, z0, 3.0, output), rel=1e-5)
    # Barely damped, the swing keeps about its mean square (A^2 / 2) over three seconds.
    assert sp.free_integral(lin, z0, 3.0, "xy") == pytest.approx(25.0**2 / 2 * 3.0, rel=0.15)


def test_a_larger_box_leaves_less_shrinking_towards_nothing_as_bang_bang_predicts() -> None:
    lin = _oscillator()
    z0 = sp.initial_state(lin, np.array([0.02, -0.015, 0.0]), np.zeros(3))
    free = sp.minimum_integral(lin, z0, _box(0.0, 0.0), 2.0, 0.012, "xy").integral
    small = sp.minimum_integral(lin, z0, _box(20.0, 100.0), 2.0, 0.012, "xy").integral
    # The momentum box out of the way, the rate's bound a (a force) sets how fast the platform
    # can be taken to the centre and held there: ~ 2 sqrt(x0 M / a), far shorter than the
    # 3 s swing, so the least integral shrinks like a^-1/2 towards zero.
    fast = [
        sp.minimum_integral(lin, z0, _box(1e4, a), 2.0, 0.012, "xy").integral for a in (1e3, 1e4)
    ]
    assert free > small > fast[0] > fast[1]
    assert fast[0] / fast[1] == pytest.approx(math.sqrt(10.0), rel=0.1)
    assert fast[1] < 0.05 * free


def test_the_linearisation_follows_the_plants_own_free_swing(plant_model) -> None:  # type: ignore[no-untyped-def]
    _, plant, lin = plant_model
    start = np.array([0.02, -0.015, 0.0])
    plant.set_platform(start, np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(6))
    arms_q = plant.q[7:].copy()
    still = np.zeros(12)
    seconds = 1.2
    for _ in range(round(seconds / plant.options.substep_s)):
        plant.step(arms_q, still, still)
    a, _ = lin.system()
    z = scipy.linalg.expm(a[:12, :12] * seconds) @ sp.initial_state(lin, start, np.zeros(3))[:12]
    moved = plant.platform_position[:2] - start[:2]
    # A third of a swing period on: the platform has moved ~20 mm back; the model agrees to
    # 1 % of that (the cables' geometry is nonlinear at 25 mm on 3 m only to ~1e-4).
    assert np.linalg.norm(moved) > 0.015
    assert np.linalg.norm(z[:2] - plant.platform_position[:2]) < 0.01 * np.linalg.norm(moved)
    modes = lin.modes()
    assert modes[0]["period_s"] == pytest.approx(3.47, abs=0.05)


def test_the_momentum_box_holds_every_momentum_the_slaves_boxes_give(plant_model) -> None:  # type: ignore[no-untyped-def]
    cell, plant, _ = plant_model
    limits = cell.limits.slave
    velocity = np.asarray(limits.velocity) * 0.3
    acceleration = np.asarray(limits.acceleration) * 0.3
    lower, upper = np.asarray(limits.lower), np.asarray(limits.upper)
    box, _ = sp.momentum_box(
        plant,
        np.asarray(cell.slave.start_pose),
        velocity,
        acceleration,
        lower,
        upper,
        samples=150,
        refine=2,
    )
    rng = np.random.default_rng(7)
    worst_xy = 0.0
    for _ in range(300):
        q = lower + (upper - lower) * rng.random(6)
        qd = velocity * rng.choice([-1.0, 1.0], 6) * rng.random(6) ** 0.1
        u = sp.slave_coupling(plant, q) @ qd
        worst_xy = max(worst_xy, math.hypot(u[0], u[1]) / box.momentum_xy[0])
        assert np.all(np.abs(u[2:]) <= box.momentum[0, 2:] * (1 + 1e-9))
    assert worst_xy <= 1.0
    # ... and it is not a loose number either: random rates come within half of it.
    assert worst_xy > 0.5
