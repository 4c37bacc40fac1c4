"""Each link's next command computed ahead, off the reply path, and used only if it still holds.

Right after a link's reply is sent (``ServiceCore.after_reply``), :func:`plan_ahead` computes the
command for that link's next packet: the master's task sample, the slave's model blocks, QP and
feedback (with observer, homing and preview when the cell has them), and the guard, all without
committing anything: a guard proposal, the compensator put back to the state it had
(``Compensator.state``/``restore``: everything a step carries, control/carry.py).

Only the computation is taken ahead, never a check. When the packet comes, ``_decide`` runs
every per-packet check and bookkeeping step first, exactly as without compute ahead (link
state, master watch, re-sync of commanded vs measured from Delay, the servo model's prediction
and following check, preconditions, the waiting/stopped/stop-ramp branches); only in its plain
motion branch does :func:`use_ahead` offer the command computed ahead, and only if everything
it was computed from is still so. Compute ahead happens only in the plain steady running state
(:func:`nominal`): not while waiting, degraded, stopping or in fault, not while any arm ramps
or a stop is planned, not while a KRC was caught not following, the compensator failed or the
solver fell back, not while the master's packets are missing (master watch) or a link is down,
and not for a packet whose IPOC is not the next expected one or whose Delay rose (a cycle lost
or late, so the commanded position is re-synced). What it was computed from, checked on use:
the guard's commanded state (by identity: every change makes a new array), the task time, the
master's state as the slave sees it, the KRC clock, the camera's estimator revision and health,
the feedback scale and the compensator's revision (a new one at every step, so any step
between plan and use is seen). Otherwise the full path runs, counted per link: used, missed
(computed, no longer holds), absent (none computed). The replies are byte for byte the full
path's (``tests/test_service_compute_ahead.py``), also with the optional controller features on.
"""

from __future__ import annotations

import dataclasses
import traceback
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from rsi_controller.control.compensator import CompensatorState, SlaveCommand
from rsi_controller.protocol.rsi import LATE_FRACTION, KrcPacket
from rsi_controller.service.guard import GuardResult, Proposal
from rsi_controller.service.replan import replan_after_reply
from rsi_controller.service.safety import State

if TYPE_CHECKING:
    from rsi_controller.service.core import Channel, ServiceCore

FloatArray = NDArray[np.float64]


@dataclass
class AheadCounts:
    used: int = 0  # packets answered from the command computed ahead
    missed: int = 0  # a command was computed ahead but no longer held: full path
    absent: int = 0  # none was ready (not computed in this state, or thrown away)
    failures: int = 0  # computing ahead raised: off for this link from then on (full path)


#: The per-packet outcomes among the counts (the metric's label values).
OUTCOMES = ("used", "missed", "absent")


@dataclass
class Ahead:
    """A link's next command, computed right after its reply went out (off the reply path)."""

    ipoc: int  # the packet it is for: the next one of the regular stream
    delay: int | None  # the KRC's Delay then: a rise means a cycle lost or late (re-sync)
    proposal: Proposal  # the guarded command, committed on use
    basis: tuple[Any, ...]  # the rest of what it was computed from (see _basis)
    task_t: float = 0.0  # master: the task time it samples
    master: tuple[FloatArray, FloatArray] | None = None  # slave: the master state it took
    master_task_t: float | None = None  # slave: the task time it took (the preview's input)
    krc_now_s: float = 0.0  # slave: the KRC time it took (camera freshness, estimate)
    compensator_revision: int | None = None  # slave: the compensator's state it started from
    compensator_after: CompensatorState | None = None
    command: SlaveCommand | None = None
    feedback_scale: float = 0.0


def nominal(core: ServiceCore, ch: Channel) -> bool:
    """The plain steady running state: nothing the safety work tracks is off."""
    mon = ch.monitor
    return (
        ch.ahead_counts.failures == 0
        and core.safety.state == State.RUNNING
        and not core.safety.ramping
        and core._stop is None
        and not core._not_following
        and not core._compensator_failed
        and core.solver_failures == 0
        and core.master_watch.master_streaming
        and mon.ipoc_step is not None
        and mon.last_ipoc is not None
        and all(
            c.monitor.up and c.guard.started and c.sync is not None and not c.guard.ramping
            for c in core.channels.values()
        )
    )


def _basis(core: ServiceCore, ch: Channel) -> tuple[Any, ...]:
    """The state a command is computed from, besides its own inputs: all must be unchanged."""
    sync = ch.sync
    common = (
        core.safety.state,
        ch.guard.q_cmd,  # compared by identity: every change of the guard makes a new array
        ch.guard.qd_cmd,
        ch.guard.q_start,
        None if sync is None else sync.unapplied_cycles,
    )
    if ch.link.role == "master":
        return (*common, core.task_t, core.task_done)
    return (
        *common,
        core.estimator.revision,
        core.camera_sequence.restarts,
        core.camera_ok,
        core.feedback_scale,
        core.unmet_n,
    )


def plan_ahead(core: ServiceCore, name: str) -> None:
    """Compute ``name``'s command for its next packet now, without committing anything.

    The slave's command takes the master's state its next packet will most likely see: the
    master's own command computed ahead, if there is one (both KRCs send at the same instant).
    """
    ch = core.channels[name]
    ch.ahead = None
    if not nominal(core, ch) or ch.sync is None:
        return
    mon, guard = ch.monitor, ch.guard
    assert mon.last_ipoc is not None and mon.ipoc_step is not None
    ipoc, delay, dt = mon.last_ipoc + mon.ipoc_step, ch.sync.seen_delay, ch.link.cycle_s
    if ch.link.role == "master":
        t = core.task_t + dt  # as _master_velocity advances it
        if not core.stream_master or core.task_done or t >= core.task.duration_s:
            return
        q_next, _, _ = core.task.sample(t)
        qd = (np.asarray(q_next) - guard.q_cmd) / dt
        ch.ahead = Ahead(ipoc, delay, guard.propose(qd), _basis(core, ch), task_t=t)
        return
    master = core.channels[core.cell.master.name]
    task_t = core.task_t if core.stream_master else None
    if core.stream_master and master.ahead is not None:
        q_master, qd_master = master.ahead.proposal.q_cmd, master.ahead.proposal.qd_cmd
        task_t = master.ahead.task_t
    else:
        q_master, qd_master = core._master_state()  # pure while the master streams (nominal)
    krc_now_s = core.krc_clock.now_s + (ipoc - mon.last_ipoc) / 1000.0  # as KrcClock.advance
    scale = core._next_feedback_scale(dt)
    before = core.compensator.state()
    try:
        cmd = core._slave_step(ch, (q_master, qd_master), krc_now_s, scale, task_t)
        after = core.compensator.state()
    finally:
        _put_back(core, before)  # its copies are handed back: only its revision is kept
    if cmd.diagnostics.fallback:
        return  # a failing solver is counted and judged on the full path
    ch.ahead = Ahead(
        ipoc,
        delay,
        guard.propose(np.asarray(cmd.qd, dtype=float)),
        _basis(core, ch),
        master=(q_master, qd_master),
        master_task_t=task_t,
        krc_now_s=krc_now_s,
        compensator_revision=before.revision,
        compensator_after=after,
        command=cmd,
        feedback_scale=scale,
    )


def _put_back(core: ServiceCore, before: CompensatorState) -> None:
    try:
        core.compensator.restore(before, last_use=True)
    except Exception as exc:
        # The controller's state is no longer known: the session must not go on with it.
        core.internal_error(f"compute ahead could not restore the compensator: {exc!r}")
        raise


def _holds(core: ServiceCore, ch: Channel, ahead: Ahead, packet: KrcPacket) -> bool:
    """Whether the command computed ahead is what the full path would compute for ``packet``.

    Called after every per-packet check of ``_decide`` has run on it."""
    if (
        packet.ipoc != ahead.ipoc
        or packet.delay != ahead.delay
        or packet.axis_actual is None
        or ahead.proposal.from_q_cmd is not ch.guard.q_cmd
    ):
        return False
    if ch.link.role == "slave":
        core._update_camera(core.krc_clock.now_s)  # as _slave_velocity does first
    if not nominal(core, ch) or not _same_basis(ahead.basis, _basis(core, ch)):
        return False
    if ch.link.role == "master":
        return ahead.task_t == core.task_t + ch.link.cycle_s
    assert ahead.master is not None and ahead.compensator_revision is not None
    q_master, qd_master = core._master_state()  # pure: the master streams (nominal)
    return (
        ahead.krc_now_s == core.krc_clock.now_s
        and ahead.master_task_t == (core.task_t if core.stream_master else None)
        and ahead.feedback_scale == core._next_feedback_scale(ch.link.cycle_s)
        and _same(q_master, ahead.master[0])
        and _same(qd_master, ahead.master[1])
        and core.compensator.revision == ahead.compensator_revision
    )


def use_ahead(
    core: ServiceCore, ch: Channel, ahead: Ahead | None, packet: KrcPacket
) -> GuardResult | None:
    """The guarded command computed ahead, committed, if it still holds; None: full path."""
    if ahead is None:
        ch.ahead_counts.absent += 1
        return None
    if not _holds(core, ch, ahead, packet):
        ch.ahead_counts.missed += 1
        return None
    ch.ahead_counts.used += 1
    result = ch.guard.commit(ahead.proposal)
    if ch.link.role == "master":
        core.task_t = ahead.task_t
    else:
        assert ahead.command is not None and ahead.compensator_after is not None
        # The state computed ahead is this Ahead's alone and the Ahead is spent (``_decide``
        # cleared it): its arrays are taken over without a second copy.
        core.compensator.restore(ahead.compensator_after, last_use=True)
        ahead.compensator_after = None
        core.feedback_scale = ahead.feedback_scale
        core._take_slave_diagnostics(ahead.command)
    return result


def after_reply(core: ServiceCore, name: str, latency_s: float) -> None:
    """Compute the link's next command ahead, unless the service is behind; the servo
    model's next prediction and the slave's identification update in any case (the next step
    would do them first: see ``ServoTracker.prepare``, ``Compensator.identify_deferred``)."""
    ch = core.channels[name]
    if ch.sync is not None and ch.sync.tracker is not None:
        # The servo model's prediction for the next packet's following check, known now.
        ch.sync.tracker.prepare()
    if ch.link.role == "slave":
        _identify(core)
        replan_after_reply(core)
    if latency_s > LATE_FRACTION * ch.link.cycle_s:
        # Behind (a stall, a starved CPU): the next packet will likely not be the one
        # expected, and a command computed ahead would be work thrown away.
        ch.ahead = None
        return
    replan(core, name)


def _identify(core: ServiceCore) -> None:
    """The identifier's update for the frame the slave's last step deferred: committed state,
    not a guess (the next step would run it first), so a failure is the compensator's."""
    if core._compensator_failed:
        return
    try:
        core.compensator.identify_deferred()
    except Exception as exc:
        core._compensator_failed = True  # a stop then ramps the slave without it
        core._fault(
            "internal_error",
            f"identification: {type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(limit=5),
        )


def replan_slave(core: ServiceCore) -> None:
    """A new tracking frame: the slave's command computed ahead is computed again, if any."""
    if core.channels[core.cell.slave.name].ahead is not None:
        replan(core, core.cell.slave.name)


def replan(core: ServiceCore, name: str) -> None:
    try:
        plan_ahead(core, name)
    except Exception as exc:  # the full path answers from now on; a bug here must be seen
        ch = core.channels[name]
        ch.ahead = None
        ch.ahead_counts.failures += 1
        core.log(
            "compute_ahead_failed",
            link=name,
            error=repr(exc),
            traceback=traceback.format_exc(limit=8),
            level="error",
        )


def ahead_summary(core: ServiceCore) -> dict[str, dict[str, Any]]:
    return {name: dataclasses.asdict(ch.ahead_counts) for name, ch in core.channels.items()}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return a is b or bool(np.array_equal(a, b))
    return bool(a == b)


def _same_basis(a: tuple[Any, ...], b: tuple[Any, ...]) -> bool:
    # The guard's arrays by identity (a change is a new array), the rest by value.
    return a[1] is b[1] and a[2] is b[2] and all(_same(x, y) for x, y in zip(a, b, strict=True))
