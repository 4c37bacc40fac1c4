"""CellModel: momentum blocks, their frame convention, mass properties and the hybrid dynamics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.dynamics import CONSTRAINED_ROWS, CellModel, DynamicsError, load_arm
from rsi_controller.dynamics.arm import payload_body


@pytest.fixture(scope="module")
def cfg():
    return load_cell(default_cell_path()).model


@pytest.fixture(scope="module")
def cm(cfg):
    return CellModel(cfg)


@pytest.fixture(scope="module")
def cm_free(cfg):
    return CellModel(cfg, gravity=False)


def _random_states(cm, n, seed=11):
    """Configurations with rotated, displaced platforms and random twists."""
    rng = np.random.default_rng(seed)
    lo, hi = cm.model.lowerPositionLimit, cm.model.upperPositionLimit
    for _ in range(n):
        q = cm.neutral_q(
            rng.uniform(lo[7:13], hi[7:13]),
            rng.uniform(lo[13:], hi[13:]),
            rng.uniform(-0.5, 0.5, 3),
            rng.normal(size=4),
        )
        yield q, rng.normal(size=18)


def _skew(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def _world_twist(cm, q, v):
    rot = cm.platform_rotation(q)
    return np.concatenate([rot @ v[:3], rot @ v[3:6]])


# --------------------------------------------------------------------------- structure


def test_index_layout(cm):
    assert (cm.nq, cm.nv) == (19, 18)
    assert cm.model.names[1] == "platform_free_flyer"
    assert [cm.model.names[j] for j in range(2, 14)] == (
        [f"master_joint_{i}" for i in range(1, 7)] + [f"slave_joint_{i}" for i in range(1, 7)]
    )
    assert [cm.model.joints[j].idx_q for j in (2, 8)] == [7, 13]
    assert [cm.model.joints[j].idx_v for j in (2, 8)] == [6, 12]
    assert CONSTRAINED_ROWS == (0, 1, 5)


def test_blocks_are_symmetric_positive_definite(cm):
    for q, _ in _random_states(cm, 6):
        blocks = cm.momentum_blocks(q)
        full = cm.mass_matrix(q)
        for name, mat in (
            ("M", full),
            ("M_p", blocks.M_p),
            ("M_r1", blocks.M_r1),
            ("M_r2", blocks.M_r2),
        ):
            np.testing.assert_allclose(mat, mat.T, atol=1e-9, err_msg=name)
            assert np.linalg.eigvalsh(mat).min() > 1e-6, name
        # the arm blocks are the joint-space rows of M, untouched by the platform rotation
        np.testing.assert_array_equal(blocks.M_r1, full[6:12, 6:12])
        np.testing.assert_array_equal(blocks.M_r2, full[12:, 12:])


def test_blocks_are_fresh_arrays(cm):
    q = cm.neutral_q(np.zeros(6), np.zeros(6))
    first = cm.momentum_blocks(q)
    saved = first.M_pr2.copy()
    cm.momentum_blocks(cm.neutral_q(np.ones(6), -np.ones(6)))
    np.testing.assert_array_equal(first.M_pr2, saved)  # no aliasing of preallocated scratch


def test_the_constrained_blocks_are_the_momentum_blocks_rows_to_the_last_bit(cm):
    rows = list(CONSTRAINED_ROWS)
    for q, _ in _random_states(cm, 20):
        full = cm.momentum_blocks(q)
        part = cm.constrained_blocks(q)
        np.testing.assert_array_equal(part.M_pr1, full.M_pr1[rows])
        np.testing.assert_array_equal(part.M_pr2, full.M_pr2[rows])
        np.testing.assert_array_equal(part.M_r2, full.M_r2)
    first = cm.constrained_blocks(cm.neutral_q(np.zeros(6), np.zeros(6)))
    saved = first.M_pr2.copy(), first.M_r2.copy()
    cm.constrained_blocks(cm.neutral_q(np.ones(6), -np.ones(6)))
    np.testing.assert_array_equal(first.M_pr2, saved[0])  # no aliasing of preallocated scratch
    np.testing.assert_array_equal(first.M_r2, saved[1])


def test_platform_block_is_the_system_composite_inertia_in_inertial_axes(cm):
    """Linear rows: m v + m w x (c - p). So M_p = [[m E, -m [c-p]x], [m [c-p]x, I_p]]."""
    for q, _ in _random_states(cm, 4):
        mass, com = cm.mass_properties(q)
        lever = com - q[:3]
        blocks = cm.momentum_blocks(q)
        np.testing.assert_allclose(blocks.M_p[:3, :3], mass * np.eye(3), atol=1e-9)
        np.testing.assert_allclose(blocks.M_p[:3, 3:], -mass * _skew(lever), atol=1e-9)
        np.testing.assert_allclose(blocks.M_p[3:, :3], mass * _skew(lever), atol=1e-9)


def test_platform_rows_rotate_with_the_platform(cm):
    """Same arm angles, platform yawed: M_p and M_pr turn with R; body-axes M stays the same."""
    q_arms = (
        np.array([0.3, -1.2, 1.6, 0.2, -0.7, 0.4]),
        np.array([-0.2, -1.4, 1.9, -0.5, 0.8, 1.0]),
    )
    yaw = 0.7
    q0 = cm.neutral_q(*q_arms)
    q1 = cm.neutral_q(*q_arms, platform_quat_xyzw=(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))
    np.testing.assert_allclose(cm.mass_matrix(q0), cm.mass_matrix(q1), atol=1e-9)
    b0, b1 = cm.momentum_blocks(q0), cm.momentum_blocks(q1)
    rot = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    )
    t = np.kron(np.eye(2), rot)
    np.testing.assert_allclose(b1.M_p, t @ b0.M_p @ t.T, atol=1e-9)
    np.testing.assert_allclose(b1.M_pr1, t @ b0.M_pr1, atol=1e-9)
    np.testing.assert_allclose(b1.M_pr2, t @ b0.M_pr2, atol=1e-9)
    assert np.abs(b1.M_pr1 - b0.M_pr1).max() > 1.0  # the rotation matters at this size


# --------------------------------------------------------------------------- momentum


def _momentum_by_summing_links(cm, q, v):
    """Sum of every body's spatial momentum, in world axes about the world origin."""
    model = cm.model
    data = model.createData()
    pin.forwardKinematics(model, data, q, v)
    total = pin.Force.Zero()
    for j in range(1, model.njoints):
        total += data.oMi[j].act(model.inertias[j] * data.v[j])
    return np.concatenate([total.linear, total.angular])


def test_blocks_times_velocities_is_the_system_momentum(cm):
    """Eq. 4's left side with a rotated platform equals the momentum summed link by link.

    The platform twist is Pinocchio's body twist; the blocks want its inertial-axes
    version at the platform origin. The result is the momentum in inertial axes about
    the platform origin; moved to the world origin it must match.
    """
    for q, v in _random_states(cm, 6):
        assert abs(q[3:7] @ np.array([0, 0, 0, 1.0])) < 0.999  # really rotated
        b = cm.momentum_blocks(q)
        h_platform = b.M_p @ _world_twist(cm, q, v) + b.M_pr1 @ v[6:12] + b.M_pr2 @ v[12:]
        about_origin = h_platform.copy()
        about_origin[3:] += np.cross(q[:3], h_platform[:3])
        by_links = _momentum_by_summing_links(cm, q, v)
        scale = np.abs(by_links).max()
        np.testing.assert_allclose(about_origin, by_links, atol=1e-10 * scale)
        np.testing.assert_allclose(cm.total_momentum(q, v), by_links, atol=1e-10 * scale)


def test_using_the_body_twist_directly_would_be_wrong(cm):
    """Guards the convention: feeding the body twist into the blocks misses the momentum."""
    q, v = next(_random_states(cm, 1, seed=5))
    b = cm.momentum_blocks(q)
    wrong = b.M_p @ v[:6] + b.M_pr1 @ v[6:12] + b.M_pr2 @ v[12:]
    right = b.M_p @ _world_twist(cm, q, v) + b.M_pr1 @ v[6:12] + b.M_pr2 @ v[12:]
    assert np.abs(wrong - right).max() > 1.0


def test_platform_velocity_convention_by_finite_differences(cm):
    """v[:3] is the platform origin's velocity in PLATFORM axes and v[3:6] its angular velocity."""
    q, v = next(_random_states(cm, 1, seed=8))
    h = 1e-7
    q_next = cm.integrate(q, v * h)
    p0, r0 = cm.frame_pose(q, "platform")
    p1, r1 = cm.frame_pose(q_next, "platform")
    np.testing.assert_allclose((p1 - p0) / h, r0 @ v[:3], atol=1e-5)
    w_world_skew = (r1 - r0) / h @ r0.T
    np.testing.assert_allclose(
        [w_world_skew[2, 1], w_world_skew[0, 2], w_world_skew[1, 0]], r0 @ v[3:6], atol=1e-5
    )


# --------------------------------------------------------------------------- mass properties


def test_total_mass_and_com_match_the_data(cm, cfg):
    arm = load_arm(cfg.arm_file)
    master_payload, slave_payload = (
        payload_body(cfg.master_payload),
        payload_body(cfg.slave_payload),
    )
    expected_mass = (
        cfg.platform.mass + 2 * arm.total_mass + master_payload.mass + slave_payload.mass
    )
    assert expected_mass == pytest.approx(1000.0 + 2 * 252.06 + 3.0 + 18.0)
    for q, _ in _random_states(cm, 3, seed=2):
        mass, com = cm.mass_properties(q)
        assert mass == pytest.approx(expected_mass, rel=1e-12)
        p, r = cm.frame_pose(q, "platform")
        weighted = cfg.platform.mass * (p + r @ np.array(cfg.platform.com_offset))
        for prefix, payload in (("master", master_payload), ("slave", slave_payload)):
            for link in arm.links:
                lp, lr = cm.frame_pose(q, f"{prefix}_{link.name}")
                weighted += link.mass * (lp + lr @ np.array(link.com_xyz))
            tp, tr = cm.frame_pose(q, f"{prefix}_payload")
            weighted += payload.mass * (tp + tr @ payload.com)
        np.testing.assert_allclose(com, weighted / expected_mass, atol=1e-12)


def test_mass_properties_default_configuration(cm):
    mass, com = cm.mass_properties()
    mass_q, com_q = cm.mass_properties(cm.neutral_q(np.zeros(6), np.zeros(6)))
    assert mass == mass_q
    np.testing.assert_array_equal(com, com_q)


def test_platform_com_offset_and_payload_change_with_the_config(cfg):
    base = CellModel(cfg)
    moved = CellModel(
        replace(
            cfg,
            platform=replace(cfg.platform, com_offset=(0.1, 0.0, 0.0)),
            slave_payload=replace(cfg.slave_payload, parts=()),
        )
    )
    mass, com = moved.mass_properties()
    base_mass, base_com = base.mass_properties()
    assert mass == pytest.approx(base_mass - 18.0)
    q0 = base.neutral_q(np.zeros(6), np.zeros(6))
    pos, rot = base.frame_pose(q0, "slave_payload")
    dumbbell_com = pos + rot @ payload_body(cfg.slave_payload).com
    expected = (
        base_mass * base_com + cfg.platform.mass * np.array([0.1, 0.0, 0.0]) - 18.0 * dumbbell_com
    ) / (base_mass - 18.0)
    np.testing.assert_allclose(com, expected, atol=1e-12)


def test_armature_adds_to_the_joint_diagonal_only(cfg):
    armature = (0.5, 0.4, 0.3, 0.02, 0.02, 0.01)
    with_rotors = CellModel(replace(cfg, armature=armature))
    plain = CellModel(cfg)
    q = plain.neutral_q(np.full(6, 0.3), np.full(6, -0.4), platform_quat_xyzw=(0.1, 0.0, 0.2, 0.97))
    a, b = with_rotors.momentum_blocks(q), plain.momentum_blocks(q)
    np.testing.assert_allclose(a.M_r1 - b.M_r1, np.diag(armature), atol=1e-12)
    np.testing.assert_allclose(a.M_r2 - b.M_r2, np.diag(armature), atol=1e-12)
    np.testing.assert_allclose(a.M_p, b.M_p, atol=1e-12)
    np.testing.assert_allclose(a.M_pr1, b.M_pr1, atol=1e-12)


# --------------------------------------------------------------------------- hybrid dynamics


def test_platform_acceleration_matches_articulated_body_dynamics(cm):
    """Prescribing the arm accelerations ABA produces must give back ABA's platform part.

    The wrench goes in world axes; ABA wants the free flyer's force in platform axes.
    """
    rng = np.random.default_rng(4)
    data = cm.model.createData()
    for q, v in _random_states(cm, 5, seed=9):
        rot = cm.platform_rotation(q)
        wrench_world = rng.normal(size=6) * 200.0
        tau = np.concatenate(
            [rot.T @ wrench_world[:3], rot.T @ wrench_world[3:], rng.normal(size=12) * 50]
        )
        ddq = pin.aba(cm.model, data, q, v, tau)
        got = cm.platform_acceleration(q, v, ddq[6:], wrench_world)
        np.testing.assert_allclose(got, ddq[:6], atol=1e-9 * max(1.0, np.abs(ddq[:6]).max()))


def test_gravity_free_fall_and_support(cm, cm_free, cfg):
    q = cm.neutral_q(
        np.array([0.2, -1.3, 1.5, 0.0, 0.4, 0.0]),
        np.zeros(6),
        platform_quat_xyzw=(0.0, 0.0, 0.38268343, 0.92387953),
    )
    rot = cm.platform_rotation(q)
    rest = np.zeros(18)
    fall = cm.platform_acceleration(q, rest, np.zeros(12), np.zeros(6))
    np.testing.assert_allclose(rot @ fall[:3], [0, 0, -cfg.gravity], atol=1e-9)
    np.testing.assert_allclose(fall[3:], 0.0, atol=1e-9)
    # hold the whole system's weight at its com (expressed at the platform origin): no motion
    mass, com = cm.mass_properties(q)
    force = np.array([0, 0, mass * cfg.gravity])
    support = np.concatenate([force, np.cross(com - q[:3], force)])
    np.testing.assert_allclose(
        cm.platform_acceleration(q, rest, np.zeros(12), support), 0.0, atol=1e-9
    )
    np.testing.assert_allclose(
        cm_free.platform_acceleration(q, rest, np.zeros(12), np.zeros(6)), 0.0, atol=1e-12
    )


def test_arm_acceleration_pushes_the_platform_back(cm_free):
    """Eq. 3 at rest: M_p a_p = -M_pr1 qdd1 (inertial axes, no velocity terms)."""
    q = cm_free.neutral_q(
        np.array([0.1, -1.2, 1.4, 0.3, -0.5, 0.2]),
        np.zeros(6),
        platform_quat_xyzw=(0.2, -0.1, 0.3, 0.92),
    )
    qdd = np.concatenate([np.array([2.0, -1.0, 1.5, 3.0, -2.0, 4.0]), np.zeros(6)])
    a_local = cm_free.platform_acceleration(q, np.zeros(18), qdd, np.zeros(6))
    b = cm_free.momentum_blocks(q)
    a_world = np.concatenate(
        [cm_free.platform_rotation(q) @ a_local[:3], cm_free.platform_rotation(q) @ a_local[3:]]
    )
    np.testing.assert_allclose(b.M_p @ a_world, -b.M_pr1 @ qdd[:6], atol=1e-9)


# --------------------------------------------------------------------------- input checks


def test_integrate_keeps_a_unit_quaternion(cm):
    q, v = next(_random_states(cm, 1))
    q_next = cm.integrate(q, v * 0.5)
    assert np.linalg.norm(q_next[3:7]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(q_next[7:], q[7:] + 0.5 * v[6:], atol=1e-12)
    np.testing.assert_allclose(cm.integrate(q, np.zeros(18)), q, atol=1e-15)


def test_neutral_q_normalises_and_orders(cm):
    q = cm.neutral_q([1, 2, 3, 4, 5, 6], [7, 8, 9, 10, 11, 12], (0.1, 0.2, 0.3), (0, 0, 2.0, 0))
    np.testing.assert_array_equal(q[:7], [0.1, 0.2, 0.3, 0, 0, 1.0, 0])
    np.testing.assert_array_equal(q[7:], np.arange(1, 13))
    with pytest.raises(DynamicsError, match="zero quaternion"):
        cm.neutral_q(np.zeros(6), np.zeros(6), platform_quat_xyzw=(0, 0, 0, 0))


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(18),
        np.full(19, np.nan),
        "not numbers",
        np.concatenate([np.zeros(3), [0, 0, 0, 2.0], np.zeros(12)]),  # quaternion not unit
        np.concatenate([np.zeros(3), [0, 0, 0, 1.0], np.zeros(11), [np.inf]]),
        np.concatenate([np.zeros(3), [0, 0, 0, 1.0], [np.inf, -np.inf], np.zeros(10)]),
        np.concatenate([[np.nan], np.zeros(2), [0, 0, 0, 1.0], np.zeros(12)]),
    ],
)
def test_bad_configurations_are_typed_errors(cm, bad):
    v = np.zeros(18)
    for call in (
        lambda: cm.momentum_blocks(bad),
        lambda: cm.constrained_blocks(bad),
        lambda: cm.total_momentum(bad, v),
        lambda: cm.platform_acceleration(bad, v, np.zeros(12), np.zeros(6)),
        lambda: cm.frame_pose(bad, "platform"),
        lambda: cm.integrate(bad, v),
    ):
        with pytest.raises(DynamicsError):
            call()


def test_bad_velocities_and_wrenches_are_typed_errors(cm):
    q = cm.neutral_q(np.zeros(6), np.zeros(6))
    with pytest.raises(DynamicsError, match="qdd_arms"):
        cm.platform_acceleration(q, np.zeros(18), np.zeros(6), np.zeros(6))
    with pytest.raises(DynamicsError, match="wrench"):
        cm.platform_acceleration(q, np.zeros(18), np.zeros(12), [0, 0, np.nan, 0, 0, 0])
    with pytest.raises(DynamicsError, match="v:"):
        cm.total_momentum(q, np.zeros(17))
