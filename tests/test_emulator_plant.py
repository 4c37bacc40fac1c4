"""Plant physics: the cable-suspended platform against closed-form pendulum results."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.dynamics import CellModel
from rsi_emulator.plant import ModelError, Plant, PlantError, PlantOptions, true_model

CELL = load_cell(default_cell_path())
QM = np.array(CELL.master.start_pose)
QS = np.array(CELL.slave.start_pose)
G = CELL.model.gravity
ARMS_Q = np.concatenate([QM, QS])
ZERO = np.zeros(12)


def run_fixed_arms(plant: Plant, seconds: float, probe=None) -> list:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(round(seconds / plant.options.substep_s)):
        plant.step(ARMS_Q, ZERO, ZERO)
        if probe is not None:
            out.append(probe(plant))
    return out


def period_from_crossings(signal: np.ndarray, dt: float) -> float:
    s = signal - signal.mean()
    up = np.where((s[:-1] < 0) & (s[1:] >= 0))[0]
    # Sub-sample crossing times by linear interpolation.
    times = (up + s[up] / (s[up] - s[up + 1])) * dt
    assert len(times) >= 2, "not enough oscillations to measure a period"
    return float(np.mean(np.diff(times)))


def test_static_tensions_sum_to_the_weight_and_the_pose_is_an_equilibrium() -> None:
    plant = Plant(CELL.model, QM, QS)
    weight = plant.total_mass() * G
    tensions = plant.cable_tensions()
    assert (tensions > 0).all()
    assert tensions.sum() == pytest.approx(weight, rel=1e-9)
    assert plant.static_residual < 1e-6 * weight
    run_fixed_arms(plant, 0.5)
    assert np.abs(plant.q[:3]).max() < 1e-9 and np.abs(plant.v[:6]).max() < 1e-9


def test_small_swing_period_is_the_pendulum_period() -> None:
    plant = Plant(CELL.model, QM, QS, PlantOptions(structural_damping=False, cable_damping=False))
    plant.set_platform(np.array([0.02, 0.0, 0.0]))
    x = np.array(run_fixed_arms(plant, 8.0, lambda p: p.q[0]))
    length = float(
        np.mean(
            np.linalg.norm(
                np.array(CELL.model.cables.anchors) - np.array(CELL.model.cables.attachments),
                axis=1,
            )
        )
    )
    expected = 2 * math.pi * math.sqrt(length / G)
    measured = period_from_crossings(x, plant.options.substep_s)
    assert measured == pytest.approx(expected, rel=0.01)


def test_yaw_period_is_the_bifilar_period() -> None:
    plant = Plant(CELL.model, QM, QS, PlantOptions(structural_damping=False, cable_damping=False))
    plant.set_platform(np.zeros(3), twist_world=np.array([0, 0, 0, 0, 0, 0.01]))
    yaw = np.array(run_fixed_arms(plant, 6.0, lambda p: p.yaw()))
    blocks = CellModel(CELL.model).momentum_blocks(plant.cell.neutral_q(QM, QS))
    inertia = blocks.M_p[5, 5]  # about the vertical through the platform origin
    attach = np.array(CELL.model.cables.attachments)
    r2 = float(np.mean(attach[:, 0] ** 2 + attach[:, 1] ** 2))
    length = 3.0
    expected = 2 * math.pi * math.sqrt(inertia * length / (plant.total_mass() * G * r2))
    measured = period_from_crossings(yaw, plant.options.substep_s)
    assert measured == pytest.approx(expected, rel=0.03)


def _arm_motion(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    amp = np.array([0.5, 0.3, 0.3, 0.5, 0.4, 1.0] * 2)
    w = 2 * math.pi * np.array([0.3, 0.25, 0.35, 0.4, 0.3, 0.5, 0.2, 0.3, 0.25, 0.3, 0.35, 0.6])
    return ARMS_Q + amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)


@pytest.mark.parametrize(
    ("hold", "substep_s"),
    [("stage", 0.002), ("substep", 0.002), ("substep", PlantOptions().substep_s)],
)
def test_momentum_is_conserved_by_arm_motion_without_cables_and_gravity(
    hold: str, substep_s: float
) -> None:
    plant = Plant(
        CELL.model,
        QM,
        QS,
        PlantOptions(
            cables=False,
            gravity=False,
            structural_damping=False,
            mass_matrix=hold,
            substep_s=substep_s,
        ),
    )
    q, qd, _ = _arm_motion(0.0)
    plant.q[7:], plant.v[6:] = q, qd
    h0 = plant.total_momentum()
    dt = plant.options.substep_s
    # The momentum the arms alone would carry if the platform were held: the scale of the test.
    arm_only = plant.cell.total_momentum(plant.q, np.concatenate([np.zeros(6), qd]))
    scale = float(np.abs(arm_only).max())
    for i in range(round(4.0 / dt)):
        t = i * dt
        q, qd, _ = _arm_motion(t)
        _, _, qdd_mid = _arm_motion(t + dt / 2)
        plant.step(q, qd, qdd_mid)
    drift = float(np.abs(plant.total_momentum() - h0).max())
    assert scale > 10.0, "the arm motion must carry real momentum for the test to mean anything"
    assert drift < (1e-5 if hold == "stage" else 1e-3) * scale
    assert np.abs(plant.q[:2]).max() > 0.01, "the platform must have moved in reaction"


def test_fast_dynamics_equal_the_cell_model_hybrid_dynamics() -> None:
    plant = Plant(CELL.model, QM, QS)
    plant.set_platform(
        np.array([0.01, -0.02, 0.001]),
        np.array([0.001, -0.002, 0.01, 1.0]),
        np.array([0.05, 0.02, -0.01, 0.001, 0.002, 0.01]),
    )
    q, qd, qdd = _arm_motion(0.3)
    plant.q[7:], plant.v[6:] = q, qd
    rot = plant.platform_rotation
    wrench_local = plant._external_local(plant.q, plant.v)
    wrench_world = np.concatenate([rot @ wrench_local[:3], rot @ wrench_local[3:]])
    reference = CellModel(CELL.model).platform_acceleration(plant.q, plant.v, qdd, wrench_world)
    mine = plant._platform_accel(plant.q, plant.v, qdd, None)
    assert np.allclose(mine, reference, rtol=1e-9, atol=1e-9)


def test_energy_does_not_grow_without_input() -> None:
    plant = Plant(CELL.model, QM, QS, PlantOptions(structural_damping=False, cable_damping=False))
    # Swing, yaw and a vertical bounce on the stiff cable mode (~12 Hz at 2.2e6 N/m).
    plant.set_platform(
        np.array([0.03, -0.02, 0.001]), twist_world=np.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.01])
    )
    e0 = plant.energy()
    energies = run_fixed_arms(plant, 4.0, lambda p: p.energy())[::50]
    assert max(energies) <= e0 + 1e-6 * abs(e0) + 1e-6
    damped = Plant(CELL.model, QM, QS)
    damped.set_platform(np.array([0.03, -0.02, 0.001]))
    series = np.array(run_fixed_arms(damped, 4.0, lambda p: p.energy())[::50])
    assert (np.diff(series) <= 1e-6).all(), "with damping the energy must only fall"
    assert series[-1] < series[0]


def test_model_error_changes_the_truth_only() -> None:
    truth = true_model(
        CELL.model,
        ModelError(
            payload_mass_scale_slave=1.5,
            platform_mass_scale=1.1,
            platform_com_offset=(0.01, 0.0, 0.0),
            cable_stiffness_scale=0.5,
        ),
    )
    assert truth.slave_payload.mass == pytest.approx(1.5 * CELL.model.slave_payload.mass)
    assert truth.platform.mass == pytest.approx(1.1 * CELL.model.platform.mass)
    assert truth.cables.stiffness == pytest.approx(0.5 * CELL.model.cables.stiffness)
    assert truth.platform.com_offset[0] == pytest.approx(CELL.model.platform.com_offset[0] + 0.01)
    heavier = Plant(truth, QM, QS)
    assert heavier.cable_tensions().sum() > Plant(CELL.model, QM, QS).cable_tensions().sum()


def test_unholdable_pose_is_a_typed_error() -> None:
    # All attachments on one side of the com: tension-only cables cannot hold the moment.
    cables = dataclasses.replace(
        CELL.model.cables,
        anchors=((1.0, 1.0, 3.15), (1.0, -1.0, 3.15), (1.2, 0.0, 3.15)),
        attachments=((1.0, 1.0, 0.15), (1.0, -1.0, 0.15), (1.2, 0.0, 0.15)),
    )
    with pytest.raises(PlantError, match="tension"):
        Plant(dataclasses.replace(CELL.model, cables=cables), QM, QS)
