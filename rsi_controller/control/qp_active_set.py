"""The momentum QP's optimum from a guessed active set, accepted only when it passes the full
optimality conditions (``control/feedforward.py`` has the QP; Clarabel decides otherwise).

The QP of ``MomentumQp`` in the variant's variables ``z`` (H positive definite)::

    min 1/2 z' H z + sum_k w_k |t_k - b_k z|     s.t.  lower <= G z <= upper

is strictly convex, so its optimum is unique and the KKT conditions are sufficient.  An active
set says, per momentum row, whether it is met (``0``) or left unmet above (``+1``: ``t_k > b_k
z``) or below (``-1``), and per bound row whether it holds at its upper (``+1``) or lower (``-1``)
edge or is free (``0``).  For a guess, the optimum of the equality-constrained problem solves::

    H z + A_R' y = c,   A_R z = d_R,    c = sum over unmet rows of w_k sign_k b_k'

(``A_R`` = the met rows ``b_k`` and the active rows of ``G``, ``d_R`` their targets or edges).
Every guess costs one solve of that system (at most n + n rows).  The guess is the QP's optimum iff:
each met row's multiplier ``|y_k| <= w_k``; each active bound's multiplier pushes outwards
(``y >= 0`` at an upper edge, ``<= 0`` at a lower, either sign where the box is one point); each
unmet row's residual has its assumed sign; every bound holds, both edges of the active ones too.
The point is checked against the original data (its own rows and stationarity, to rounding), so
a badly conditioned solve is never accepted.  The allowance for rounding scales with the
solution: the unmet rows' pull (slack weight ~1e4-1e6 times the coupling) is many orders above
``H z``, and ``z`` comes out of that cancellation with errors of ~1e-9.

Guesses tried, cheapest first: the few active sets that were optimal in recent cycles, the
most recent first, but the one before it first right after a change (a saturated slave often
alternates between two: on the binding-bounds benchmark this order finds the optimum at the
first guess in 4 of 5 cycles instead of 7 of 10), then corrections of the most recent one and of
"nothing binds" where a check failed (primal-dual active set), a few times each.  Anything still
unverified returns None.

Decoupled variant: joint 5's row is ``-(e2 + e3)``; with joints 2, 3 and 5 all at edges the
three rows are dependent, so joint 5 is left out of the solve and checked on its own
(:meth:`ActiveSetSolver._implied_joint5_ok`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
#: (momentum rows, bound rows) signs: see the module docstring.
Guess = tuple[tuple[int, ...], tuple[int, ...]]

#: A row (bound, met momentum row, an unmet row's residual sign) may be off by this much (rad/s,
#: N s) on top of the rounding allowance, a multiplier be on the wrong side by this fraction of
#: the largest slack weight.  Well inside Clarabel's own tolerances (1e-8 relative): the
#: shortcut accepts only what Clarabel returns.
KKT_PRIMAL_TOL = 1e-9
KKT_DUAL_REL_TOL = 1e-9
#: Rounding allowance of the checks, in units of (KKT matrix size) x (solution size): a few
#: machine epsilons, what a backward stable solve of these <= 10 row systems leaves.
ROUNDING = 16 * float(np.finfo(float).eps)
#: Guesses evaluated per cycle before giving up (the remembered ones and corrections).
EVALUATIONS = 4
#: Active sets remembered from recent cycles (most recent first).
MEMORY = 4
#: Guesses whose index arrays are kept (a task visits a few dozen active sets).
LAYOUTS = 256


def small_solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a x = b`` by LAPACK's dgesv: the same LU as ``numpy.linalg.solve`` without its
    per-call checks (a fifth of the time on these 4-12 row systems).  Raises ``LinAlgError``
    for a singular ``a``."""
    _, _, x, info = lapack.dgesv(a, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"dgesv info {info}")
    return np.asarray(x)


@dataclass(frozen=True)
class _Layout:
    """What one guess's solve needs, in index arrays (built once per guess and kept)."""

    eq_rows: list[int]  # momentum rows met
    unmet: list[int]  # momentum rows left unmet
    act: list[int]  # bound rows in the solve (joint 5's left out when implied)
    implied: bool  # decoupled: joints 2, 3 and 5 at edges, joint 5's row implied
    too_many: bool  # more conditions than variables
    flat: IntArray  # the solve's submatrix of the full KKT matrix, as indices into its ravel
    rows_list: list[int]  # the solve's rows of A = [B; G]
    pick: IntArray  # their right-hand sides in [target, lower, upper]
    pull: FloatArray  # (3,) w_k sign_k of the unmet rows, 0 for the met


class ActiveSetSolver:
    """Verified active-set solves of one variant's QP (see the module docstring)."""

    # Carried from cycle to cycle (control/carry.py): the recent optimal active sets and whether
    # the last one changed the most recent.  The layouts are a cache of what each guess's index
    # arrays are; the per-solve data is written by ``solve`` before anything reads it.
    STEP_STATE = ("_memory", "_changed")
    NOT_STEP_STATE = (
        "n",
        "nb",
        "_a",
        "_kkt",
        "inertia",
        "coupling",
        "equality_kkt",
        "_edges",
        "_weights",
        "_dual_tol",
        "_k5",
        "_layouts",
        "_kkt_norm",
        "_lower",
        "_upper",
        "_target",
        "_point",
        "_row_price",
        "free",
    )

    def __init__(self, box_rows: FloatArray, slack_weights: FloatArray, joint5_slot: int) -> None:
        n = box_rows.shape[1]
        nb = box_rows.shape[0]
        self.n, self.nb = n, nb
        m = 3 + nb
        # The KKT matrix of every row at once, [H A'; A 0] with A = [B; G]; a guess's system is
        # a submatrix.  The owner writes H and B in place (``inertia``, ``coupling``, then
        # ``coupling_written``): one copy of the cycle's model, which the owner's equality-only
        # KKT [H B'; B 0] (``equality_kkt``) shares too.
        self._kkt = np.zeros((n + m, n + m))
        self._kkt[n + 3 :, :n] = box_rows
        self._kkt[:n, n + 3 :] = box_rows.T
        self._a = self._kkt[n:, :n]  # A = [B; G]
        self.inertia = self._kkt[:n, :n]
        self.coupling = self._kkt[n : n + 3, :n]
        self.equality_kkt = self._kkt[: n + 3, : n + 3]
        self._edges = np.zeros(3 + 2 * nb)  # [target, lower, upper]
        self._weights: list[float] = [float(w) for w in slack_weights]
        self._dual_tol = KKT_DUAL_REL_TOL * max(self._weights)
        self._k5 = joint5_slot
        self._memory: list[Guess] = []
        self._changed = False  # the last remembered set differs from the one before it
        self._layouts: dict[Guess, _Layout] = {}
        self._kkt_norm = 1.0
        self._lower: list[float] = []
        self._upper: list[float] = []
        self._target: list[float] = []
        self._point: list[bool] = []
        self._row_price: list[float] = [0.0, 0.0, 0.0]  # last multipliers of the met rows
        #: The active set "nothing binds, every row met".
        self.free: Guess = ((0, 0, 0), (0,) * nb)

    def coupling_written(self) -> None:
        """``coupling`` holds this cycle's B: mirror it into the KKT matrix's upper block."""
        n = self.n
        self._kkt[:n, n : n + 3] = self.coupling.T

    def recent(self) -> Guess | None:
        """The active set optimal most recently, if any."""
        return self._memory[0] if self._memory else None

    def remember(self, guess: Guess) -> None:
        """``guess`` was optimal this cycle: tried first next cycle (second, after a change)."""
        memory = self._memory
        self._changed = bool(memory) and guess != memory[0]
        if guess in memory:
            memory.remove(guess)
        memory.insert(0, guess)
        del memory[MEMORY:]

    def guess_of(
        self, z: FloatArray, coupling: FloatArray, target: FloatArray, lower: FloatArray,
        upper: FloatArray,
    ) -> Guess:  # fmt: skip
        """The active set of a solution found otherwise (the interior point method's)."""
        residual = (np.asarray(target) - coupling @ z).tolist()
        tol = 1e-6 * (1.0 + max(abs(r) for r in residual))
        rows = tuple(1 if r > tol else -1 if r < -tol else 0 for r in residual)
        rates = (self._a[3:] @ z).tolist()
        bounds = tuple(
            1 if v >= hi - 1e-6 else -1 if v <= lo + 1e-6 else 0
            for v, lo, hi in zip(rates, lower.tolist(), upper.tolist(), strict=True)
        )
        return rows, bounds

    def solve(
        self, target: FloatArray, lower: FloatArray, upper: FloatArray, *, skip_free: bool
    ) -> tuple[FloatArray, Guess] | None:
        """The verified optimum ``(z, its active set)`` of this cycle's model (``inertia``,
        ``coupling``), or None (the caller's solver decides).

        ``skip_free``: "nothing binds" was already tried (the caller's closed form)."""
        n = self.n
        kkt, edges = self._kkt, self._edges
        nb = self.nb
        edges[:3] = target
        edges[3 : 3 + nb] = lower
        edges[3 + nb :] = upper
        lower_l, upper_l, target_l = lower.tolist(), upper.tolist(), target.tolist()
        # The largest entry of [H A'] (A: every data row) is NaN or infinite when any entry is,
        # and one sum catches NaN and infinity in the edges (they propagate).
        largest = float(np.abs(kkt[:n]).max())
        if not math.isfinite(largest + sum(lower_l) + sum(upper_l) + sum(target_l)) or any(
            lo > hi for lo, hi in zip(lower_l, upper_l, strict=True)
        ):
            return None  # an empty or non-finite box or data: not this shortcut's to judge
        # Scale of the KKT matrix, for the rounding allowance of the checks.
        self._kkt_norm = n * max(largest, 1.0)
        self._lower, self._upper, self._target = lower_l, upper_l, target_l
        self._point = [hi - lo <= KKT_PRIMAL_TOL for lo, hi in zip(lower_l, upper_l, strict=True)]
        self._row_price = [0.0, 0.0, 0.0]
        # The remembered sets first ("nothing binds" last when the caller's closed form just
        # failed: only its corrections are new), then the corrections of each failed guess,
        # breadth first (a remembered set is often one correction away), up to the budget.
        free = self.free
        memory = self._memory
        if self._changed:
            memory = [memory[1], memory[0], *memory[2:]]  # back to the set before the change
        queue = [g for g in memory if not (skip_free and g == free)]
        if free not in queue:
            queue.append(free)
        seen = set(queue)
        i = 0
        while i < len(queue) and i < EVALUATIONS:
            guess = queue[i]
            i += 1
            found = self._evaluate(guess)
            if isinstance(found, np.ndarray):
                return found, guess
            if found is not None and found not in seen:
                seen.add(found)
                queue.append(found)
        return None

    def _layout(self, guess: Guess) -> _Layout:
        layout = self._layouts.get(guess)
        if layout is not None:
            return layout
        n, k5 = self.n, self._k5
        eq_guess, bound_guess = guess
        eq_rows = [k for k in range(3) if eq_guess[k] == 0]
        unmet = [k for k in range(3) if eq_guess[k] != 0]
        act = [j for j in range(self.nb) if bound_guess[j]]
        implied = k5 >= 0 and bound_guess[1] != 0 and bound_guess[2] != 0 and bound_guess[k5] != 0
        if implied:
            act.remove(k5)
        rows = eq_rows + [3 + j for j in act]
        idx = np.array(list(range(n)) + [n + r for r in rows], dtype=np.intp)
        nb = self.nb
        pick = eq_rows + [3 + nb + j if bound_guess[j] > 0 else 3 + j for j in act]
        pull = np.zeros(3)
        for k in unmet:
            pull[k] = self._weights[k] * eq_guess[k]
        layout = _Layout(
            eq_rows=eq_rows,
            unmet=unmet,
            act=act,
            implied=implied,
            too_many=len(rows) > n,
            flat=idx[:, None] * self._kkt.shape[1] + idx[None, :],
            rows_list=rows,
            pick=np.array(pick, dtype=np.intp),
            pull=pull,
        )
        if len(self._layouts) < LAYOUTS:
            self._layouts[guess] = layout
        return layout

    def _evaluate(self, guess: Guess) -> FloatArray | Guess | None:
        """``z`` when ``guess`` is the optimum; else the corrected guess, or None (no
        correction: a singular system, or nothing left to change).

        The accepting path is a few numpy calls on the guess's index arrays (these systems
        have at most 18 rows, where each call's overhead is most of the time); the
        corrections of a failed guess are worked out in plain floats."""
        layout = self._layout(guess)
        if layout.too_many:
            # More conditions than variables: a momentum row cannot be met.  Give up the
            # cheapest (yaw before translation), on the side its last multiplier pulls.
            eq_guess = list(guess[0])
            k = min(layout.eq_rows, key=self._weights.__getitem__)
            eq_guess[k] = 1 if self._row_price[k] <= 0.0 else -1
            return (tuple(eq_guess), guess[1])
        n = self.n
        kkt = self._kkt.ravel()[layout.flat]  # flat indices: a tenth of an np.ix_ pick
        rhs = np.zeros(kkt.shape[0])
        if layout.unmet:
            np.matmul(layout.pull, self.coupling, out=rhs[:n])  # c = B' (w sign), unmet rows
        rhs[n:] = self._edges[layout.pick]
        _, _, sol, info = lapack.dgesv(kkt, rhs)
        if info != 0:
            return None
        # Plain floats from here (a dozen entries, cheaper than numpy's calls).
        sol_l = sol.tolist()
        if not math.isfinite(sum(sol_l)):
            return None
        size = max(map(abs, sol_l))
        # What rounding may leave in the rows (a backward stable solve leaves errors of eps
        # times the matrix's and the solution's size).
        slack = KKT_PRIMAL_TOL + ROUNDING * self._kkt_norm * size
        z = sol[:n]
        values = (self._a @ z).tolist()
        y = sol_l[n:]
        own = rhs[n:].tolist()
        if self._optimal(guess, layout, y, values, own, slack):
            c = rhs[:n].tolist()
            rows = (kkt[:n] @ sol).tolist()
            stationarity = max(abs(g - ci) for g, ci in zip(rows, c, strict=True))
            allowed = ROUNDING * (self._kkt_norm * (size + 1.0) + max(map(abs, c)))
            if stationarity <= allowed:
                return np.array(z)
            return None
        return self._corrected(guess, layout, y, values, slack)

    def _optimal(
        self, guess: Guess, layout: _Layout, y: list[float], values: list[float],
        own: list[float], slack: float,
    ) -> bool:  # fmt: skip
        """The checks of the module docstring on the solve's point (plain floats: a few dozen
        comparisons, cheaper than as many numpy calls)."""
        for r, want in zip(layout.rows_list, own, strict=True):
            if not abs(values[r] - want) <= slack:
                return False  # the solve did not hold its own rows: an ill-conditioned guess
        weights, tol = self._weights, self._dual_tol
        ne = len(layout.eq_rows)
        for k, m in zip(layout.eq_rows, y, strict=False):
            if not abs(m) <= weights[k] + tol:
                return False
        target, eq_guess = self._target, guess[0]
        for k in layout.unmet:
            if not (target[k] - values[k]) * eq_guess[k] >= -slack:
                return False
        lower, upper = self._lower, self._upper
        for j in range(self.nb):
            if not lower[j] - slack <= values[3 + j] <= upper[j] + slack:
                return False
        bound_guess, point = guess[1], self._point
        if layout.implied:
            mu = [m * bound_guess[j] for j, m in zip(layout.act, y[ne:], strict=True)]
            return self._implied_joint5_ok(mu, layout.act, list(bound_guess), values[3:], slack)
        for j, m in zip(layout.act, y[ne:], strict=True):
            if m * bound_guess[j] < -tol and not point[j]:
                return False
        return True

    def _corrected(
        self, guess: Guess, layout: _Layout, y: list[float], values: list[float], slack: float
    ) -> Guess | None:
        """The guess corrected where its checks failed (primal-dual active set)."""
        weights, tol = self._weights, self._dual_tol
        lower, upper, target, point = self._lower, self._upper, self._target, self._point
        eq_guess, bound_guess = list(guess[0]), list(guess[1])
        ne = len(layout.eq_rows)
        rates = values[3:]
        for k, m in zip(layout.eq_rows, y[:ne], strict=True):
            self._row_price[k] = m
            if abs(m) > weights[k] + tol:
                # Met, at a price above its slack weight: cheaper to leave it unmet.
                eq_guess[k] = -1 if m > 0 else 1
        for k in layout.unmet:
            if (target[k] - values[k]) * eq_guess[k] < -slack:
                eq_guess[k] = 0  # left unmet on the wrong side: meet it
        mu = [m * bound_guess[j] for j, m in zip(layout.act, y[ne:], strict=True)]
        if layout.implied:
            if not self._implied_joint5_ok(mu, layout.act, bound_guess, rates, slack):
                # No multiplier of joint 5 lets joints 2 and 3 push the right way: release the
                # one pulling hardest the wrong way.
                worst = min((m, j) for j, m in zip(layout.act, mu, strict=True) if j in (1, 2))
                bound_guess[worst[1]] = 0
        else:
            for j, m in zip(layout.act, mu, strict=True):
                if m < -tol and not point[j]:
                    bound_guess[j] = 0  # pulling the wrong way: release it
        for j in range(self.nb):
            # Only rows that were free in this solve: one just released sits on its edge up
            # to rounding, and taking it back would undo the release.
            if guess[1][j] == 0:
                if rates[j] > upper[j] + slack:
                    bound_guess[j] = 1
                elif rates[j] < lower[j] - slack:
                    bound_guess[j] = -1
        corrected = (tuple(eq_guess), tuple(bound_guess))
        return None if corrected == guess else corrected

    def _implied_joint5_ok(
        self, mu: list[float], act: list[int], bound_guess: list[int], rates: list[float],
        slack: float,
    ) -> bool:  # fmt: skip
        """KKT check of a guess with joints 2, 3 and 5 at edges (decoupled, joint 5 implied).

        Joint 5's row ``c5 = -(e2 + e3)`` depends on the rows of joints 2 and 3 (``g_i = s_i
        e_i``), so its multiplier ``v`` (>= 0 at its upper edge, <= 0 at its lower, 0 inside,
        either when the box is a point) was folded into theirs by the solve: ``mu_i' = mu_i -
        s_i v``.  The guess is optimal iff some allowed ``v`` leaves ``mu_i = mu_i' + s_i v >=
        0`` and every other active multiplier is >= 0.
        """
        k5, tol = self._k5, self._dual_tol
        lower, upper = self._lower, self._upper
        rate = rates[k5]
        if rate > upper[k5] + slack or rate < lower[k5] - slack:
            return False
        lo = -math.inf if rate <= lower[k5] + slack else 0.0
        hi = math.inf if rate >= upper[k5] - slack else 0.0
        for slot, m in zip(act, mu, strict=True):
            if slot in (1, 2):
                if bound_guess[slot] > 0:
                    lo = max(lo, -m)
                else:
                    hi = min(hi, m)
            elif m < -tol and not self._point[slot]:
                return False
        return bool(lo <= hi + tol)


__all__ = ["ActiveSetSolver", "Guess", "small_solve"]
