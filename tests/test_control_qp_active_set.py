"""The QP's active-set shortcut returns the interior point method's optimum, cycle after cycle."""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
import pytest

from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.feedforward import MomentumQp
from rsi_controller.control.limits import CycleBounds, LimitArrays, velocity_bounds
from rsi_controller.dynamics import CellModel
from rsi_controller.task_file import load_task

CELL = load_cell(default_cell_path())
VARIANTS = ("full", "decoupled", "3joint")
#: How close to the tightly converged reference (rad/s): the shortcuts' rounding, and the
#: controller's own Clarabel at its default tolerances.
SHORTCUT_ATOL = 1e-7
CLARABEL_ATOL = 2e-4


def reference_qp(variant: str, slack_weight: float, rotation_weight: float) -> MomentumQp:
    """Clarabel every cycle, converged far tighter than its defaults (the shortcut is exact)."""
    qp = MomentumQp(variant, slack_weight, rotation_weight, closed_form_first=False)  # type: ignore[arg-type]
    s = qp._settings
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-12
    s.tol_ktratio = 1e-11
    s.max_iter = 500
    s.iterative_refinement_enable = True
    qp._solver = qp._new_solver()
    return qp


def searched(qp: MomentumQp) -> collections.Counter[str]:
    """Counts, on ``qp``'s active-set solver, how often its search ran and found the optimum."""
    counts: collections.Counter[str] = collections.Counter()
    active = qp._active
    search = active._search

    def counted(budget: int):  # type: ignore[no-untyped-def]
        found = search(budget)
        counts["ran"] += 1
        counts["found"] += found is not None
        return found

    active._search = counted  # type: ignore[method-assign]
    return counts


def scaled_slave_limits(fraction: float, variant: str = "decoupled"):  # type: ignore[no-untyped-def]
    sl = CELL.limits.slave
    slave = dataclasses.replace(
        sl,
        velocity=tuple(v * fraction for v in sl.velocity),
        acceleration=tuple(a * fraction for a in sl.acceleration),
    )
    return dataclasses.replace(
        CELL,
        controller=dataclasses.replace(CELL.controller, mode="ff+fb", variant=variant),
        limits=dataclasses.replace(CELL.limits, slave=slave),
    )


@pytest.fixture(scope="module")
def model() -> CellModel:
    return CellModel(CELL.model)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("fraction", [0.02, 0.1])
def test_the_compensator_along_the_task_with_binding_bounds_matches_clarabel(
    model, fraction, variant
):
    cell = scaled_slave_limits(fraction, variant)
    ctl = cell.controller
    comp = Compensator(cell, model)
    ref = reference_qp(ctl.variant, ctl.slack_weight, ctl.rotation_weight)
    plain = MomentumQp(ctl.variant, ctl.slack_weight, ctl.rotation_weight, closed_form_first=False)
    task = load_task(cell.task.file, cell.task.rest_s, cell.limits.master)
    statuses: collections.Counter[str] = collections.Counter()
    solve = comp.qp.solve

    def compared(m_r2, m_pr2_rows, target, bounds, share=None):  # type: ignore[no-untyped-def]
        got = solve(m_r2, m_pr2_rows, target, bounds, share=share)
        want = ref.solve(m_r2, m_pr2_rows, target, bounds, share=share)
        if not want.ok:
            # Now and then the tight tolerances are out of Clarabel's reach (MaxIterations on
            # the huge slack weights): then its default tolerances, as the controller runs it.
            statuses["reference at default tolerances"] += 1
            want = plain.solve(m_r2, m_pr2_rows, target, bounds, share=share)
        statuses[got.status] += 1
        assert got.ok and want.ok, (got.status, want.status)
        # The shortcuts are exact to rounding; Clarabel at the controller's tolerances (no
        # iterative refinement) is off by up to ~5e-5 rad/s on these problems, and so is the
        # reference where it only reached reduced accuracy ("AlmostSolved").
        exact = got.status in ("ActiveSet", "ClosedForm") and want.status == "Solved"
        atol = SHORTCUT_ATOL if exact else CLARABEL_ATOL
        np.testing.assert_allclose(got.qd, want.qd, atol=atol, rtol=0)
        scale = 1.0 + float(np.abs(target).max())
        np.testing.assert_allclose(got.unmet, want.unmet, atol=10 * atol * scale, rtol=0)
        return got

    comp.qp.solve = compared  # type: ignore[method-assign]
    search = searched(comp.qp)
    dt = cell.slave.cycle_s
    q, qd = np.array(cell.slave.start_pose), np.zeros(6)
    comp.reset(q)
    for k in range(1000):
        q_m, qd_m, _ = task.sample(task.rest_s + k * dt)
        cmd = comp.step(
            SlaveInputs(q_master=q_m, qd_master=qd_m, q_slave=q, qd_slave_prev=qd, platform=None),
            dt,
        )
        q, qd = q + cmd.increment, cmd.qd
    # The shortcut carries the binding cycles (else this test would compare Clarabel to itself),
    # also where the saturated slave alternates between active sets from cycle to cycle.
    assert statuses["reference at default tolerances"] < 10, statuses
    binding = (
        sum(statuses.values())
        - statuses["ClosedForm"]
        - statuses["reference at default tolerances"]
    )
    assert binding > 200, statuses
    # Where the remembered sets miss, the search finds the optimum; Clarabel gets only the
    # cycles it gave up on (every one of them searched first).
    clarabel = statuses["Solved"] + statuses["AlmostSolved"]
    assert search["found"] > 0, (statuses, search)
    assert clarabel == search["ran"] - search["found"], (statuses, search)
    assert clarabel < 0.03 * binding, (statuses, search)


@pytest.mark.parametrize("variant", VARIANTS)
def test_random_bounded_problems_match_clarabel(variant):
    rng = np.random.default_rng(11)
    slave = LimitArrays.from_limits(CELL.limits.slave)
    qp = MomentumQp(variant, 1e4, 0.01)  # type: ignore[arg-type]
    ref = reference_qp(variant, 1e4, 0.01)
    statuses: collections.Counter[str] = collections.Counter()
    x = rng.normal(size=(6, 6))
    inertia = x @ x.T + 0.5 * np.eye(6)
    coupling = rng.normal(size=(3, 6)) * 20.0
    for _ in range(300):
        # A slowly drifting problem, as from cycle to cycle, with now and then a jump.
        if rng.random() < 0.1:
            x = rng.normal(size=(6, 6))
            inertia = x @ x.T + 0.5 * np.eye(6)
            coupling = rng.normal(size=(3, 6)) * 20.0
        inertia = inertia + 0.01 * np.diag(rng.random(6))
        coupling = coupling + 0.1 * rng.normal(size=(3, 6))
        q = rng.uniform(slave.lower, slave.upper)
        qd_prev = rng.uniform(-1, 1, 6) * slave.velocity * rng.uniform(0, 1.2)
        bounds = velocity_bounds(q, qd_prev, slave, 0.012)
        target = rng.normal(size=3) * rng.choice([0.1, 5.0, 50.0, 500.0])
        got = qp.solve(inertia, coupling, target, bounds)
        want = ref.solve(inertia, coupling, target, bounds)
        statuses[got.status] += 1
        assert got.ok and want.ok
        atol = SHORTCUT_ATOL if got.status in ("ActiveSet", "ClosedForm") else CLARABEL_ATOL
        np.testing.assert_allclose(got.qd, want.qd, atol=atol * (1 + np.abs(want.qd).max()))
    assert statuses["ActiveSet"] > 0, statuses


def random_binding_problem(
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, CycleBounds]:
    """A QP with tight boxes and a target far beyond them: several bounds bind, rows go unmet."""
    x = rng.normal(size=(6, 6))
    inertia = x @ x.T + 0.5 * np.eye(6)
    coupling = rng.normal(size=(3, 6)) * 20.0
    centre = rng.uniform(-0.05, 0.05, 6)
    half = rng.uniform(0.005, 0.05, 6)
    target = rng.normal(size=3) * rng.choice([1.0, 5.0, 20.0])
    return inertia, coupling, target, box(centre - half, centre + half)


def nearby(
    rng: np.random.Generator, problem: tuple[np.ndarray, np.ndarray, np.ndarray, CycleBounds]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, CycleBounds]:
    """The problem a little changed, as from one cycle to the next in a sudden move: another
    target and boxes moved by a fraction of their width, the model nearly the same."""
    inertia, coupling, target, bounds = problem
    shift = 0.3 * (bounds.upper - bounds.lower) * rng.uniform(-1, 1, 6)
    return (
        inertia + 0.01 * np.diag(rng.random(6)),
        coupling + 0.2 * rng.normal(size=(3, 6)),
        target + 0.5 * np.abs(target).max() * rng.normal(size=3),
        box(bounds.lower + shift, bounds.upper + shift),
    )


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_search_finds_the_optimum_the_remembered_sets_miss(variant):
    # Each problem follows a nearby one: the remembered set is that one's, and where it is
    # not this one's, the search from it (not Clarabel) finds the optimum, to the tight
    # reference's rounding.
    rng = np.random.default_rng(23)
    ref = reference_qp(variant, 1e4, 0.01)
    qp = MomentumQp(variant, 1e4, 0.01)  # type: ignore[arg-type]
    search = searched(qp)
    statuses: collections.Counter[str] = collections.Counter()
    ran = found = 0
    for _ in range(300):
        problem = random_binding_problem(rng)
        qp.solve(*nearby(rng, problem))
        before = search.copy()
        got, want = qp.solve(*problem), ref.solve(*problem)
        ran += search["ran"] - before["ran"]
        found += search["found"] - before["found"]
        statuses[got.status] += 1
        assert got.ok and want.ok, (got.status, want.status)
        exact = got.status in ("ActiveSet", "ClosedForm") and want.status == "Solved"
        atol = (SHORTCUT_ATOL if exact else CLARABEL_ATOL) * (1 + np.abs(want.qd).max())
        np.testing.assert_allclose(got.qd, want.qd, atol=atol, rtol=0)
    assert ran > 50, (statuses, ran, found)
    assert found > 0.5 * ran, (statuses, ran, found)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("case", ["ties", "dependent rows", "zero row"])
def test_the_search_on_degenerate_problems_is_exact_or_leaves_them_to_clarabel(variant, case):
    # Ties: the target reachable exactly at a corner of the box, with some joints held at a
    # point, so met rows and bounds at their edges coincide.  Dependent rows: the coupling's
    # rows rank deficient (two rows alike, or one zero), so some sets' solves are singular.
    # What the shortcuts accept is the tight reference's optimum; the rest is Clarabel's own
    # answer (at its default tolerances, which a zero row makes coarse).
    rng = np.random.default_rng(31)
    ref = reference_qp(variant, 1e4, 0.01)
    plain = MomentumQp(variant, 1e4, 0.01, closed_form_first=False)  # type: ignore[arg-type]
    qp = MomentumQp(variant, 1e4, 0.01)  # type: ignore[arg-type]
    search = searched(qp)
    statuses: collections.Counter[str] = collections.Counter()
    for _ in range(100):
        inertia, coupling, target, bounds = random_binding_problem(rng)
        if case == "ties":
            lower, upper = bounds.lower.copy(), bounds.upper.copy()
            held = rng.random(6) < 0.3
            upper[held] = lower[held]
            corner = np.where(rng.random(6) < 0.5, lower, upper)
            bounds = box(lower, upper)
            target = coupling @ (qp.selection @ np.linalg.pinv(qp.selection) @ corner)
        elif case == "dependent rows":
            coupling[2] = coupling[1] * rng.choice([-1.0, 0.5, 2.0])
        else:
            coupling[rng.integers(3)] = 0.0
        problem = (inertia, coupling, target, bounds)
        qp.solve(*nearby(rng, problem))
        got = qp.solve(*problem)
        statuses[got.status] += 1
        assert got.ok, got.status
        if got.status in ("ActiveSet", "ClosedForm"):
            want = ref.solve(*problem)
            exact = want.status == "Solved"
            if not want.ok:
                want = plain.solve(*problem)
            atol = (SHORTCUT_ATOL if exact else CLARABEL_ATOL) * (1 + np.abs(want.qd).max())
            np.testing.assert_allclose(got.qd, want.qd, atol=atol, rtol=0)
        else:
            np.testing.assert_allclose(got.qd, plain.solve(*problem).qd, atol=1e-12, rtol=0)
    assert search["ran"] > 0 and statuses["ActiveSet"] > 0, (statuses, search)


def _seeded(variant: str) -> tuple[MomentumQp, np.ndarray, np.ndarray, np.ndarray, CycleBounds]:
    """A QP whose last cycle had a binding bound (so the shortcut tries that active set first)
    and that cycle's data."""
    rng = np.random.default_rng(5)
    x = rng.normal(size=(6, 6))
    inertia = x @ x.T + 0.5 * np.eye(6)
    coupling = rng.normal(size=(3, 6)) * 20.0
    target = np.array([30.0, -20.0, 5.0])  # beyond the box below: bounds bind
    bounds = box(-0.05, 0.05)
    qp = MomentumQp(variant, 1e4, 0.01)  # type: ignore[arg-type]
    assert qp.solve(inertia, coupling, target, bounds).active_bounds
    assert qp.solve(inertia, coupling, target, bounds).status == "ActiveSet"
    return qp, inertia, coupling, target, bounds


def box(lo: float | np.ndarray, hi: float | np.ndarray) -> CycleBounds:
    lower = np.broadcast_to(np.asarray(lo, dtype=float), (6,)).copy()
    upper = np.broadcast_to(np.asarray(hi, dtype=float), (6,)).copy()
    flags = np.zeros(6, dtype=bool)
    return CycleBounds(lower, upper, flags, flags, flags)


@pytest.mark.parametrize("variant", VARIANTS)
def test_an_empty_interval_is_never_accepted_by_the_shortcut(variant):
    # A joint whose interval is empty (lower above upper) makes the QP infeasible: Clarabel says
    # so and the compensator falls back; the remembered active set (that joint at one edge)
    # must not turn it into a "solution" that breaks the other edge.
    qp, inertia, coupling, target, bounds = _seeded(variant)
    j = int(qp.solve(inertia, coupling, target, bounds).active_bounds[0])
    lower, upper = bounds.lower.copy(), bounds.upper.copy()
    lower[j], upper[j] = 0.02, 0.01
    empty = CycleBounds(lower, upper, bounds.position_lower, bounds.position_upper, bounds.conflict)
    got = qp.solve(inertia, coupling, target, empty)
    want = reference_qp(variant, 1e4, 0.01).solve(inertia, coupling, target, empty)
    assert got.status != "ActiveSet"
    assert got.ok == want.ok
    if got.ok:
        assert lower[j] - 1e-7 <= got.qd[j] <= upper[j] + 1e-7


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_point_interval_and_a_non_finite_target(variant):
    qp, inertia, coupling, target, bounds = _seeded(variant)
    ref = reference_qp(variant, 1e4, 0.01)
    # A joint held at one rate (lower == upper): its multiplier may take either sign.
    lower, upper = bounds.lower.copy(), bounds.upper.copy()
    lower[0] = upper[0] = 0.03
    point = CycleBounds(lower, upper, bounds.position_lower, bounds.position_upper, bounds.conflict)
    got, want = (
        qp.solve(inertia, coupling, target, point),
        ref.solve(inertia, coupling, target, point),
    )
    assert got.ok and want.ok
    atol = SHORTCUT_ATOL if got.status in ("ActiveSet", "ClosedForm") else CLARABEL_ATOL
    np.testing.assert_allclose(got.qd, want.qd, atol=atol * (1 + np.abs(want.qd).max()))
    bad = qp.solve(inertia, coupling, np.array([np.nan, 0.0, 0.0]), bounds)
    assert not bad.ok and bad.status != "ActiveSet"


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("where", ["inertia", "coupling"])
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_a_non_finite_model_is_never_accepted_by_the_shortcut(variant, bad, where):
    qp, inertia, coupling, target, bounds = _seeded(variant)
    inertia, coupling = inertia.copy(), coupling.copy()
    (inertia if where == "inertia" else coupling)[1, 2] = bad
    got = qp.solve(inertia, coupling, target, bounds)
    assert got.status != "ActiveSet"
    assert not got.ok or math.isfinite(float(got.qd @ got.qd))


def test_the_shortcut_off_leaves_the_binding_cycles_to_clarabel():
    qp, inertia, coupling, target, bounds = _seeded("decoupled")
    qp.active_set = False
    assert qp.solve(inertia, coupling, target, bounds).status == "Solved"
