"""The feedforward QP (Eq. 10-16, 18-19) and the per-cycle joint boxes, against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.control.feedforward import (
    MomentumQp,
    full_solution,
    min_energy_solution,
    selection_matrix,
)
from rsi_controller.control.limits import (
    CycleBounds,
    LimitArrays,
    braking_speed,
    check_command,
    clip_increment,
    clip_velocity,
    finalize_velocity,
    velocity_bounds,
)

VARIANTS = ("full", "decoupled", "3joint")
CELL = load_cell(default_cell_path())
SLAVE = LimitArrays.from_limits(CELL.limits.slave)
DT = 0.012


def random_problem(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An SPD slave inertia, a full-rank 3 x 6 coupling and a momentum target of realistic size."""
    x = rng.normal(size=(6, 6))
    inertia = x @ x.T + 0.5 * np.eye(6)
    coupling = rng.normal(size=(3, 6)) * 20.0
    target = rng.normal(size=3) * 5.0
    return inertia, coupling, target


def box(lo: float | np.ndarray, hi: float | np.ndarray) -> CycleBounds:
    lower = np.broadcast_to(np.asarray(lo, float), (6,)).copy()
    upper = np.broadcast_to(np.asarray(hi, float), (6,)).copy()
    no = np.zeros(6, dtype=bool)
    return CycleBounds(lower=lower, upper=upper, position_lower=no, position_upper=no, conflict=no)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("closed_form_first", [False, True])
def test_matches_the_kkt_closed_form_when_no_bound_is_active(variant, closed_form_first):
    rng = np.random.default_rng(7)
    qp = MomentumQp(variant, 1e6, 0.01, closed_form_first=closed_form_first)
    s = selection_matrix(variant)
    for _ in range(5):
        inertia, coupling, target = random_problem(rng)
        expected = s @ min_energy_solution(coupling @ s, s.T @ inertia @ s, target)
        result = qp.solve(inertia, coupling, target, box(-1e3, 1e3))
        assert result.ok, result.status
        assert result.status == ("ClosedForm" if closed_form_first else "Solved")
        np.testing.assert_allclose(result.qd, expected, rtol=1e-6, atol=1e-8)
        assert np.max(np.abs(result.unmet)) < 1e-7 * (1 + np.max(np.abs(target)))
        assert result.active_bounds == ()


def test_unbounded_full_variant_is_the_weighted_least_norm_solution_of_eq9():
    rng = np.random.default_rng(3)
    _, coupling, target = random_problem(rng)
    # With H = I the KKT point is the least-norm solution (pseudo-inverse).
    np.testing.assert_allclose(
        min_energy_solution(coupling, np.eye(6), target),
        np.linalg.pinv(coupling) @ target,
        rtol=1e-10,
        atol=1e-12,
    )


def test_eq8_cancels_all_six_momentum_components():
    rng = np.random.default_rng(5)
    m_pr1 = rng.normal(size=(6, 6))
    m_pr2 = rng.normal(size=(6, 6)) + 3 * np.eye(6)
    qd1 = rng.normal(size=6)
    qd2 = full_solution(m_pr1, m_pr2, qd1)
    np.testing.assert_allclose(m_pr1 @ qd1 + m_pr2 @ qd2, 0.0, atol=1e-12)


@pytest.mark.parametrize("variant", ["full", "decoupled"])
def test_equality_met_exactly_when_a_bound_binds_but_cancellation_is_still_possible(variant):
    rng = np.random.default_rng(11)
    qp = MomentumQp(variant, 1e6, 0.01, closed_form_first=True)
    s = selection_matrix(variant)
    inertia, coupling, target = random_problem(rng)
    free = s @ min_energy_solution(coupling @ s, s.T @ inertia @ s, target)
    j = int(np.argmax(np.abs(free[[0, 1, 2]])))  # a joint every variant moves
    lo = np.full(6, -1e3)
    hi = np.full(6, 1e3)
    if free[j] > 0:
        hi[j] = 0.5 * free[j]
    else:
        lo[j] = 0.5 * free[j]
    result = qp.solve(inertia, coupling, target, box(lo, hi))
    # A bound binds: the active-set shortcut or the interior point method, not the closed form.
    assert result.ok and result.status in ("ActiveSet", "Solved")
    assert j in result.active_bounds
    assert lo[j] - 1e-7 <= result.qd[j] <= hi[j] + 1e-7
    # Still feasible (null space left): the L1 slack is exactly inactive.
    assert np.max(np.abs(result.unmet)) < 1e-6


def test_slack_only_when_infeasible_and_translation_first():
    """Decoupled: joint 6 alone carries yaw; a tight joint 6 box makes yaw (only) infeasible."""
    rng = np.random.default_rng(2)
    inertia, coupling, _ = random_problem(rng)
    s = selection_matrix("decoupled")
    coupling[0:2, 3:] = 0.0  # joint 6 vertical: no x/y momentum from the wrist (Eq. 18)
    coupling[2, 0:5] = 0.0  # yaw from joint 6 only, so a tight joint 6 box starves yaw alone
    target = np.array([2.0, -1.0, 50.0])
    lo = np.full(6, -10.0)
    hi = np.full(6, 10.0)
    lo[5], hi[5] = -0.01, 0.01
    qp = MomentumQp("decoupled", 1e6, 0.01)
    result = qp.solve(inertia, coupling, target, box(lo, hi))
    assert result.ok
    # Prove the equality infeasible in the box with an LP (min 0 s.t. B z = t, box).
    b = coupling @ s
    rows = np.flatnonzero(np.any(s != 0, axis=1))
    a_ub = np.vstack([s[rows], -s[rows]])
    b_ub = np.concatenate([hi[rows], -lo[rows]])
    lp = linprog(np.zeros(4), A_ub=a_ub, b_ub=b_ub, A_eq=b, b_eq=target, bounds=[(None, None)] * 4)
    assert lp.status == 2  # infeasible
    assert abs(result.unmet[2]) > 1.0  # yaw is left unmet ...
    assert np.max(np.abs(result.unmet[:2])) < 1e-6  # ... translation is not
    assert abs(result.qd[5]) == pytest.approx(0.01, rel=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
def test_structure_of_each_variant(variant):
    rng = np.random.default_rng(4)
    qp = MomentumQp(variant, 1e6, 0.01)
    for bounds in (box(-1e3, 1e3), box(-0.05, 0.05)):
        inertia, coupling, target = random_problem(rng)
        qd = qp.solve(inertia, coupling, target, bounds).qd
        if variant == "decoupled":
            assert qd[3] == 0.0
            assert qd[4] == pytest.approx(-(qd[1] + qd[2]), abs=1e-15)
        if variant == "3joint":
            assert np.all(qd[3:] == 0.0)


def test_solver_is_updated_not_rebuilt():
    qp = MomentumQp("decoupled", 1e6, 0.01, closed_form_first=False)
    solver = qp._solver
    rng = np.random.default_rng(9)
    for _ in range(3):
        inertia, coupling, target = random_problem(rng)
        assert qp.solve(inertia, coupling, target, box(-1, 1)).ok
    assert qp._solver is solver
    assert solver.is_data_update_allowed()


finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    variant=st.sampled_from(VARIANTS),
    qd_scale=st.floats(0.0, 1.2),
    target_scale=st.floats(0.0, 200.0),
)
def test_bounds_never_violated_on_random_states(seed, variant, qd_scale, target_scale):
    rng = np.random.default_rng(seed)
    inertia, coupling, target = random_problem(rng)
    q = rng.uniform(SLAVE.lower, SLAVE.upper)
    qd_prev = rng.uniform(-1, 1, 6) * SLAVE.velocity * qd_scale
    bounds = velocity_bounds(q, qd_prev, SLAVE, DT)
    qp = _qp(variant)
    result = qp.solve(inertia, coupling, target * target_scale / 5.0, bounds)
    assert result.ok, result.status
    assert np.all(np.isfinite(result.qd))
    moved = qp.bounded_joints
    if variant == "decoupled":
        moved = moved[moved != 4]  # joint 5 may be widened when its box cannot meet 2+3
    tol = 1e-6 * (1 + np.abs(bounds.lower[moved]) + np.abs(bounds.upper[moved]))
    assert np.all(result.qd[moved] >= bounds.lower[moved] - tol)
    assert np.all(result.qd[moved] <= bounds.upper[moved] + tol)


_QPS: dict[str, MomentumQp] = {}


def _qp(variant: str) -> MomentumQp:
    if variant not in _QPS:
        _QPS[variant] = MomentumQp(variant, 1e6, 0.01)  # type: ignore[arg-type]
    return _QPS[variant]


# ----------------------------------------------------------------------------- limits


@settings(max_examples=200, deadline=None)
@given(q_frac=st.floats(-0.2, 1.2), qd_frac=st.floats(-1.5, 1.5), joint=st.integers(0, 5))
def test_velocity_interval_is_never_empty_and_respects_the_kinematic_box(q_frac, qd_frac, joint):
    q = (SLAVE.lower + SLAVE.upper) / 2
    q[joint] = SLAVE.lower[joint] + q_frac * (SLAVE.upper[joint] - SLAVE.lower[joint])
    qd_prev = np.zeros(6)
    qd_prev[joint] = qd_frac * SLAVE.velocity[joint]
    b = velocity_bounds(q, qd_prev, SLAVE, DT)
    assert np.all(b.lower <= b.upper)
    dv = SLAVE.acceleration * DT
    assert np.all(b.lower >= qd_prev - dv - 1e-12) and np.all(b.upper <= qd_prev + dv + 1e-12)
    inside_box = np.abs(qd_prev) <= SLAVE.velocity - dv
    assert np.all(np.abs(b.lower[inside_box]) <= SLAVE.velocity[inside_box] + 1e-12)


def test_scalar_loop_matches_the_vectorised_braking_speed():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.uniform(SLAVE.lower + 1e-3, SLAVE.upper - 1e-3)
        b = velocity_bounds(q, np.zeros(6), SLAVE, DT)
        pos_hi = braking_speed(SLAVE.upper - q, SLAVE.acceleration, DT)
        pos_lo = -braking_speed(q - SLAVE.lower, SLAVE.acceleration, DT)
        dv = SLAVE.acceleration * DT
        v_max = np.minimum(SLAVE.velocity, SLAVE.increment_cap / DT)
        np.testing.assert_allclose(b.upper, np.minimum(np.minimum(v_max, dv), pos_hi), rtol=1e-12)
        np.testing.assert_allclose(b.lower, np.maximum(np.maximum(-v_max, -dv), pos_lo), rtol=1e-12)


def test_the_scalar_finalize_is_the_vectorised_clips():
    """finalize_velocity's one loop is clip_velocity, then clip_increment, to the last bit."""
    rng = np.random.default_rng(4)
    odd = [np.nan, np.inf, -np.inf, 0.0, -0.0]
    for k in range(2000):
        q = rng.uniform(SLAVE.lower - 0.1, SLAVE.upper + 0.1)
        qd_prev = rng.uniform(-1.2, 1.2, 6) * SLAVE.velocity * rng.choice([0.01, 1.0])
        bounds = velocity_bounds(q, qd_prev, SLAVE, DT)
        want = rng.uniform(-2.0, 2.0, 6) * SLAVE.velocity * rng.choice([1e-3, 0.05, 1.0])
        want[k % 6] = odd[k % 5] if k % 3 == 0 else bounds.upper[k % 6]  # edges and junk
        qd, inc, change = finalize_velocity(want, bounds, SLAVE, DT)
        clipped = clip_velocity(want, bounds)
        want_inc = clip_increment(clipped * DT, SLAVE)
        np.testing.assert_array_equal(inc, want_inc)
        np.testing.assert_array_equal(qd, want_inc / DT)
        finite = np.isfinite(want)
        expected = np.abs(want_inc / DT - np.where(finite, want, 0.0)).max()
        assert change == (math.inf if not finite.all() else expected)


def test_driving_at_the_upper_bound_brakes_before_the_position_limit():
    """Always asking for more than allowed: the joint stops at, never beyond, its limit."""
    for joint in range(6):
        q = (SLAVE.lower + SLAVE.upper) / 2
        qd = np.zeros(6)
        for _ in range(20000):
            b = velocity_bounds(q, qd, SLAVE, DT)
            inc = b.upper * DT
            assert check_command(q, inc, qd, SLAVE, DT) == []
            q = q + inc
            qd = inc / DT
            if qd[joint] == 0.0 and q[joint] > SLAVE.upper[joint] - 1e-3:
                break
        assert q[joint] <= SLAVE.upper[joint] + 1e-12
        assert q[joint] > SLAVE.upper[joint] - math.radians(0.5)


def test_check_command_names_each_violation():
    q = np.zeros(6)
    qd_prev = np.zeros(6)
    inc = np.zeros(6)
    inc[0] = SLAVE.increment_cap[0] * 2  # above the cap, the velocity and the acceleration
    problems = check_command(q, inc, qd_prev, SLAVE, DT)
    assert any("A1: increment" in p for p in problems)
    assert any("A1: velocity" in p for p in problems)
    assert any("A1: acceleration" in p for p in problems)
    q_edge = SLAVE.upper.copy()
    step = np.zeros(6)
    step[2] = 1e-4
    assert any("A3: position" in p for p in check_command(q_edge, step, step / DT, SLAVE, DT))
    assert check_command(q_edge, -step, -step / DT, SLAVE, DT) == []  # going back inside is fine
    assert check_command(q, np.full(6, np.nan), qd_prev, SLAVE, DT) == ["increment is not finite"]
