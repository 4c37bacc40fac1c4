"""Preview: the slave's feedforward planned ahead over the master's known task (receding horizon).

The per-cycle QP (``feedforward.MomentumQp``) sees one cycle: when the master's momentum asks for
more than the slave's velocity or acceleration box allows, the momentum is lost in that cycle and
the platform sways.  When the service streams the task it knows the master's motion in advance,
so the slave can start moving early and spread the motion: a little unmet momentum over a long
time instead of a burst, paid back afterwards so the platform does not drift.

:func:`plan_preview` plans the whole task ahead (before the motion starts, off the reply path) as
a sequence of receding-horizon QPs, each over ``horizon_s`` of the task, committing its first
``commit_s`` and starting the next window from the committed state.  One window, over cycles
``k = 0..H-1`` of length ``dt`` (decision variables ``z_k`` of the variant, ``qd_k = S z_k``)::

    min  sum_k  s_k' W s_k + rho c_k' W c_k + eps z_k' H_k z_k
    s.t. B_k z_k + s_k = target_k                  (the momentum equality, Eq. 11/19, with slack)
         c_k = c_{k-1} + dt s_k                    (accumulated unmet momentum: the platform drift)
         |S z_k| <= f v_max,  |S (z_k - z_{k-1})| <= f a_max dt
         lower + m <= q_0 + dt sum_{i<=k} S z_i <= upper - m

``B_k``/``target_k`` are the constrained rows of the model at the master's task sample and the
slave's predicted pose (the previous window's plan), ``W = diag(1, 1, rotation_weight)``
(translation first, as in the per-cycle QP), ``f < 1`` leaves room for the feedback.

:class:`PreviewTracker` is the per-cycle part: at task time ``t`` it gives the plan's rate and
the momentum the plan meant to leave unmet, so the compensator's per-cycle QP solves only the
deviation (feedback, model difference) around the plan.  A plan is *stale* when the slave has
left the planned pose by more than ``tolerance_rad`` or the task time is outside the plan; the
compensator then falls back to the plain per-cycle QP.  Pure: no clock, no files.

A plan made once from the start pose goes stale as soon as the feedback moves the slave off it.
:func:`replan_preview` plans one window again from the slave's state (pose, rate, the
feedback's momentum target held over the horizon) every ``commit_s``; the service runs it off
the reply path (``service/replan.py``) and the per-cycle QP tracks the newest plan.  A re-plan is
a nominal path, not a licence to leave momentum unmet: the per-cycle QP meets its whole target
around the plan's rates (``spreads_unmet`` False), because the feedback's part of that target
has moved on since the plan was made.  What the plan brings is where the slave's rates and pose
go over the next second (starting early, keeping clear of the position limits), so that the
per-cycle QP saturates less.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sparse
from numpy.typing import NDArray

from rsi_controller.config import CellConfig, Variant
from rsi_controller.control.feedforward import ACCEPTED_STATUSES, selection_matrix
from rsi_controller.control.limits import CycleBounds, LimitArrays
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CONSTRAINED_ROWS, CellModel

FloatArray = NDArray[np.float64]

_ROWS = list(CONSTRAINED_ROWS)
_NO_UNMET = np.zeros(3)
_NO_UNMET.flags.writeable = False


@dataclass(frozen=True)
class PreviewSettings:
    horizon_s: float = 1.5
    commit_s: float = 0.25
    box_fraction: float = 0.85  # share of the velocity and acceleration boxes the plan may use
    position_margin_rad: float = math.radians(2.0)
    drift_weight: float = 4.0  # rho: accumulated unmet momentum (1/s^2 scale)
    energy_weight: float = 1e-4  # eps: slave kinetic energy, keeps the plan regular
    rotation_weight: float = 0.01
    tolerance_rad: float = math.radians(3.0)
    plan_cycles: int = 4  # slave cycles per step of the planning grid


@dataclass(frozen=True)
class PreviewPlan:
    """Slave rates per slave cycle from task time ``t0_s``: ``qd[k]`` over ``[t0 + k dt, ...)``."""

    t0_s: float
    dt: float
    q: FloatArray  # (K+1, 6) planned slave pose at the start of each cycle
    qd: FloatArray  # (K, 6)
    unmet: FloatArray  # (K, 3) momentum the plan leaves unmet (x, y, rz) at its own model
    windows: int
    failed_windows: int  # windows the solver did not solve (their cycles are not planned)
    valid: NDArray[np.bool_]  # (K,) cycles with a usable plan
    # Whether the per-cycle QP leaves the plan's unmet momentum unmet (the whole-task plan,
    # which spreads it), or meets its whole target around the plan's rates (a re-plan).
    spreads_unmet: bool = True

    @property
    def cycles(self) -> int:
        return int(self.qd.shape[0])

    def index(self, t_s: float) -> int:
        """The plan's cycle for task time ``t_s`` (may be outside ``0..cycles-1``)."""
        return round((t_s - self.t0_s) / self.dt)


def plan_preview(
    model: CellModel,
    task: MasterTask,
    limits: LimitArrays,
    variant: Variant,
    q_slave0: FloatArray,
    dt: float,
    settings: PreviewSettings | None = None,
) -> PreviewPlan:
    """The slave's feedforward for the whole task, planned by receding horizon (module doc).

    The windows are solved on a coarser grid (``plan_cycles`` slave cycles per step) and the
    rates interpolated linearly in between: a rate change spread evenly over the step keeps
    each slave cycle's change inside the acceleration box, and the QP is that many times smaller.
    """
    cfg = settings or PreviewSettings()
    s_mat = selection_matrix(variant)
    n = s_mat.shape[1]
    rows_b = np.flatnonzero(np.any(s_mat != 0.0, axis=1))
    s_b = s_mat[rows_b]
    step = cfg.plan_cycles * dt
    cycles = math.floor(task.duration_s / dt + 1e-9) + 1
    nodes = math.ceil(cycles / cfg.plan_cycles) + 1
    h_steps = max(2, round(cfg.horizon_s / step))
    commit = max(1, min(h_steps, round(cfg.commit_s / step)))
    q0 = np.asarray(q_slave0, float)
    q_node = np.tile(q0, (nodes + 1, 1))  # planned pose at each node
    qd_node = np.zeros((nodes, 6))
    unmet_node = np.zeros((nodes, 3))
    ok_node = np.ones(nodes, dtype=bool)
    nominal = q_node.copy()
    # Nothing moves before the master does, except what the horizon sees coming.
    k0 = max(0, math.floor((task.rest_s - cfg.horizon_s) / step))
    qd_prev = np.zeros(6)
    drift = np.zeros(3)
    windows = failed = 0
    v_max = cfg.box_fraction * np.minimum(limits.velocity, limits.increment_cap / dt)[rows_b]
    a_step = cfg.box_fraction * limits.acceleration[rows_b] * step
    lo = limits.lower[rows_b] + cfg.position_margin_rad
    hi = limits.upper[rows_b] - cfg.position_margin_rad
    w = np.array([1.0, 1.0, cfg.rotation_weight])
    while k0 < nodes:
        hh = min(h_steps, nodes - k0)
        times = (k0 + np.arange(hh, dtype=float)) * step
        blocks_b, targets, inertia = _window_rows(model, task, s_mat, times, nominal[k0 : k0 + hh])
        window = _Window(blocks_b, targets, inertia, s_b, step, v_max, a_step, lo, hi, w, cfg)
        z = window.solve(q_node[k0][rows_b], qd_prev[rows_b], drift)
        windows += 1
        take = min(commit, hh) if k0 + hh < nodes else hh
        if z is None:
            failed += 1
            ok_node[k0 : k0 + take] = False
            z = np.zeros((hh, n))
        qd_win = z @ s_mat.T
        for i in range(take):
            k = k0 + i
            qd_node[k] = qd_win[i]
            unmet_node[k] = targets[i] - blocks_b[i] @ z[i]
            q_node[k + 1] = q_node[k] + step * qd_win[i]
            drift = drift + step * unmet_node[k]
        # The next window linearises about this window's prediction beyond what it commits.
        nominal[k0 + 1 : k0 + take + 1] = q_node[k0 + 1 : k0 + take + 1]
        q_pred = q_node[k0 + take].copy()
        for i in range(take, hh):
            q_pred = q_pred + step * qd_win[i]
            nominal[k0 + i + 1] = q_pred
        qd_prev = qd_node[k0 + take - 1]
        k0 += take
    # Slave cycles: rates linear between the nodes, poses integrated as the KRC will.
    fine = np.arange(cycles) / cfg.plan_cycles
    idx = np.minimum(np.floor(fine).astype(int), nodes - 2)
    frac = (fine - idx)[:, None]
    qd = (1.0 - frac) * qd_node[idx] + frac * qd_node[idx + 1]
    unmet = (1.0 - frac) * unmet_node[idx] + frac * unmet_node[idx + 1]
    valid = ok_node[idx] & ok_node[idx + 1]
    q = np.vstack([q0, q0 + dt * np.cumsum(qd, axis=0)])
    return PreviewPlan(
        t0_s=0.0,
        dt=dt,
        q=q,
        qd=qd,
        unmet=unmet,
        windows=windows,
        failed_windows=failed,
        valid=valid,
    )


def _window_rows(
    model: CellModel,
    task: MasterTask,
    s_mat: FloatArray,
    times: FloatArray,
    poses: FloatArray,
    feedback: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per step of a window: the constrained rows in the variant's rates, the momentum target
    (the master's at its task sample, plus the feedback's momentum when given, per step) and
    the slave's inertia in the variant's rates, at the slave's pose ``poses[i]``."""
    hh, n = len(times), s_mat.shape[1]
    blocks_b = np.zeros((hh, 3, n))
    targets = np.zeros((hh, 3))
    inertia = np.zeros((hh, n, n))
    q_full = model.neutral_q(np.zeros(6), np.zeros(6))
    for i, t in enumerate(times):
        q_m, qd_m, _ = task.sample(float(t))
        q_full[7:13] = q_m
        q_full[13:19] = poses[i]
        b = model.momentum_blocks(q_full)
        blocks_b[i] = b.M_pr2[_ROWS] @ s_mat
        targets[i] = -(b.M_pr1[_ROWS] @ qd_m)
        inertia[i] = s_mat.T @ b.M_r2 @ s_mat
    if feedback is not None:
        targets += feedback
    return blocks_b, targets, inertia


@dataclass(frozen=True)
class ReplanRequest:
    """What a re-plan starts from: the slave's state at the cycle of task time ``t0_s``."""

    t0_s: float
    q: FloatArray  # (6,) the slave's commanded pose at the start of that cycle
    qd: FloatArray  # (6,) its rate in the cycle before (the acceleration box counts from it)
    feedback: FloatArray  # (3,) the feedback's momentum target then
    guide: FloatArray | None = None  # (H, 6) poses to linearise about, per planning step


def replan_request(
    plan: PreviewPlan | None,
    t0_s: float,
    q: FloatArray,
    qd: FloatArray,
    feedback: FloatArray,
    settings: PreviewSettings,
) -> ReplanRequest:
    """A re-plan from the slave's state now; the plan in use, where it covers ``t0_s``, gives
    the path ahead to linearise about (moved to start where the slave is)."""
    q = np.array(q, float)
    guide = None
    k = plan.index(t0_s) if plan is not None else -1
    if plan is not None and 0 <= k < plan.cycles:
        pc = settings.plan_cycles
        steps = max(2, round(settings.horizon_s / (pc * plan.dt)))
        at = np.minimum(k + pc * np.arange(1, steps + 1) - 1, plan.cycles)
        guide = plan.q[at] + (q - plan.q[k])
    return ReplanRequest(t0_s, q, np.array(qd, float), np.array(feedback, float), guide)


def replan_preview(
    model: CellModel,
    task: MasterTask,
    limits: LimitArrays,
    variant: Variant,
    request: ReplanRequest,
    dt: float,
    settings: PreviewSettings | None = None,
    feedback_leak_per_s: float = 0.0,
) -> PreviewPlan | None:
    """One window of ``horizon_s`` from the slave's state in ``request`` (module doc), all of it
    kept: the next re-plan replaces it long before its end.  None when the solver fails.

    Step ``i`` of the window ends at cycle ``(i + 1) * plan_cycles``: the rate moves linearly
    from the request's rate to ``z_0``, then between the steps, so every cycle's change stays
    inside the acceleration box.  The feedback's momentum target is held over the horizon,
    decaying with its leak, as the feedback itself would hold it without new camera frames.
    """
    cfg = settings or PreviewSettings()
    s_mat = selection_matrix(variant)
    rows_b = np.flatnonzero(np.any(s_mat != 0.0, axis=1))
    pc = cfg.plan_cycles
    step = pc * dt
    hh = max(2, round(cfg.horizon_s / step))
    # The rate in the variant's coupling (a joint-by-joint clip of the last command may have
    # left it): the plan's rates are all of that form, and a start outside it is infeasible.
    q0, qd0 = request.q, s_mat @ np.linalg.lstsq(s_mat, request.qd, rcond=None)[0]
    ends = request.t0_s + step * np.arange(1, hh + 1) - dt
    poses = request.guide if request.guide is not None else np.tile(q0, (hh, 1))
    fb = np.exp(-feedback_leak_per_s * (ends - request.t0_s))[:, None] * request.feedback
    blocks_b, targets, inertia = _window_rows(model, task, s_mat, ends, poses[:hh], fb)
    v_max = cfg.box_fraction * np.minimum(limits.velocity, limits.increment_cap / dt)[rows_b]
    a_step = cfg.box_fraction * limits.acceleration[rows_b] * step
    # A slave moving towards a limit inside the margin may use its braking distance, never
    # more than the limit itself (if it cannot stop there, no plan: the per-cycle QP brakes).
    qd0_b, a_b = qd0[rows_b], a_step / step
    braking = qd0_b**2 / (2.0 * a_b) + 2.0 * step * np.abs(qd0_b)
    lo_soft = limits.lower[rows_b] + cfg.position_margin_rad
    hi_soft = limits.upper[rows_b] - cfg.position_margin_rad
    # Between two steps the pose may pass the steps' ends by a_step * step / 8 (a rate that
    # turns within the step): the limit itself is kept that far.
    lo_hard = limits.lower[rows_b] + a_step * step / 8.0
    hi_hard = limits.upper[rows_b] - a_step * step / 8.0
    lo = np.maximum(np.minimum(lo_soft, q0[rows_b] - braking * (qd0_b < 0)), lo_hard)
    hi = np.minimum(np.maximum(hi_soft, q0[rows_b] + braking * (qd0_b > 0)), hi_hard)
    w = np.array([1.0, 1.0, cfg.rotation_weight])
    # The request's rate may lie outside the plan's share of the velocity box (the feedback
    # took the rest): the first steps bring it back inside, as fast as the acceleration box
    # allows, instead of making the window infeasible.
    back = np.abs(qd0[rows_b]) - a_step * np.arange(1, hh + 1)[:, None]
    v_max = np.maximum(v_max, back)
    # The slave's rate ramps linearly over each step (below): its displacement there.
    carry = (pc - 1) / (2 * pc)
    window = _Window(
        blocks_b, targets, inertia, s_mat[rows_b], step, v_max, a_step, lo, hi, w, cfg, carry
    )
    z = window.solve(q0[rows_b], qd0[rows_b], np.zeros(3))
    if z is None:
        if cfg.box_fraction < 1.0:
            # No way inside the plan's share of the boxes (a slave braking towards a limit with
            # the feedback's part): the whole boxes, which every command is held to anyway.
            whole = dataclasses.replace(cfg, box_fraction=1.0)
            return replan_preview(
                model, task, limits, variant, request, dt, whole, feedback_leak_per_s
            )
        return None
    nodes = np.vstack([qd0, z @ s_mat.T])  # (hh+1, 6): the rate at the end of each step
    unmet_nodes = targets - np.einsum("kij,kj->ki", blocks_b, z)
    cycles = hh * pc
    seg, within = np.divmod(np.arange(cycles), pc)
    frac = ((within + 1) / pc)[:, None]
    qd = nodes[seg] + frac * (nodes[seg + 1] - nodes[seg])
    unmet = unmet_nodes[seg]
    return PreviewPlan(
        t0_s=request.t0_s,
        dt=dt,
        q=np.vstack([q0, q0 + dt * np.cumsum(qd, axis=0)]),
        qd=qd,
        unmet=unmet,
        windows=1,
        failed_windows=0,
        valid=np.ones(cycles, dtype=bool),
        spreads_unmet=False,
    )


class _Window:
    """One window's QP (module doc), built for Clarabel in sparse form.

    Variables ``x = (z, s, c, p)``: the variant's rates, the unmet momentum, its running sum and
    the bounded joints' positions, each per step; positions and the running sum as equalities
    keep the matrix banded (a cumulative sum would fill it).
    """

    def __init__(
        self,
        blocks_b: FloatArray,
        targets: FloatArray,
        inertia: FloatArray,
        s_b: FloatArray,
        step: float,
        v_max: FloatArray,  # (nb,) or per step (hh, nb)
        a_step: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        w: FloatArray,
        cfg: PreviewSettings,
        carry: float = 0.0,
    ) -> None:
        self.hh, _, self.n = blocks_b.shape
        # A step's displacement is dt (carry z_{k-1} + (1 - carry) z_k): 0 when the rate is
        # z_k all through step k, more when the slave's rate ramps there from z_{k-1}.
        self.carry = carry
        self.nb = s_b.shape[0]
        self.targets = targets
        self.blocks_b, self.inertia, self.s_b = blocks_b, inertia, s_b
        self.step, self.v_max, self.a_step, self.lo, self.hi, self.w = (
            step, v_max, a_step, lo, hi, w,
        )  # fmt: skip
        self.cfg = cfg

    def solve(
        self, q0_b: FloatArray, qd_prev_b: FloatArray, drift0: FloatArray
    ) -> FloatArray | None:
        hh, n, nb, dt, cfg = self.hh, self.n, self.nb, self.step, self.cfg
        nz, ns, npos = hh * n, hh * 3, hh * nb
        nx = nz + 2 * ns + npos
        eye_h = sparse.identity(hh, format="csc")
        shift = sparse.eye(hh, k=-1, format="csc")
        p_z = sparse.block_diag([cfg.energy_weight * 0.5 * (m + m.T) for m in self.inertia])
        p_s = sparse.kron(eye_h, sparse.diags(2.0 * self.w))
        p_c = sparse.kron(eye_h, sparse.diags(2.0 * cfg.drift_weight * self.w))
        p = sparse.block_diag([p_z, p_s, p_c, sparse.csc_matrix((npos, npos))], format="csc")
        sel = sparse.kron(eye_h, sparse.csc_matrix(self.s_b), format="csc")  # (npos, nz)
        travel = (1.0 - self.carry) * sel + self.carry * (
            sparse.kron(shift, sparse.identity(nb)) @ sel
        )
        diff3 = sparse.kron(eye_h - shift, sparse.identity(3))
        diffb = sparse.kron(eye_h - shift, sparse.identity(nb))
        o = sparse.csc_matrix
        # Equalities: B z + s = target;  c_k - c_{k-1} - dt s_k = 0;  p_k - p_{k-1} - dt S z_k = 0.
        eq = sparse.vstack(
            [
                sparse.hstack(
                    [
                        sparse.block_diag(list(self.blocks_b)),
                        sparse.identity(ns),
                        o((ns, ns)),
                        o((ns, npos)),
                    ]
                ),
                sparse.hstack([o((ns, nz)), -dt * sparse.identity(ns), diff3, o((ns, npos))]),
                sparse.hstack([-dt * travel, o((npos, 2 * ns)), diffb]),
            ]
        )
        b_c = np.zeros(ns)
        b_c[:3] = drift0
        b_p = np.zeros(npos)
        b_p[:nb] = q0_b + dt * self.carry * qd_prev_b
        # Inequalities G x <= h: velocity, acceleration (against the previous rate), position.
        acc = diffb @ sel
        pos = sparse.hstack([o((npos, nz + 2 * ns)), sparse.identity(npos)])
        zs = o((npos, 2 * ns + npos))
        g = sparse.vstack(
            [
                sparse.hstack([sel, zs]),
                sparse.hstack([-sel, zs]),
                sparse.hstack([acc, zs]),
                sparse.hstack([-acc, zs]),
                pos,
                -pos,
            ]
        )
        vmax = self.v_max.ravel() if self.v_max.ndim == 2 else np.tile(self.v_max, hh)
        acc_hi = np.tile(self.a_step, hh)
        acc_lo = acc_hi.copy()
        acc_hi[:nb] += qd_prev_b
        acc_lo[:nb] -= qd_prev_b
        # A start beyond the margin must not make the window infeasible: hold it where it is.
        hi = np.tile(np.maximum(self.hi, q0_b), hh)
        lo = np.tile(np.minimum(self.lo, q0_b), hh)
        h = np.concatenate([vmax, vmax, acc_hi, acc_lo, hi, -lo])
        a = sparse.vstack([eq, g], format="csc")
        b = np.concatenate([self.targets.ravel(), b_c, b_p, h])
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.max_iter = 100
        cones = [clarabel.ZeroConeT(2 * ns + npos), clarabel.NonnegativeConeT(g.shape[0])]
        try:
            solution = clarabel.DefaultSolver(p, np.zeros(nx), a, b, cones, settings).solve()
        except (ValueError, RuntimeError, TypeError):  # pragma: no cover - defensive
            return None
        if str(solution.status) not in ACCEPTED_STATUSES:
            return None
        x = np.asarray(solution.x, float)
        if x.shape != (nx,) or not np.all(np.isfinite(x)):
            return None
        return x[:nz].reshape(hh, n)


class PreviewTracker:
    """The per-cycle view of a plan: the planned rate at task time ``t``, or None (stale)."""

    # What a step carries to the next, and what it does not (control/carry.py). The plan is
    # replaced, never changed, when a re-plan is installed: saved by reference.
    STEP_STATE = ("plan", "used_cycles", "stale_cycles", "uncovered_cycles", "installed")
    NOT_STEP_STATE = ("tolerance_rad", "replanning")

    def __init__(self, plan: PreviewPlan, tolerance_rad: float, replanning: bool = False) -> None:
        self.plan = plan
        self.tolerance_rad = tolerance_rad
        self.replanning = replanning  # plans follow each other: a cycle past the last is missed
        self.used_cycles = 0
        self.stale_cycles = 0  # cycles the plan was stale: the plain per-cycle QP ran instead
        self.uncovered_cycles = 0  # re-planning: cycles past the newest plan's end (plans late)
        self.installed = 0  # re-plans installed

    def install(self, plan: PreviewPlan) -> None:
        """Track ``plan`` from now on (a re-plan from the measured state)."""
        self.plan = plan
        self.installed += 1

    def lookup(
        self, t_s: float | None, q_slave: FloatArray
    ) -> tuple[FloatArray, FloatArray] | None:
        """``(qd_plan, planned_unmet)`` for the cycle starting at task time ``t_s``, or None
        when the plan does not cover it or the slave is off the planned pose (counted)."""
        plan = self.plan
        if t_s is None or not math.isfinite(t_s):
            return None
        k = plan.index(t_s)
        if k < 0 or k >= plan.cycles:
            self.uncovered_cycles += int(self.replanning and plan.cycles > 0 and k >= 0)
            return None
        if not plan.valid[k]:
            self.stale_cycles += 1
            return None
        off = float(np.max(np.abs(q_slave - plan.q[k])))
        if not off <= self.tolerance_rad:
            self.stale_cycles += 1
            return None
        self.used_cycles += 1
        return plan.qd[k], plan.unmet[k] if plan.spreads_unmet else _NO_UNMET

    def summary(self) -> dict[str, int]:
        return {
            "used_cycles": self.used_cycles,
            "stale_cycles": self.stale_cycles,
            "uncovered_cycles": self.uncovered_cycles,
            "replans_installed": self.installed,
            "windows": self.plan.windows,
            "failed_windows": self.plan.failed_windows,
        }

    def note_failed_solve(self) -> None:
        """The per-cycle QP around the plan failed this cycle (it falls back: counted stale)."""
        self.used_cycles -= 1
        self.stale_cycles += 1


def preview_settings(cell: CellConfig) -> PreviewSettings:
    pv = cell.preview
    return PreviewSettings(
        horizon_s=pv.horizon_s,
        commit_s=pv.commit_s,
        box_fraction=pv.box_fraction,
        rotation_weight=cell.controller.rotation_weight,
        tolerance_rad=math.radians(pv.tolerance_deg),
    )


def no_plan(dt: float) -> PreviewPlan:
    """A plan of no cycles: what a re-planning tracker has until its first plan comes."""
    return PreviewPlan(
        t0_s=0.0,
        dt=dt,
        q=np.zeros((1, 6)),
        qd=np.zeros((0, 6)),
        unmet=np.zeros((0, 3)),
        windows=0,
        failed_windows=0,
        valid=np.zeros(0, dtype=bool),
    )


def preview_tracker(cell: CellConfig, task: MasterTask, model: CellModel) -> PreviewTracker:
    """The cell's preview of ``task``, ready to track: planned from the slave's configured
    start pose, or (``preview.replan``) empty until the first re-plan is installed."""
    settings = preview_settings(cell)
    if cell.preview.replan:
        return PreviewTracker(no_plan(cell.slave.cycle_s), settings.tolerance_rad, True)
    plan = plan_preview(
        model,
        task,
        LimitArrays.from_limits(cell.limits.slave),
        cell.controller.variant,
        np.asarray(cell.slave.start_pose, float),
        cell.slave.cycle_s,
        settings,
    )
    return PreviewTracker(plan, settings.tolerance_rad)


def around_plan(
    qd_plan: FloatArray,
    planned_unmet: FloatArray,
    target: FloatArray,
    m_pr2_rows: FloatArray,
    bounds: CycleBounds,
) -> tuple[FloatArray, CycleBounds]:
    """The per-cycle QP's problem in the deviation ``qd - qd_plan``: its momentum target (this
    cycle's ``target`` minus what the plan carries and what it meant to leave unmet) and this
    cycle's interval shifted by the plan's rate.  ``qd_plan + solution`` is the command."""
    deviation_target = target - m_pr2_rows @ qd_plan - planned_unmet
    shifted = dataclasses.replace(
        bounds, lower=bounds.lower - qd_plan, upper=bounds.upper - qd_plan
    )
    return deviation_target, shifted


__all__ = [
    "PreviewPlan",
    "PreviewSettings",
    "PreviewTracker",
    "ReplanRequest",
    "around_plan",
    "no_plan",
    "plan_preview",
    "preview_settings",
    "preview_tracker",
    "replan_preview",
    "replan_request",
]
