"""Passivity feedback (Eq. 20-28): energy of a swinging platform falls, and the integrator's guards."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from scipy.linalg import expm

from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.estimator import PlatformEstimate
from rsi_controller.control.feedback import PassivityFeedback
from rsi_controller.control.stops import ramp_feedback
from rsi_controller.dynamics import CONSTRAINED_ROWS, CellModel

CELL = load_cell(default_cell_path())
ROWS = list(CONSTRAINED_ROWS)
DT = CELL.slave.cycle_s


@pytest.fixture(scope="module")
def model() -> CellModel:
    return CellModel(CELL.model, gravity=False)


def estimate(velocity: np.ndarray) -> PlatformEstimate:
    return PlatformEstimate(
        valid=True,
        velocity=np.array(velocity, float),
        position=np.zeros(3),
        rotation=np.eye(3),
        age_s=0.0,
    )


def run_swing(
    model: CellModel,
    kd: tuple[float, float, float],
    combine: str,
    seconds: float,
    initial_velocity: tuple[float, float, float] = (0.05, -0.03, 0.02),
    leak_per_s: float = 0.0,
    camera_lost_at_s: float | None = None,
    initial_feedback_momentum: np.ndarray | None = None,
    with_mass: bool = False,
) -> Any:
    """Master idle, platform swinging through its rest position; the energy at every cycle.

    The swing starts at the rest position with a velocity: Eq. 28 integrates velocity, so the
    slave's momentum is K_d times the platform's displacement since the start and returns to
    zero with the sway.  (Released from a displaced position instead, the slave keeps
    K_d * displacement as momentum for ever and walks off to its limits: what the leak is for.)

    Plant (Eq. 6 linearised, x, y, yaw): M' y_dd = -K y + reaction of the slave. Between control
    cycles the slave's momentum is constant and the platform swings freely (exact solution via
    the matrix exponential: energy is conserved there); when a new slave velocity starts, the
    slave's momentum M_pr2' qd changes and the platform takes the opposite impulse (Eq. 4).

    ``camera_lost_at_s``: the tracker stops there; its last sample ages until the camera's
    stale time declares it lost, and the feedback's gain then ramps out as the service ramps it.
    """
    cell = dataclasses.replace(
        CELL,
        controller=dataclasses.replace(
            CELL.controller, mode="fb", kd=kd, combine=combine, feedback_leak_per_s=leak_per_s
        ),
    )
    comp = Compensator(cell, model)
    q_master = np.array(cell.master.start_pose)
    q_slave = np.array(cell.slave.start_pose)
    comp.reset(q_slave)
    if initial_feedback_momentum is not None:
        comp.feedback.momentum[:] = initial_feedback_momentum
    blocks = model.momentum_blocks(model.neutral_q(q_master, q_slave))
    mass = blocks.M_p[np.ix_(ROWS, ROWS)]
    stiffness = np.diag([3600.0, 3600.0, 7000.0])  # ~3.5 s sway, ~2 s yaw with this mass
    a = np.block(
        [[np.zeros((3, 3)), np.eye(3)], [-np.linalg.solve(mass, stiffness), np.zeros((3, 3))]]
    )
    flow = expm(a * DT)
    y = np.zeros(3)
    v = np.array(initial_velocity)
    qd_slave = np.zeros(6)
    p_slave = np.zeros(3)
    energies = []
    est, scale = estimate(v), 1.0
    for k in range(int(seconds / DT)):
        energies.append(0.5 * v @ mass @ v + 0.5 * y @ stiffness @ y)
        if camera_lost_at_s is None or k * DT < camera_lost_at_s:
            est = estimate(v)
        else:
            age = k * DT - camera_lost_at_s
            stale = age > cell.camera.stale_after_s
            est = dataclasses.replace(est, age_s=age, valid=not stale)
            scale = ramp_feedback(scale, 0.0 if stale else 1.0, DT, stopping=False)
        cmd = comp.step(
            SlaveInputs(
                q_master=q_master,
                qd_master=np.zeros(6),
                q_slave=q_slave,
                qd_slave_prev=qd_slave,
                platform=est,
                feedback_gain_scale=scale,
            ),
            DT,
        )
        assert not cmd.diagnostics.fallback and not cmd.diagnostics.violations
        q_slave = q_slave + cmd.increment
        qd_slave = cmd.qd
        new_blocks = model.momentum_blocks(model.neutral_q(q_master, q_slave))
        p_new = new_blocks.M_pr2[ROWS] @ qd_slave
        p_slave, p_step = p_new, p_new - p_slave
        held = initial_feedback_momentum is not None and camera_lost_at_s is not None
        if held and k * DT < camera_lost_at_s:  # type: ignore[operator]
            continue  # the platform held while the slave takes up the feedback's momentum
        v = v - np.linalg.solve(mass, p_step)  # momentum conservation at the step
        state = flow @ np.concatenate([y, v])
        y, v = state[:3], state[3:]
    return (np.array(energies), mass) if with_mass else np.array(energies)


@pytest.mark.parametrize("combine", ["qp", "sum"])
def test_platform_energy_decreases_monotonically_with_the_master_idle(model, combine):
    energies = run_swing(model, kd=(300.0, 300.0, 300.0), combine=combine, seconds=12.0)
    steps = np.diff(energies)
    assert np.all(steps <= 1e-12 * energies[0]), f"energy rose by {steps.max():.3g} J"
    assert energies[-1] < 0.2 * energies[0]  # and it is real dissipation, not just no growth


def test_paper_gains_dissipate_too(model):
    energies = run_swing(
        model, kd=(1.0, 1.0, 300.0), combine="qp", seconds=6.0, initial_velocity=(0.0, 0.0, 0.02)
    )
    assert np.all(np.diff(energies) <= 1e-12 * energies[0])
    assert energies[-1] < 0.7 * energies[0]  # yaw gain 300 on the ~2 s yaw mode


def test_gains_must_be_non_negative():
    # Eq. 22 needs K_d > 0: a negative gain would pump energy into the sway.
    with pytest.raises(ValueError):
        PassivityFeedback((-1.0, 1.0, 1.0))


def test_integrates_held_velocity_with_leak():
    fb = PassivityFeedback((2.0, 2.0, 100.0), leak_per_s=0.5)
    v = np.array([0.01, -0.02, 0.001])
    out = None
    for _ in range(10):
        out = fb.step(v, DT)
    decay = np.exp(-0.5 * DT)
    expected = sum(decay**k for k in range(10)) * np.array([2.0, 2.0, 100.0]) * v * DT
    np.testing.assert_allclose(out, expected, rtol=1e-12)


def test_no_estimate_integrates_nothing_and_scale_zero_clears():
    fb = PassivityFeedback((1.0, 1.0, 1.0))
    fb.step(np.array([1.0, 1.0, 1.0]), DT)
    held = fb.momentum.copy()
    np.testing.assert_allclose(fb.step(None, DT), held)
    np.testing.assert_allclose(fb.step(None, DT, gain_scale=0.5), 0.5 * held)
    assert np.all(fb.step(np.array([1.0, 1.0, 1.0]), DT, gain_scale=0.0) == 0.0)
    assert np.all(fb.momentum == 0.0)


def test_anti_windup_stops_integrating_into_the_unmet_direction():
    fb = PassivityFeedback((1.0, 1.0, 1.0), anti_windup=True)
    v = np.array([1.0, -1.0, 1.0])
    unmet = np.array([0.5, 0.5, 0.0])  # x asked for more than delivered; y the other way
    out = fb.step(v, DT, unmet_last=unmet)
    np.testing.assert_allclose(out, [0.0, -DT, DT])
    plain = PassivityFeedback((1.0, 1.0, 1.0), anti_windup=False)
    np.testing.assert_allclose(plain.step(v, DT, unmet_last=unmet), v * DT)


def test_saturated_feedback_does_not_wind_up(model):
    """A platform velocity that never goes away (a bias) against a slave that saturates."""
    cell = dataclasses.replace(
        CELL,
        controller=dataclasses.replace(
            CELL.controller, mode="fb", kd=(5000.0, 5000.0, 5000.0), feedback_leak_per_s=0.0
        ),
    )
    comp = Compensator(cell, model)
    q_master = np.array(cell.master.start_pose)
    q_slave = np.array(cell.slave.start_pose)
    qd = np.zeros(6)
    for _ in range(200):
        cmd = comp.step(SlaveInputs(q_master, np.zeros(6), q_slave, qd, estimate([0.05, 0, 0])), DT)
        q_slave, qd = q_slave + cmd.increment, cmd.qd
    saturated = cmd.diagnostics.saturated
    assert saturated
    frozen_before = comp.feedback.momentum.copy()
    cmd = comp.step(SlaveInputs(q_master, np.zeros(6), q_slave, qd, estimate([0.05, 0, 0])), DT)
    assert comp.feedback.momentum[0] == pytest.approx(frozen_before[0])  # x stopped integrating


def test_qp_combination_leaves_no_more_momentum_than_clipping_the_sum(model):
    """The same cycle through both combine modes, feedback beyond what the slave can follow.

    Sum-then-clip is one admissible point of the combined QP, so the QP's weighted unmet
    momentum (its objective, up to the small kinetic energy term) can only be lower.  (Full
    variant: in the decoupled one the joint-by-joint clip of the sum may break Eq. 18, which
    the QP never does, so the two would not search the same set.)
    """
    rng = np.random.default_rng(8)
    weights = CELL.controller.slack_weight * np.array([1.0, 1.0, CELL.controller.rotation_weight])
    comps = {}
    for combine in ("qp", "sum"):
        cell = dataclasses.replace(
            CELL,
            controller=dataclasses.replace(
                CELL.controller,
                mode="ff+fb",
                kd=(3000.0, 3000.0, 3000.0),
                combine=combine,
                variant="full",
                anti_windup=False,
                feedback_leak_per_s=0.0,
            ),
        )
        comps[combine] = Compensator(cell, model)
    strictly_better = 0
    for _ in range(20):
        q_slave = np.array(CELL.slave.start_pose) + rng.normal(size=6) * 0.1
        q_slave[3] = 0.0
        qd_prev = rng.normal(size=6) * 0.1
        qd_prev[3] = 0.0
        inputs = SlaveInputs(
            np.array(CELL.master.start_pose),
            rng.normal(size=6) * 0.2,
            q_slave,
            qd_prev,
            estimate(rng.normal(size=3) * 0.3),
        )
        integrated = rng.normal(size=3) * np.array([20.0, 20.0, 5.0])  # N s, N s, N m s
        cost = {}
        for combine, comp in comps.items():
            comp.reset(q_slave)
            comp.feedback.momentum[:] = integrated  # as if integrated over earlier cycles
            cmd = comp.step(inputs, DT)
            assert cmd.diagnostics.violations == ()
            cost[combine] = float(weights @ np.abs(cmd.diagnostics.unmet_momentum))
        assert cost["qp"] <= cost["sum"] * (1 + 1e-6) + 10.0  # + the kinetic energy term
        strictly_better += cost["qp"] < 0.99 * cost["sum"]
    assert strictly_better >= 5


def test_a_held_camera_sample_is_not_integrated_once_its_successor_is_overdue(model):
    """The tracker stops: its last sample stays 'valid' until the camera's stale time (300 ms)
    declares it lost, but the zero-order hold must not integrate it for all of that time (it
    used to, about four frames' worth of one old velocity, which the platform then got back as
    a push when the feedback ramped out)."""
    cell = dataclasses.replace(
        CELL,
        controller=dataclasses.replace(
            CELL.controller, mode="fb", feedback_leak_per_s=0.0, feedback_frame_integration=False
        ),
    )
    assert cell.camera.stale_after_s > 2 * cell.camera.period_s
    comp = Compensator(cell, model)
    q_master, q_slave = np.array(cell.master.start_pose), np.array(cell.slave.start_pose)
    comp.reset(q_slave)
    v = np.array([0.004, -0.003, 0.002])
    qd, momenta, ages = np.zeros(6), [], []
    for k in range(int(cell.camera.stale_after_s / DT)):  # still inside the stale time
        age = k * DT
        est = dataclasses.replace(estimate(v), age_s=age, frame_count=1, frame_dt_s=0.08)
        cmd = comp.step(SlaveInputs(q_master, np.zeros(6), q_slave, qd, est), DT)
        q_slave, qd = q_slave + cmd.increment, cmd.qd
        momenta.append(comp.feedback.momentum.copy())
        ages.append(age)
    momenta_a, ages_a = np.array(momenta), np.array(ages)
    hold = 1.5 * cell.camera.period_s
    # Held for a frame and a half: integrated every cycle, as the zero-order hold does ...
    held = momenta_a[ages_a <= hold]
    np.testing.assert_allclose(held[-1], np.array(cell.controller.kd) * v * DT * len(held))
    # ... and not a cycle longer, however long the camera takes to be declared lost.
    np.testing.assert_array_equal(
        momenta_a[ages_a > hold], np.broadcast_to(held[-1], (int(np.sum(ages_a > hold)), 3))
    )


def test_a_lost_camera_hands_the_feedback_momentum_back_without_a_kick(model):
    """The camera goes away with the platform at rest but the feedback holding momentum p (the
    integral of noise and of the last swing). The slave must give p back as the gain ramps
    out, and the platform takes it: handed back at once, that is a kick of energy
    p' M^-1 p / 2. Handed back over 1 s (the ramp before), inside a sway period, the swing
    kept 79 % of that; over the ramp that is longer than the sway periods, 0.05 %."""
    p0 = np.array([8.0, -6.0, 1.5])  # N s, N s, N m s: a few mm of noise times K_d
    e, mass = run_swing(
        model, (1000.0, 1000.0, 300.0), "qp", 8.0, (0.0, 0.0, 0.0), camera_lost_at_s=1.0,
        initial_feedback_momentum=p0, with_mass=True,
    )  # fmt: skip
    kick = 0.5 * p0 @ np.linalg.solve(mass, p0)
    free = e[int(7.0 / DT) :]  # the gain is out: a free swing
    assert free.max() <= 0.05 * kick, free.max() / kick
