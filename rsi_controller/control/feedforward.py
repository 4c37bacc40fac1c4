"""Feedforward compensation: the slave velocity that cancels the master's momentum (paper III-B).

Notation (``rsi_controller.dynamics``): ``M_pr1``/``M_pr2`` map master/slave joint rates to the
momentum of the whole system about the platform origin in inertial axes (6 rows: linear, angular);
the primed matrices keep the constrained rows ``CONSTRAINED_ROWS`` = (x, y, rz) (Eq. 9).

* :func:`full_solution` - Eq. 8, all six rows, ``qd2 = -M_pr2^-1 M_pr1 qd1``.
* :func:`min_energy_solution` - Eq. 9/10/11 without bounds: the KKT closed form of
  ``min 1/2 z' H z  s.t.  B z = target`` (H = slave inertia in the variant's coordinates).  With
  ``H = I`` this is the least-norm least-squares solution of Eq. 9.
* :class:`MomentumQp` - Eq. 10-16 (and Eq. 18-19 for the decoupled variant) as a Clarabel QP
  that is built once per variant with a fixed sparsity pattern and updated every cycle.

Variants: the slave velocity is ``qd2 = S z`` with a fixed selection matrix ``S``
(:func:`selection_matrix`):

* ``full``: ``z`` = all six joint rates, ``S = I``;
* ``decoupled`` (Eq. 18-19): ``z = (qd1, qd2, qd3, qd6)``, joint 4 rate 0 and joint 5 rate
  ``-(qd2 + qd3)``, so joint 6 keeps the direction it starts with (vertical from the cell's start
  pose) and acts on the yaw row alone;
* ``3joint`` (section III-B.4, the paper's Fig. 5): ``z = (qd1, qd2, qd3)``, joints 4-6 at rest.

Most cycles of a feasible task bind no bound; then the QP's optimum is the closed-form KKT point
(checked for optimality: inside the box, multipliers below the slack weights) and the interior
point solve is skipped (``closed_form_first``, status ``ClosedForm``).  When a bound binds, the
active sets that were optimal in the last cycles (which bounds bind, which momentum rows are
left unmet and on which side) are tried next, then a dual active-set search from them, each
step one small equality-constrained KKT solve; what it returns is checked against the full
optimality conditions of the convex QP (``control/qp_active_set.py``, status ``ActiveSet``).  A point passing the check *is* the QP's
unique optimum (H is positive definite, the KKT conditions are sufficient), so this only saves
time; anything else goes to Clarabel, whose answer is remembered for the next cycle.
``MomentumQp.active_set = False`` leaves every such cycle to Clarabel (the benchmark's baseline);
``closed_form_first=False`` solves every cycle with Clarabel.

The QP keeps the momentum equality soft so it is feasible in every cycle.  Variables
``x = (z, s+, s-)`` with ``s+, s- >= 0``::

    min  1/2 z' (S' M_r2 S) z  +  w' (s+ + s-)
    s.t. M_pr2' S z + s+ - s- = target           (Eq. 11 / 19; target = -M_pr1' qd1 [+ feedback])
         lower <= S z <= upper                   (Eq. 12-16 via limits.velocity_bounds)

``w = slack_weight * (1, 1, rotation_weight)``.  The penalty is the L1 norm of the unmet
momentum, an exact penalty: as long as ``w`` exceeds the equality's multipliers (slave kinetic
energy per unit momentum, O(1) in SI, against ``w`` ~ 1e4-1e6) the slack is exactly zero whenever
the equality can be met, and only then is any momentum left unmet.  When it cannot be met, the
low yaw weight makes the solver give up yaw momentum before translation ("translation first"):
a unit of unmet translation costs as much as ``1 / rotation_weight`` units of unmet yaw.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sparse
from numpy.typing import ArrayLike, NDArray

from rsi_controller.config import Variant
from rsi_controller.control.limits import CycleBounds
from rsi_controller.control.qp_active_set import ActiveSetSolver, small_solve

FloatArray = NDArray[np.float64]

#: Clarabel statuses whose solution is used; anything else -> the caller's fallback.
ACCEPTED_STATUSES = frozenset({"Solved", "AlmostSolved", "ClosedForm", "ActiveSet"})
#: A joint counts as "at a bound" within this distance of it (rad/s).
ACTIVE_BOUND_TOL = 1e-6


def selection_matrix(variant: Variant) -> FloatArray:
    """The fixed 6 x n map from the variant's variables ``z`` to the six slave joint rates."""
    if variant == "full":
        return np.eye(6)
    if variant == "3joint":
        s = np.zeros((6, 3))
        s[0, 0] = s[1, 1] = s[2, 2] = 1.0
        return s
    if variant == "decoupled":
        s = np.zeros((6, 4))
        s[0, 0] = s[1, 1] = s[2, 2] = 1.0
        s[4, 1] = s[4, 2] = -1.0  # Eq. 18: joint 5 turns back what joints 2 and 3 tilt
        s[5, 3] = 1.0
        return s
    raise ValueError(f"unknown variant {variant!r}; expected 'decoupled', '3joint' or 'full'")


def full_solution(m_pr1: ArrayLike, m_pr2: ArrayLike, qd_master: ArrayLike) -> FloatArray:
    """Eq. 8: the slave rates that cancel all six momentum components (M_pr2 must be regular)."""
    return np.asarray(
        np.linalg.solve(
            np.asarray(m_pr2, float), -np.asarray(m_pr1, float) @ np.asarray(qd_master, float)
        )
    )


def min_energy_solution(coupling: ArrayLike, inertia: ArrayLike, target: ArrayLike) -> FloatArray:
    """KKT closed form of ``min 1/2 z' H z  s.t.  B z = target`` (B full row rank, H SPD).

    ``z = H^-1 B' (B H^-1 B')^-1 target``.  With the slave inertia as ``H`` and
    ``target = -M_pr1' qd1`` this is the unbounded optimum of Eq. 10-11; the QP must return it
    whenever no bound is active.
    """
    b = np.asarray(coupling, float)
    h = np.asarray(inertia, float)
    h_inv_bt = np.linalg.solve(h, b.T)
    return np.asarray(h_inv_bt @ np.linalg.solve(b @ h_inv_bt, np.asarray(target, float)))


def constrained_least_squares(m_pr2_rows: ArrayLike, target: ArrayLike) -> FloatArray:
    """Eq. 9 as printed: the least-norm joint rates meeting ``M_pr2' qd2 = target`` (all joints)."""
    return np.asarray(
        np.linalg.lstsq(np.asarray(m_pr2_rows, float), np.asarray(target, float), rcond=None)[0]
    )


@dataclass(frozen=True)
class QpResult:
    """One solve: the slave rates and what the solver said about them."""

    qd: FloatArray  # (6,) slave joint rates, rad/s (S z)
    ok: bool  # the solution is usable (accepted status, finite)
    status: str
    unmet: FloatArray  # (3,) target - M_pr2' qd: momentum left uncancelled (x, y, rz)
    iterations: int
    solve_time_s: float  # update + solve, wall clock (diagnostics only)
    active_bounds: tuple[int, ...]  # joints (0-based) at their velocity interval's edge
    share_qd: FloatArray | None = None  # unbounded rates of the requested share of the target


class MomentumQp:
    """The Eq. 10-16 QP for one variant: one Clarabel solver, built once, updated per cycle.

    The sparsity pattern is fixed at construction: the inertia block is dense upper triangular,
    the coupling block dense 3 x n (explicit zeros kept), the bound rows are the nonzero rows of
    ``S``.  Each :meth:`solve` writes new values into preallocated arrays and calls Clarabel's
    data update (presolve off, so the pattern Clarabel keeps is the one given here).
    """

    # What carries from one solve to the next (control/carry.py): the active sets recent
    # cycles found optimal, in ``_active``.  The buffers are refilled before each use, and a
    # Clarabel solve starts from the data it is given (no warm start).
    STEP_STATE: tuple[str, ...] = ("_active",)
    NOT_STEP_STATE = (
        "active_set",
        "_bounded_set",
        "variant",
        "closed_form_first",
        "selection",
        "n",
        "slack_weights",
        "_slack_weight_list",
        "bounded_joints",
        "_joint5_slot",
        "_nx",
        "_p_rows",
        "_p_cols",
        "_a_template",
        "_a_data",
        "_a_eq_pos",
        "_b_flat_idx",
        "_a_rows",
        "_a_cols",
        "_n_rows",
        "_q",
        "_b",
        "_nb",
        "_cones",
        "_settings",
        "_p_data",
        "_solver",
        "_h",
        "_coupling",
        "_kkt",
        "_kkt_rhs",
        "_kkt_rhs2",
    )

    def __init__(
        self,
        variant: Variant,
        slack_weight: float,
        rotation_weight: float,
        *,
        max_iter: int = 50,
        closed_form_first: bool = True,
    ) -> None:
        if not (slack_weight > 0 and rotation_weight > 0):
            raise ValueError("slack_weight and rotation_weight must be positive")
        self.variant: Variant = variant
        self.closed_form_first = closed_form_first
        self.selection = selection_matrix(variant)
        n = self.selection.shape[1]
        self.n = n
        self.slack_weights = slack_weight * np.array([1.0, 1.0, rotation_weight])
        self._slack_weight_list: list[float] = self.slack_weights.tolist()
        # Joints whose rate the variables move; the others are structurally zero.
        self.bounded_joints = np.flatnonzero(np.any(self.selection != 0.0, axis=1))
        self._bounded_set = frozenset(self.bounded_joints.tolist())
        nb = self.bounded_joints.size
        self._joint5_slot = (
            int(np.flatnonzero(self.bounded_joints == 4)[0]) if variant == "decoupled" else -1
        )
        nx = n + 6
        self._nx = nx
        # P: upper triangle of the z block, CSC order (column j holds rows 0..j).
        self._p_rows = np.array([i for j in range(n) for i in range(j + 1)], dtype=np.intp)
        self._p_cols = np.array([j for j in range(n) for _ in range(j + 1)], dtype=np.intp)
        # A: 3 equality rows, then 2 per bounded joint (upper, lower), then 6 slack signs.
        n_rows = 3 + 2 * nb + 6
        dense = np.zeros((n_rows, nx))
        mask = np.zeros((n_rows, nx), dtype=bool)
        mask[0:3, 0:n] = True
        for k in range(3):
            dense[k, n + k] = 1.0
            dense[k, n + 3 + k] = -1.0
            mask[k, n + k] = mask[k, n + 3 + k] = True
        for r, joint in enumerate(self.bounded_joints):
            row = self.selection[joint]
            dense[3 + 2 * r, 0:n] = row
            dense[3 + 2 * r + 1, 0:n] = -row
            mask[3 + 2 * r, 0:n] = row != 0.0
            mask[3 + 2 * r + 1, 0:n] = row != 0.0
        for k in range(6):
            dense[3 + 2 * nb + k, n + k] = -1.0
            mask[3 + 2 * nb + k, n + k] = True
        cols, rows = np.nonzero(mask.T)  # column-major = CSC order
        self._a_template = dense[rows, cols]
        self._a_data = self._a_template.copy()
        # Positions in A's data of the coupling block, and the matching flat index into B (3 x n).
        eq = (rows < 3) & (cols < n)
        eq_cols = cols[eq]
        self._a_eq_pos = np.flatnonzero(eq)
        self._b_flat_idx = rows[eq] * n + eq_cols
        self._a_rows, self._a_cols, self._n_rows = rows, cols, n_rows
        self._q = np.concatenate([np.zeros(n), self.slack_weights, self.slack_weights])
        self._b = np.zeros(n_rows)
        self._nb = nb
        self._cones = [clarabel.ZeroConeT(3), clarabel.NonnegativeConeT(2 * nb + 6)]
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        self._settings.presolve_enable = False
        self._settings.max_iter = max_iter
        # The KKT system is tiny and equilibrated: iterative refinement changed the solutions by
        # < 1e-8 N s here and cost a third of the solve time (benchmarks/bench_compensator.py).
        self._settings.iterative_refinement_enable = False
        # Start from a well-posed dummy problem (identity inertia, zero target, unit box).
        self._p_data = np.where(self._p_rows == self._p_cols, 1.0, 0.0)
        self._b[3 : 3 + 2 * nb] = 1.0
        self._solver = self._new_solver()
        #: Verified optimum from recent cycles' active sets when a bound binds (False: the
        #: interior point method decides every cycle the closed form does not).
        self.active_set = True
        self._active = ActiveSetSolver(
            self.selection[self.bounded_joints], self.slack_weights, self._joint5_slot
        )
        # This cycle's model, written once into the active set's KKT matrix and read from
        # there: the inertia H, the coupling B and the equality-only KKT [H B'; B 0].
        self._h = self._active.inertia
        self._coupling = self._active.coupling
        self._kkt = self._active.equality_kkt
        self._kkt_rhs = np.zeros(n + 3)
        self._kkt_rhs2 = np.zeros((n + 3, 2))

    def _new_solver(self) -> clarabel.DefaultSolver:
        """A Clarabel solver for the current data (used once; the benchmark times rebuilding)."""
        nx = self._nx
        # Explicit zeros stay in the pattern (scipy keeps them from COO input; Clarabel's
        # input_sparse_dropzeros is off), so later updates may fill any entry.
        p_matrix = sparse.csc_matrix(
            (self._p_data.copy(), (self._p_rows, self._p_cols)), shape=(nx, nx)
        )
        a_matrix = sparse.csc_matrix(
            (self._a_data.copy(), (self._a_rows, self._a_cols)), shape=(self._n_rows, nx)
        )
        return clarabel.DefaultSolver(
            p_matrix, self._q, a_matrix, self._b.copy(), self._cones, self._settings
        )

    def set_model(self, m_r2: FloatArray, m_pr2_rows: FloatArray) -> None:
        """This cycle's slave inertia and constrained coupling, in the variant's coordinates."""
        s = self.selection
        np.matmul(s.T, m_r2 @ s, out=self._h)
        np.matmul(m_pr2_rows, s, out=self._coupling)
        self._active.coupling_written()

    def min_energy(self, momentum: FloatArray) -> FloatArray:
        """Joint rates (6) carrying ``momentum`` with least kinetic energy, no bounds (after
        :meth:`set_model`): the variant's equivalent of ``M_pr2^-1`` in Eq. 28."""
        rhs = self._kkt_rhs
        rhs[self.n :] = momentum
        try:
            z = small_solve(self._kkt, rhs)[: self.n]
        except np.linalg.LinAlgError:
            return np.zeros(6)
        qd = self.selection @ z
        return qd if math.isfinite(sum(qd.tolist())) else np.zeros(6)

    def solve(
        self,
        m_r2: FloatArray,
        m_pr2_rows: FloatArray,
        target: FloatArray,
        bounds: CycleBounds,
        share: FloatArray | None = None,
    ) -> QpResult:
        """Slave rates for this cycle.  ``m_pr2_rows`` is the constrained 3 x 6 block.

        ``share``: a part of ``target`` whose unbounded joint rates are wanted too (the
        feedback's share, for diagnostics); returned as ``share_qd`` at little extra cost.
        """
        t0 = time.perf_counter()
        self.set_model(m_r2, m_pr2_rows)
        lower, upper = self._variable_box(bounds)
        if self.closed_form_first:
            active = self._active
            # The closed form is the active set "nothing binds": tried first unless another
            # active set was optimal in the last cycle.
            free_first = not self.active_set or active.recent() in (None, active.free)
            if free_first:
                shortcut = self._closed_form(target, lower, upper, t0, share)
                if shortcut is not None:
                    active.remember(active.free)
                    return shortcut
            if self.active_set:
                found = active.solve(target, lower, upper, skip_free=free_first)
                if found is not None:
                    active.remember(found[1])
                    return self._result(found[0], m_pr2_rows, target, bounds, t0, share)
        self._p_data[:] = self._h[self._p_rows, self._p_cols]
        self._a_data[self._a_eq_pos] = self._coupling.ravel()[self._b_flat_idx]
        nb = self._nb
        b = self._b
        b[0:3] = target
        b[3 : 3 + 2 * nb : 2] = upper
        b[4 : 4 + 2 * nb : 2] = -lower
        b[3 + 2 * nb :] = 0.0
        ok = True
        try:
            self._solver.update(P=self._p_data, A=self._a_data, b=b)
            solution = self._solver.solve()
            status = str(solution.status)
            x = np.asarray(solution.x, dtype=float)
            iterations = int(solution.iterations)
        except (ValueError, RuntimeError, TypeError) as exc:  # pragma: no cover - defensive
            status, x, iterations, ok = f"error: {exc}", np.zeros(self._nx), 0, False
        z = x[: self.n]
        if status not in ACCEPTED_STATUSES or z.shape != (self.n,) or not np.all(np.isfinite(z)):
            ok = False
            z = np.zeros(self.n)
        elif self.closed_form_first and self.active_set:
            self._active.remember(self._active.guess_of(z, self._coupling, target, lower, upper))
        return self._result(z, m_pr2_rows, target, bounds, t0, share, status, iterations, ok)

    def _result(
        self, z: FloatArray, m_pr2_rows: FloatArray, target: FloatArray, bounds: CycleBounds,
        t0: float, share: FloatArray | None, status: str = "ActiveSet", iterations: int = 0,
        ok: bool = True,
    ) -> QpResult:  # fmt: skip
        qd = self.selection @ z
        unmet = np.asarray(target, dtype=float) - m_pr2_rows @ qd
        # Six joints: a float loop, cheaper than numpy's per-call cost.
        active = tuple(
            j
            for j, (v, lo, hi) in enumerate(
                zip(qd.tolist(), bounds.lower.tolist(), bounds.upper.tolist(), strict=True)
            )
            if (v <= lo + ACTIVE_BOUND_TOL or v >= hi - ACTIVE_BOUND_TOL) and j in self._bounded_set
        )
        return QpResult(
            qd=qd,
            ok=ok,
            status=status,
            unmet=unmet,
            iterations=iterations,
            solve_time_s=time.perf_counter() - t0,
            active_bounds=active,
            share_qd=self.min_energy(share) if share is not None else None,
        )

    def _closed_form(
        self,
        target: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        t0: float,
        share: FloatArray | None,
    ) -> QpResult | None:
        """The QP's optimum without the interior point method, when no inequality binds.

        The KKT point of ``min 1/2 z'Hz s.t. Bz = target`` with zero slack is the QP's optimum
        exactly when it lies inside the velocity box and every equality multiplier is below its
        slack weight (then s+ = s- = 0 satisfies stationarity with non-negative multipliers).
        Both are checked here; otherwise None and Clarabel solves the bounded problem.
        """
        n = self.n
        if share is None:
            rhs = self._kkt_rhs
            rhs[n:] = target
        else:
            rhs = self._kkt_rhs2
            rhs[n:, 0] = target
            rhs[n:, 1] = share
        try:
            sol = small_solve(self._kkt, rhs)
        except np.linalg.LinAlgError:
            return None
        main = sol if share is None else sol[:, 0]
        z = main[:n]
        # [H B'; B 0] [z; m] = [0; t]  ->  H z = -B' m: m is minus the multiplier of B z = t.
        # (Plain float loops: a handful of entries, cheaper than numpy's per-call overhead.)
        multipliers = main[n:].tolist()
        if not math.isfinite(float(main @ main)) or any(
            abs(m) > w for m, w in zip(multipliers, self._slack_weight_list, strict=True)
        ):
            return None
        qd = self.selection @ z
        for rate, lo, hi in zip(
            qd[self.bounded_joints].tolist(), lower.tolist(), upper.tolist(), strict=True
        ):
            if rate < lo + ACTIVE_BOUND_TOL or rate > hi - ACTIVE_BOUND_TOL:
                return None
        unmet = target - self._coupling @ z
        share_qd = None if share is None else self.selection @ sol[:n, 1]
        return QpResult(
            qd=qd,
            ok=True,
            status="ClosedForm",
            unmet=unmet,
            iterations=0,
            solve_time_s=time.perf_counter() - t0,
            active_bounds=(),
            share_qd=share_qd,
        )

    def _variable_box(self, bounds: CycleBounds) -> tuple[FloatArray, FloatArray]:
        """Bounds of the bounded joints, made jointly satisfiable for the decoupled coupling."""
        idx = self.bounded_joints
        lower = bounds.lower[idx]
        upper = bounds.upper[idx]
        if self.variant == "decoupled":
            # Joint 5 moves as -(qd2 + qd3): its interval must meet what joints 2 and 3 can sum
            # to, else the QP would be infeasible.  Widen joint 5 to the nearest reachable value;
            # the compensator's final clip then keeps joint 5 inside its own box.
            k5 = self._joint5_slot
            reach_lo = -(bounds.upper[1] + bounds.upper[2])
            reach_hi = -(bounds.lower[1] + bounds.lower[2])
            if lower[k5] > reach_hi:
                lower[k5] = upper[k5] = reach_hi
            elif upper[k5] < reach_lo:
                lower[k5] = upper[k5] = reach_lo
        return lower, upper


__all__ = [
    "ACCEPTED_STATUSES",
    "MomentumQp",
    "QpResult",
    "Variant",
    "constrained_least_squares",
    "full_solution",
    "min_energy_solution",
    "selection_matrix",
]
