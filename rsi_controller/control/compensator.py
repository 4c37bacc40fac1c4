"""One control cycle of the slave: states in, a checked joint velocity and increment out.

Per cycle (``Compensator.step``):

1. the momentum blocks the cycle uses (``CellModel.constrained_blocks``) at the current
   configuration (both arms' joint angles; the platform at its nominal pose - it is meant to
   stay there, and its small sway changes the inertial-axes blocks by far less than the model's
   own uncertainty);
2. the feedforward target ``-M_pr1' qd_master`` (Eq. 11), when the mode includes ``ff``;
3. the feedback momentum of Eq. 28 (``PassivityFeedback``), when the mode includes ``fb``;
4. the velocity interval of every slave joint for this cycle (``limits.velocity_bounds``);
5. the QP of the configured variant, combined with the feedback as configured:
   ``qp`` puts the feedback momentum into the QP's equality target, so feedforward plus
   feedback respect the limits together; ``sum`` (the paper) solves the feedforward QP as if
   it ran alone (its own interval, from its own previous rate), adds the feedback mapped
   through the variant's coupling (``MomentumQp.min_energy``, the KKT closed form), and the
   limits clip the total joint by joint (which can leave momentum unmet that ``qp`` keeps);
   mode ``none`` brings the slave to rest;
6. the limits last: clip into this cycle's interval, the increment cap, ``check_command``.

With a preview plan (``control/preview.py``: the streamed task planned ahead), step 5 solves the
same QP for the deviation from the plan's rate instead, while the plan is fresh; a stale plan or a
failed solve leaves step 5 as above.

If the solver fails (status not accepted, non-finite values), the command is the admissible
velocity nearest zero: the previous velocity decelerated within the acceleration box, inside
the position and velocity boxes (``fallback`` in the diagnostics; the service counts them).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsi_controller.config import CellConfig
from rsi_controller.control import carry
from rsi_controller.control.estimator import PlatformEstimate
from rsi_controller.control.feedback import PassivityFeedback
from rsi_controller.control.feedforward import MomentumQp, QpResult
from rsi_controller.control.homing import PostureHoming
from rsi_controller.control.identify import ModelIdentifier
from rsi_controller.control.limits import (
    CycleBounds,
    LimitArrays,
    check_command,
    finalize_velocity,
    stopping_velocity,
    velocity_bounds,
)
from rsi_controller.control.observer import SwayObserver, sway_inertia_stiffness
from rsi_controller.control.preview import (
    PreviewPlan,
    PreviewTracker,
    ReplanRequest,
    around_plan,
    preview_settings,
    preview_tracker,
    replan_request,
)
from rsi_controller.control.rest import MasterRest, NoiseFloorGain
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CellModel, DynamicsError

FloatArray = NDArray[np.float64]

#: Unmet momentum (N s or N m s) below this counts as cancelled, on top of a relative part.
UNMET_ABS_TOL = 1e-6
UNMET_REL_TOL = 1e-6
#: Without per-frame integration the feedback integrates the newest camera sample every cycle
#: (zero-order hold), but not once its successor is overdue by half a camera period: a frame is
#: then missing, and a tracker that has gone away is only declared lost after the camera's
#: stale time (300 ms), by which time the hold would have put about four frames' worth of one
#: old velocity into the feedback momentum, which the platform then gets back as a push.
HELD_SAMPLE_MAX_PERIODS = 1.5


@dataclass(frozen=True)
class SlaveInputs:
    q_master: FloatArray  # (6,) rad, master's state for this cycle
    qd_master: FloatArray  # (6,) rad/s, master's commanded velocity this cycle
    q_slave: FloatArray  # (6,) rad, slave's current commanded position
    qd_slave_prev: FloatArray  # (6,) rad/s, last commanded slave velocity
    platform: PlatformEstimate | None  # None: camera unavailable -> no feedback integration
    feedback_gain_scale: float = 1.0  # 0..1, the service ramps feedback out on camera loss
    task_t_s: float | None = None  # the master task's time this cycle (streamed task), preview


@dataclass(frozen=True)
class SlaveDiagnostics:
    status: str  # solver status ("Solved", "ClosedForm", ...), "rest" for mode none
    unmet_momentum: FloatArray  # (3,) x, y (N s), rz (N m s): target - achieved
    unmet_norm: float
    iterations: int
    solve_time_s: float
    active_bounds: tuple[int, ...]  # joints (0-based) at an edge of their velocity interval
    saturated: bool  # momentum left unmet or the final clip changed the command
    fallback: bool  # the solver failed; the command is the decelerating fallback
    feedback_qd: FloatArray  # (6,) the feedback's share of the command (rad/s)
    violations: tuple[str, ...] = ()  # check_command findings (empty in normal operation)
    position_bound_joints: tuple[int, ...] = field(default=())  # active bounds set by position
    preview: bool = False  # the command tracks the preview plan


@dataclass(frozen=True)
class CompensatorState:
    """Everything one :meth:`Compensator.step` carries to the next (``Compensator.state``)."""

    saved: carry.Saved
    revision: int  # the compensator's revision this state is


@dataclass(frozen=True)
class SlaveCommand:
    qd: FloatArray  # (6,) rad/s
    increment: FloatArray  # (6,) rad this cycle
    diagnostics: SlaveDiagnostics


class Compensator:
    """The slave's controller: feedforward QP + passivity feedback + limits, one step per cycle."""

    # What a step carries to the next (control/carry.py): its own memory and, through them, the
    # feedback's, the homing's, the observer's, the preview tracker's and the QP's.
    STEP_STATE = (
        "_unmet_last",
        "_qd_ff_prev",
        "_p_arms",
        "_observed_frame",
        "feedback",
        "homing",
        "rest_gain",
        "_master_rest",
        "observer",
        "preview",
        "qp",
        "identifier",
    )
    # _q: the model's configuration, both arms' entries written before each use; revision and
    # _changes name the state (state/restore keep them). model: its inertias follow the
    # identifier's applied estimate (step state), put back by _sync_model; _model_version says
    # which one they hold.
    NOT_STEP_STATE = (
        "cell",
        "mode",
        "combine",
        "variant",
        "model",
        "limits",
        "_q",
        "_max_hold_s",
        "_zero3",
        "_zero6",
        "uses_ff",
        "uses_fb",
        "revision",
        "_changes",
        "_model_version",
    )

    def __init__(
        self, cell: CellConfig, model: CellModel | None = None, *, closed_form_first: bool = True
    ) -> None:
        self.cell = cell
        ctl = cell.controller
        self.mode = ctl.mode
        self.combine = ctl.combine
        self.variant = ctl.variant
        self.model = model if model is not None else CellModel(cell.model, gravity=True)
        self.limits = LimitArrays.from_limits(cell.limits.slave)
        self.qp = MomentumQp(
            ctl.variant, ctl.slack_weight, ctl.rotation_weight, closed_form_first=closed_form_first
        )
        self.feedback = PassivityFeedback(ctl.kd, ctl.feedback_leak_per_s, ctl.anti_windup)
        self._max_hold_s = HELD_SAMPLE_MAX_PERIODS * cell.camera.period_s
        self._q = self.model.neutral_q(np.zeros(6), np.zeros(6))
        self._unmet_last: FloatArray | None = None
        self._zero3 = np.zeros(3)
        self._zero6 = np.zeros(6)
        self._qd_ff_prev = np.zeros(6)  # combine "sum": the feedforward's own last rate
        self.uses_ff = self.mode in ("ff", "ff+fb")
        self.uses_fb = self.mode in ("fb", "ff+fb")
        self.preview: PreviewTracker | None = None  # set by the owner when a plan exists
        self.homing = (
            PostureHoming(
                self.qp.selection,
                ctl.homing_time_constant_s,
                ctl.homing_momentum_limit,
                while_moving=ctl.homing_while_moving,
            )
            if ctl.homing_time_constant_s > 0
            else None
        )
        # The feedback's gain at rest (control/rest.py), and when the master counts as resting.
        self.rest_gain = (
            NoiseFloorGain(ctl.feedback_rest_gain, ctl.observer_camera_noise)
            if ctl.feedback_rest_gain < 1.0
            else None
        )
        self._master_rest = MasterRest()
        self.observer: SwayObserver | None = None
        if ctl.observer:
            inertia, stiffness = sway_inertia_stiffness(cell, self.model)
            damping = np.asarray(cell.model.structural_damping)[[0, 1, 5]]
            self.observer = SwayObserver(
                inertia,
                stiffness,
                damping,
                cell.slave.cycle_s,
                ctl.observer_camera_noise,
                ctl.observer_force_noise,
            )
        self._p_arms = np.zeros(3)  # the arms' commanded momentum (x, y, rz), for the observer
        self._observed_frame = -1
        # Identification (control/identify.py) rewrites the feedforward model's inertias: the
        # compensator then owns its model, and the identifier keeps the nominal one.
        self.identifier: ModelIdentifier | None = None
        if ctl.identification.enabled and self.uses_ff:
            self.identifier = ModelIdentifier(cell, self.model)
            self.model = CellModel(cell.model, gravity=True)
        self._model_version = 0  # the identifier's version the model's inertias hold
        # Names the state: a new number at every step and reset, never used twice; a restored
        # state has the number it had. Equal revisions are equal states (compute ahead).
        self._changes = 0
        self.revision = 0

    def state(self) -> CompensatorState:
        """What a :meth:`step` carries to the next, so a step computed ahead can be taken back."""
        return CompensatorState(carry.save(self), self.revision)

    def restore(self, state: CompensatorState, *, last_use: bool = False) -> None:
        """Back to a :meth:`state` (it stays usable: restore copies, unless ``last_use`` says
        it is never used again: then its arrays are taken over as they are)."""
        carry.restore(self, state.saved, last_use=last_use)
        self.revision = state.revision
        self._sync_model()

    def _sync_model(self) -> None:
        """The feedforward model's inertias to the identifier's applied estimate (after it
        moved, or after a restore put an older one back)."""
        ident = self.identifier
        if ident is not None and ident.version != self._model_version:
            ident.apply(self.model)
            self._model_version = ident.version

    def _changed(self) -> None:
        self._changes += 1
        self.revision = self._changes

    def reset(self, q_slave: ArrayLike) -> None:
        """Start from rest at ``q_slave`` (the slave's pose at RSI start): clears the feedback."""
        q = np.asarray(q_slave, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_slave must be 6 finite joint angles, got {q_slave!r}")
        self._changed()
        self.feedback.reset()
        self._unmet_last = None
        self._qd_ff_prev = np.zeros(6)
        if self.homing is not None:
            self.homing.reset(q)
        if self.rest_gain is not None:
            self.rest_gain.reset()
        self._master_rest.reset()
        if self.observer is not None:
            self.observer.reset()
        self._p_arms = np.zeros(3)
        if self.identifier is not None:
            self.identifier.reset()
            self._sync_model()

    def step(self, inputs: SlaveInputs, dt: float) -> SlaveCommand:
        """One slave cycle (see the module docstring); limits are checked last."""
        self._changed()
        ident = self.identifier
        if ident is None:
            return self._step(inputs, dt)
        # The previous cycle's frame, unless the service took it after that cycle's reply.
        ident.take_deferred()
        self._sync_model()  # rate-limited: the next blocks move by a small step
        command = self._step(inputs, dt)
        ident.defer(inputs.platform)
        ident.record(dt, inputs.q_master, inputs.qd_master, inputs.q_slave, command.qd)
        return command

    def identify_deferred(self) -> bool:
        """The identifier's update for the frame the last step deferred (control/identify.py),
        for the service to run once the reply is out; True when there was one."""
        ident = self.identifier
        if ident is None or not ident.deferred:
            return False
        self._changed()
        ident.take_deferred()
        self._sync_model()
        return True

    def identification_summary(self) -> dict[str, object] | None:
        return self.identifier.summary() if self.identifier is not None else None

    def _step(self, inputs: SlaveInputs, dt: float) -> SlaveCommand:
        q_slave = np.asarray(inputs.q_slave, dtype=float)
        qd_prev = np.asarray(inputs.qd_slave_prev, dtype=float)
        bounds = velocity_bounds(q_slave, qd_prev, self.limits, dt)
        if self.mode == "none":
            qd = stopping_velocity(bounds)
            return self._finish(
                qd,
                q_slave,
                qd_prev,
                dt,
                bounds,
                None,
                self._zero3,
                self._zero6,
                "rest",
                self._zero3,
            )
        q_master = np.asarray(inputs.q_master, dtype=float)
        qd_master = np.asarray(inputs.qd_master, dtype=float)
        # One dot product per vector catches NaN/Inf (they propagate): cheaper than isfinite.
        if not (
            math.isfinite(float(q_master @ q_master))
            and math.isfinite(float(q_slave @ q_slave))
            and math.isfinite(float(qd_master @ qd_master))
        ):
            return self._fallback(q_slave, qd_prev, dt, bounds, "NonFiniteInput")
        q = self._q
        q[7:13] = q_master
        q[13:19] = q_slave
        try:
            blocks = self.model.constrained_blocks(q)
        except DynamicsError as exc:
            return self._fallback(q_slave, qd_prev, dt, bounds, f"ModelError: {exc}")
        m_pr2_rows = blocks.M_pr2
        target_ff = -(blocks.M_pr1 @ qd_master) if self.uses_ff else self._zero3
        p_fb = self._zero3
        if self.uses_fb:
            est = inputs.platform
            valid = est is not None and est.valid
            by_frame = valid and self.cell.controller.feedback_frame_integration
            extra = self._observe(est, valid) if self.observer is not None else None
            held_too_long = not by_frame and est is not None and est.age_s > self._max_hold_s
            gain = None
            if self.rest_gain is not None:
                resting = self._master_rest.step(float(np.max(np.abs(qd_master))), dt)
                gain = self.rest_gain.step(est, resting, dt)
            p_fb = self.feedback.step(
                est.velocity if est is not None and valid and not held_too_long else None,
                dt,
                inputs.feedback_gain_scale,
                self._unmet_last,
                frame=est.frame_count if est is not None and by_frame else None,
                frame_span_s=est.frame_dt_s if est is not None and by_frame else 0.0,
                extra_velocity=extra,
                increment_gain=gain,
            )
        feedback_qd = self._zero6
        # Homing (control/homing.py): a slow rate added on top, its small momentum intended.
        qd_home = (
            self.homing.step(q_slave, m_pr2_rows, dt, float(np.max(np.abs(qd_master))))
            if self.homing is not None
            else None
        )
        qp_bounds = bounds if qd_home is None else _shifted(bounds, qd_home)
        on_plan = None
        if self.preview is not None and self.uses_ff:
            on_plan = self._track_plan(self.preview, inputs.task_t_s, q_slave, blocks.M_r2,
                                       m_pr2_rows, target_ff + p_fb, bounds)  # fmt: skip
        if on_plan is not None:
            target = target_ff + p_fb
            result, qd = on_plan
        elif self.combine == "qp" or not self.uses_fb:
            target = target_ff + p_fb
            # The feedback's share (diagnostics): what it alone would ask for, unbounded.
            share = p_fb if self.uses_fb else None
            result = self.qp.solve(blocks.M_r2, m_pr2_rows, target, qp_bounds, share=share)
            qd = result.qd
            if result.share_qd is not None:
                feedback_qd = result.share_qd
        else:
            # The paper's sum: the feedforward solved as if it ran alone (its own velocity
            # interval, from its own previous rate), the feedback mapped through the coupling,
            # the two added; the limits then clip the total joint by joint.
            target = target_ff + p_fb
            ff_bounds = velocity_bounds(q_slave, self._qd_ff_prev, self.limits, dt)
            result = self.qp.solve(blocks.M_r2, m_pr2_rows, target_ff, ff_bounds, share=p_fb)
            feedback_qd = result.share_qd if result.share_qd is not None else self._zero6
            self._qd_ff_prev = result.qd if result.ok else stopping_velocity(ff_bounds)
            qd = result.qd + feedback_qd
        if not result.ok:
            qd = stopping_velocity(bounds)
        elif qd_home is not None and on_plan is None:
            qd = qd + qd_home
            target = target + m_pr2_rows @ qd_home
        command = self._finish(
            qd, q_slave, qd_prev, dt, bounds, result, target, feedback_qd, result.status, m_pr2_rows
        )
        if on_plan is not None:
            command = dataclasses.replace(
                command, diagnostics=dataclasses.replace(command.diagnostics, preview=True)
            )
        if self.observer is not None:
            self._p_arms = blocks.M_pr1 @ qd_master + m_pr2_rows @ command.qd
        return command

    def plan_preview(self, task: MasterTask, *, streamed: bool) -> None:
        """Plan the preview of ``task`` when the cell enables it and the task is streamed (only
        then is it known ahead).  Takes seconds: call it before any link is up."""
        if self.cell.preview.enabled and streamed and self.uses_ff:
            self.preview = preview_tracker(self.cell, task, self.model)

    def install_plan(self, plan: PreviewPlan) -> None:
        """Track a re-plan of the preview from now on (the service's planner made it)."""
        if self.preview is not None:
            self._changed()
            self.preview.install(plan)

    def replan_request(
        self, t0_s: float, q_slave: FloatArray, qd_slave: FloatArray
    ) -> ReplanRequest | None:
        """What a re-plan of the preview starts from at task time ``t0_s``: the slave's state,
        the feedback's momentum target and the plan in use. None without a re-planning
        preview."""
        pv = self.preview
        if pv is None or not pv.replanning:
            return None
        settings = preview_settings(self.cell)
        target = self.feedback.target if self.uses_fb else self._zero3
        return replan_request(pv.plan, t0_s, q_slave, qd_slave, target, settings)

    def _track_plan(
        self,
        tracker: PreviewTracker,
        task_t_s: float | None,
        q_slave: FloatArray,
        m_r2: FloatArray,
        m_pr2_rows: FloatArray,
        target: FloatArray,
        bounds: CycleBounds,
    ) -> tuple[QpResult, FloatArray] | None:
        """The per-cycle QP around the preview plan: ``(result, qd)``, or None (no usable plan
        this cycle, or the solve failed: the caller runs the plain per-cycle QP instead)."""
        tracked = tracker.lookup(task_t_s, q_slave)
        if tracked is None:
            return None
        dev_target, dev_bounds = around_plan(*tracked, target, m_pr2_rows, bounds)
        result = self.qp.solve(m_r2, m_pr2_rows, dev_target, dev_bounds)
        if not result.ok:
            tracker.note_failed_solve()
            return None
        return result, tracked[0] + result.qd

    def _observe(self, est: PlatformEstimate | None, valid: bool) -> FloatArray | None:
        """The observer's velocity change since the camera's sample was taken: the late
        sample plus this is the present velocity (control/observer.py)."""
        obs = self.observer
        assert obs is not None
        if est is None or not valid:
            obs.reset()
            self._observed_frame = -1
            return None
        obs.predict(self._p_arms)
        cam = self.cell.camera
        if est.frame_count != self._observed_frame:
            self._observed_frame = est.frame_count
            z = np.array([est.position[0], est.position[1], est.yaw])
            obs.update(z, est.age_s + cam.latency_s, self._p_arms)
        # The sample's lag: its age, the tracker's latency, half the difference's span (the
        # finite difference is the velocity at the span's middle), the low-pass's time constant.
        lag = est.age_s + cam.latency_s + 0.5 * est.frame_dt_s + cam.velocity_filter_tau_s
        return obs.velocity_change(lag)

    def _fallback(
        self, q_slave: FloatArray, qd_prev: FloatArray, dt: float, bounds: CycleBounds, status: str
    ) -> SlaveCommand:
        """Decelerate within the boxes; no momentum bookkeeping (the inputs are unusable)."""
        qd, increment, _ = finalize_velocity(stopping_velocity(bounds), bounds, self.limits, dt)
        self._unmet_last = None
        diag = SlaveDiagnostics(
            status=status,
            unmet_momentum=np.zeros(3),
            unmet_norm=0.0,
            iterations=0,
            solve_time_s=0.0,
            active_bounds=(),
            saturated=True,
            fallback=True,
            feedback_qd=np.zeros(6),
            violations=tuple(check_command(q_slave, increment, qd_prev, self.limits, dt)),
        )
        return SlaveCommand(qd=qd, increment=increment, diagnostics=diag)

    def _finish(
        self,
        qd_desired: FloatArray,
        q_slave: FloatArray,
        qd_prev: FloatArray,
        dt: float,
        bounds: CycleBounds,
        result: QpResult | None,
        target: FloatArray,
        feedback_qd: FloatArray,
        status: str,
        m_pr2_rows: FloatArray,
    ) -> SlaveCommand:
        qd, increment, change = finalize_velocity(qd_desired, bounds, self.limits, dt)
        violations = tuple(check_command(q_slave, increment, qd_prev, self.limits, dt))
        unmet = target - m_pr2_rows @ qd if m_pr2_rows.shape == (3, 6) else self._zero3.copy()
        unmet_norm = math.hypot(*unmet.tolist())  # three entries: cheaper than numpy's calls
        tol = UNMET_ABS_TOL + UNMET_REL_TOL * math.hypot(*target.tolist())
        saturated = unmet_norm > tol or change > 1e-9
        self._unmet_last = unmet if saturated else None
        fallback = result is not None and not result.ok
        # Active bounds in one float loop (six joints; numpy's per-call cost dominates here).
        active: list[int] = []
        by_position: list[int] = []
        pos_lo = bounds.position_lower.tolist()
        pos_hi = bounds.position_upper.tolist()
        for j, (v, lo, hi) in enumerate(
            zip(qd.tolist(), bounds.lower.tolist(), bounds.upper.tolist(), strict=True)
        ):
            at_lo = v <= lo + 1e-6
            at_hi = v >= hi - 1e-6
            if at_lo or at_hi:
                active.append(j)
                if (at_lo and pos_lo[j]) or (at_hi and pos_hi[j]):
                    by_position.append(j)
        diag = SlaveDiagnostics(
            status=status,
            unmet_momentum=unmet,
            unmet_norm=unmet_norm,
            iterations=result.iterations if result is not None else 0,
            solve_time_s=result.solve_time_s if result is not None else 0.0,
            active_bounds=tuple(active),
            saturated=saturated,
            fallback=fallback,
            feedback_qd=feedback_qd,
            violations=violations,
            position_bound_joints=tuple(by_position),
        )
        return SlaveCommand(qd=qd, increment=increment, diagnostics=diag)


def _shifted(bounds: CycleBounds, offset: FloatArray) -> CycleBounds:
    """The interval left for the QP once ``offset`` is added to its solution."""
    return CycleBounds(
        lower=bounds.lower - offset,
        upper=bounds.upper - offset,
        position_lower=bounds.position_lower,
        position_upper=bounds.position_upper,
        conflict=bounds.conflict,
    )


__all__ = ["Compensator", "CompensatorState", "SlaveCommand", "SlaveDiagnostics", "SlaveInputs"]
