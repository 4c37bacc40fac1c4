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

Guesses tried, cheapest first: the active set optimal most recently, but the one before it
right after a change (a saturated slave often alternates between two: on the binding-bounds
benchmark this finds the optimum at the first guess in 4 of 5 cycles instead of 7 of 10).
Where it misses, the optimum is usually a few rows away, and the guess's solve usually keeps
every multiplier within its limits while breaking a bound or an unmet row's side: the start
of a dual active-set method (Goldfarb and Idnani's, :meth:`ActiveSetSolver._search`), which
takes the row broken most in, lets go of any row whose multiplier reaches its limit on the
way, and repeats, one solve a step, at most ``SEARCH_SOLVES`` of them.  On the binding-bounds
benchmark it finds the optimum in one to three solves in most of the cycles the first guess
misses, and 11 of 5000 cycles reach Clarabel instead of 191 with four guesses and no search.
Whatever it finds passes the same checks as a guess; anything unverified returns None.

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
#: One guess's solve (``ActiveSetSolver._solved``): its matrix, right-hand side, solution,
#: multipliers, every row's value at the point, its own rows' targets, rounding allowance, size.
_Solved = tuple[
    FloatArray, FloatArray, FloatArray, list[float], list[float], list[float], float, float
]

#: A row (bound, met momentum row, an unmet row's residual sign) may be off by this much (rad/s,
#: N s) on top of the rounding allowance, a multiplier be on the wrong side by this fraction of
#: the largest slack weight.  Well inside Clarabel's own tolerances (1e-8 relative): the
#: shortcut accepts only what Clarabel returns.
KKT_PRIMAL_TOL = 1e-9
KKT_DUAL_REL_TOL = 1e-9
#: Rounding allowance of the checks, in units of (KKT matrix size) x (solution size): a few
#: machine epsilons, what a backward stable solve of these <= 10 row systems leaves.
ROUNDING = 16 * float(np.finfo(float).eps)
#: Guesses evaluated per cycle before giving up on them (the remembered ones, then
#: corrections); the first whose multipliers all hold starts the search instead.
EVALUATIONS = 4
#: Active sets remembered from recent cycles (most recent first).
MEMORY = 4
#: Solves the search may take once the guesses failed (most searches need one to three; the
#: few that run out go to Clarabel).
SEARCH_SOLVES = 8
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
        "_g_norms",
        "_tried",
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
        self._tried: list[tuple[Guess, _Layout, _Solved]] = []  # this search's solves
        self._g_norms: list[float] = np.linalg.norm(box_rows, axis=1).tolist()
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
        self._tried = []
        # The remembered sets first ("nothing binds" last when the caller's closed form just
        # failed: only its corrections are new), then the corrections of each failed guess,
        # breadth first, up to EVALUATIONS; then the search from the guesses' solves.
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
            tried = self._tried
            if (
                tried
                and tried[-1][0] == guess
                and self._multipliers_hold(*tried[-1][:2], tried[-1][2][3])
            ):
                break  # the search starts here
            if found is not None and found not in seen:
                seen.add(found)
                queue.append(found)
        return self._search(SEARCH_SOLVES)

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
        solved = self._solved(layout)
        if solved is None:
            return None
        self._tried.append((guess, layout, solved))
        kkt, rhs, sol, y, values, own, slack, size = solved
        if self._optimal(guess, layout, y, values, own, slack):
            return self._stationary(kkt, rhs, sol, size)
        return self._corrected(guess, layout, y, values, slack)

    def _solved(self, layout: _Layout) -> _Solved | None:
        """One guess's equality-constrained solve: its matrix, right-hand side and solution,
        the multipliers, every row's value at the point, the solve's own targets, the rounding
        allowance and the solution's size; None for a singular or non-finite solve."""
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
        values = (self._a @ sol[:n]).tolist()
        return kkt, rhs, sol, sol_l[n:], values, rhs[n:].tolist(), slack, size

    def _stationary(
        self, kkt: FloatArray, rhs: FloatArray, sol: FloatArray, size: float
    ) -> FloatArray | None:
        """The solve's ``z`` if it holds stationarity against the original data, to rounding
        (the last of the optimality checks), else None."""
        n = self.n
        c = rhs[:n].tolist()
        rows = (kkt[:n] @ sol).tolist()
        stationarity = max(abs(g - ci) for g, ci in zip(rows, c, strict=True))
        allowed = ROUNDING * (self._kkt_norm * (size + 1.0) + max(map(abs, c)))
        if stationarity <= allowed:
            return np.array(sol[:n])
        return None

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

    def _search(self, budget: int) -> tuple[FloatArray, Guess] | None:
        """A dual active-set method (Goldfarb and Idnani's), at most ``budget`` solves more.

        It starts from the first guess tried whose multipliers all hold (every active bound
        pushing outwards, every met row priced within its slack weight): an optimum of fewer
        rows than the QP's, broken only where the point leaves the box or leaves an unmet row
        on its wrong side.  The row broken most is taken in (a bound at the edge it crosses,
        an unmet row met), moving the point and the multipliers together from where they are
        to that set's solve; where a multiplier reaches its limit on the way (a bound's zero,
        a met row's slack weight) that row is let go there (the bound freed, the row left
        unmet on the side it pulls) and the row being taken in is solved for again.  Each
        solve keeps every multiplier within its limits, so the first set that breaks no row
        is the optimum; it passes the same checks as any guess (``_optimal``,
        ``_stationary``).  None when the budget runs out, a solve is singular, joint 5 is
        implied (decoupled: joints 2, 3 and 5 at edges), or the checks fail for rounding."""
        start = next((t for t in self._tried if self._multipliers_hold(t[0], t[1], t[2][3])), None)
        if start is None:
            return None
        guess, layout, solved = start
        b_norms = np.sqrt((self.coupling * self.coupling).sum(axis=1)).tolist()
        while True:
            kkt, rhs, sol, y, values, own, slack, size = solved
            taken = self._most_broken(guess, values, slack, b_norms)
            if taken is None:
                if not self._optimal(guess, layout, y, values, own, slack):
                    return None
                z = self._stationary(kkt, rhs, sol, size)
                return None if z is None else (z, guess)
            now = self._multipliers(guess, layout, y)
            kept = guess  # the set without the row being taken in
            taken_row = taken[1] + 3 * taken[0]  # index into [momentum rows, bound rows]
            while True:
                if budget <= 0:
                    return None
                budget -= 1
                guess = _changed(kept, *taken)
                layout = self._layout(guess)
                if layout.implied:
                    return None
                if layout.too_many:
                    # The set had a row per variable: the row taken in depends on them, and
                    # only the multipliers move, until one reaches its limit.
                    moved = self._dual_only_step(kept, now, taken)
                    if moved is None:
                        return None
                    now, let_go = moved
                else:
                    found = self._solved(layout)
                    if found is None:
                        return None
                    solved = found
                    then = self._multipliers(guess, layout, solved[3])
                    theta, step_let_go = self._dual_step(guess, now, then)
                    if step_let_go is None:
                        break
                    let_go = step_let_go
                    now = [a + theta * (b - a) for a, b in zip(now, then, strict=True)]
                if let_go[1] + 3 * let_go[0] == taken_row:
                    guess = _changed(kept, *let_go)
                    if let_go[0] or guess == kept:
                        return None  # the row taken in pulls the wrong way: degenerate
                    # The row cannot be met: its multiplier went across its whole range, and it
                    # is left unmet on the other side, where the point leaves it.
                    layout = self._layout(guess)
                    found = self._solved(layout) if budget > 0 else None
                    if found is None:
                        return None
                    budget -= 1
                    solved = found
                    break
                kept = _changed(kept, *let_go)

    def _dual_only_step(
        self, kept: Guess, now: list[float], taken: tuple[int, int, int]
    ) -> tuple[list[float], tuple[int, int, int]] | None:
        """Taking a row into a set of one row per variable: the point stays, the row's
        multiplier grows the way it pushes and the set's follow (``A_W' r = a``, the row's
        direction in the set's rows), until one of the set's reaches its limit.  The moved
        multipliers and the change that lets that row go, or None (no row reaches one)."""
        layout = self._layout(kept)
        if layout.implied or len(layout.rows_list) != self.n:
            return None
        bound, index, value = taken
        row = 3 + index if bound else index
        try:
            r = small_solve(self._a[layout.rows_list].T.copy(), self._a[row].copy()).tolist()
        except np.linalg.LinAlgError:
            return None
        # The row's multiplier moves by +tau * d: outwards for a bound taken in at an edge,
        # from its pull -w s inwards for a momentum row met.
        d = float(value) if bound else float(kept[0][index])
        weights, point = self._weights, self._point
        tau, let_go = math.inf, None
        for i, ri in zip(layout.rows_list, r, strict=True):
            rate = -d * ri  # d y_i / d tau
            if i < 3:
                w, a = weights[i], now[i]
                if rate > 0.0 and (w - a) / rate < tau:
                    tau, let_go = max(w - a, 0.0) / rate, (0, i, -1)
                elif rate < 0.0 and (a + w) / -rate < tau:
                    tau, let_go = max(a + w, 0.0) / -rate, (0, i, 1)
            else:
                j = i - 3
                side = kept[1][j]
                if not point[j] and rate * side < 0.0:
                    a = now[i] * side
                    if max(a, 0.0) / -(rate * side) < tau:
                        tau, let_go = max(a, 0.0) / -(rate * side), (1, j, 0)
        if not bound and 2.0 * weights[index] < tau:
            # A momentum row's multiplier goes from one limit of its range to the other (the
            # set's multipliers stay within theirs): the row stays unmet, on the other side.
            tau, let_go = 2.0 * weights[index], (0, index, -int(d))
        if let_go is None:
            return None  # no limit reached
        moved = list(now)
        for i, ri in zip(layout.rows_list, r, strict=True):
            moved[i] -= tau * d * ri
        moved[row] += tau * d
        return moved, let_go

    def _multipliers_hold(self, guess: Guess, layout: _Layout, y: list[float]) -> bool:
        """Every multiplier of a guess's solve within its limits (joint 5 implied: no)."""
        if layout.implied:
            return False
        tol, weights, point = self._dual_tol, self._weights, self._point
        ne = len(layout.eq_rows)
        if any(abs(m) > weights[k] + tol for k, m in zip(layout.eq_rows, y[:ne], strict=True)):
            return False
        bound_guess = guess[1]
        return all(
            m * bound_guess[j] >= -tol or point[j] for j, m in zip(layout.act, y[ne:], strict=True)
        )

    def _multipliers(self, guess: Guess, layout: _Layout, y: list[float]) -> list[float]:
        """Every row's multiplier in a guess's solve, [momentum rows, bound rows]: a met row's
        and an active bound's from the solve, an unmet row's its pull (``-w_k sign_k``, where
        a met row's would sit at that limit), a free bound's zero."""
        eq_guess = guess[0]
        out = [-w * side for w, side in zip(self._weights, eq_guess, strict=True)]
        out += [0.0] * self.nb
        ne = len(layout.eq_rows)
        for k, m in zip(layout.eq_rows, y[:ne], strict=True):
            out[k] = m
        for j, m in zip(layout.act, y[ne:], strict=True):
            out[3 + j] = m
        return out

    def _most_broken(
        self, guess: Guess, values: list[float], slack: float, b_norms: list[float]
    ) -> tuple[int, int, int] | None:
        """The row the point breaks most, measured along the row (so bounds and momentum rows
        compare), as the change that takes it in: a free bound at the edge it crosses, an
        unmet row left on its wrong side met.  None when none is broken."""
        lower, upper, target, eq_guess = self._lower, self._upper, self._target, guess[0]
        worst, taken = 0.0, None
        for k in range(3):
            side = eq_guess[k]
            wrong = -(target[k] - values[k]) * side
            # (a zero row cannot be met: left to the final checks)
            if side and b_norms[k] > 0.0 and wrong > slack and wrong / b_norms[k] > worst:
                worst, taken = wrong / b_norms[k], (0, k, 0)
        g_norms = self._g_norms
        for j in range(self.nb):
            if guess[1][j] == 0:
                v = values[3 + j]
                over, edge = (v - upper[j], 1) if v > upper[j] else (lower[j] - v, -1)
                if over > slack and over / g_norms[j] > worst:
                    worst, taken = over / g_norms[j], (1, j, edge)
        return taken

    def _dual_step(
        self, guess: Guess, now: list[float], then: list[float]
    ) -> tuple[float, tuple[int, int, int] | None]:
        """How far the multipliers go from ``now`` towards ``then`` (the set's solve) before
        one reaches its limit: ``(fraction, the change that lets that row go)``, or
        ``(1, None)`` when all stay within theirs."""
        tol, weights, point = self._dual_tol, self._weights, self._point
        theta, let_go = 1.0, None
        for k in range(3):
            if guess[0][k] == 0:
                a, b, w = now[k], then[k], weights[k]
                if abs(b) > w + tol:
                    limit = w if b > 0 else -w
                    frac = max(limit - a, 0.0) / (b - a) if b > 0 else max(a - limit, 0.0) / (a - b)
                    if frac < theta:
                        theta, let_go = frac, (0, k, -1 if b > 0 else 1)
        for j in range(self.nb):
            side = guess[1][j]
            if side and not point[j]:
                a, b = now[3 + j] * side, then[3 + j] * side
                if b < -tol:
                    frac = max(a, 0.0) / (max(a, 0.0) - b)
                    if frac < theta:
                        theta, let_go = frac, (1, j, 0)
        return theta, let_go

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


def _changed(guess: Guess, bound: int, index: int, value: int) -> Guess:
    """``guess`` with one entry set: a bound row's (``bound``) or a momentum row's."""
    rows, bounds = list(guess[0]), list(guess[1])
    (bounds if bound else rows)[index] = value
    return tuple(rows), tuple(bounds)


__all__ = ["ActiveSetSolver", "Guess", "small_solve"]
