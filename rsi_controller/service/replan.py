"""The preview re-planned from the measured state, in a process of its own, off the reply path.

With ``preview.replan`` the slave's plan is not made once from the start pose: every
``preview.commit_s`` of task time, once the slave's reply is out, the service sends the slave's
state (pose, rate, the feedback's momentum target, the plan in use) to a planning process,
which solves one ``horizon_s`` window from it (``control/preview.replan_preview``, tens of
milliseconds); the next reply after it came back installs it, and the per-cycle QP tracks the
newest plan. Each command is still the per-cycle QP's, checked by the limits and the guard.

Why a process, not a thread: the window's model evaluations and its Clarabel solve hold the GIL
for milliseconds at a time, and the realtime set-up puts every other Python thread of the
service on SCHED_FIFO just below the reply path (``service/realtime.py``); a process started
before that set-up keeps the normal policy, and the reply path never waits for it
(``benchmarks/bench_replan.py`` measures the step with neither, a thread and the process).

Time is the task's (the slave's cycle clock), never the wall clock: a plan that comes back more
than ``commit_s`` of task time after its request is late and thrown away, as is one the solver
failed; the plan in use then goes on until it runs out or goes stale, and the plain per-cycle
QP runs (all counted: ``solver.replan`` and ``solver.preview`` in the summary).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

import numpy as np

from rsi_controller.config import CellConfig
from rsi_controller.control.limits import LimitArrays
from rsi_controller.control.preview import (
    PreviewPlan,
    ReplanRequest,
    no_plan,
    preview_settings,
    replan_preview,
)
from rsi_controller.control.task import MasterTask
from rsi_controller.dynamics import CellModel
from rsi_controller.service.safety import State

#: The states in which the master follows its task, so a plan of the task applies.
_PLANNING = (State.RUNNING, State.DEGRADED)

if TYPE_CHECKING:
    from rsi_controller.service.core import ServiceCore

#: What the planning process sends once it can plan, and how long the service waits for it.
READY = "ready"
READY_TIMEOUT_S = 60.0

Answer = tuple[PreviewPlan | None, float]  # the plan (None: the solver failed), compute time


def plan_from(
    cell: CellConfig, task: MasterTask, model: CellModel, request: ReplanRequest
) -> Answer:
    """One re-plan, timed: what the planning process does per request."""
    started = time.perf_counter()
    try:
        plan = replan_preview(
            model,
            task,
            LimitArrays.from_limits(cell.limits.slave),
            cell.controller.variant,
            request,
            cell.slave.cycle_s,
            preview_settings(cell),
            cell.controller.feedback_leak_per_s,
        )
    except Exception:
        plan = None
    return plan, time.perf_counter() - started


def _serve(conn: Connection, cell: CellConfig, task: MasterTask) -> None:
    """The planning process: one request at a time, until the service closes the pipe."""
    with contextlib.suppress(OSError, AttributeError):
        # Never above the service's own threads, whatever it was started from. Not niced
        # either: beside a busy lockstep emulator a plan at nice +10 came back too late for
        # commit_s in 23 of 85 and 35 of 71 requests.
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    model = CellModel(cell.model, gravity=True)
    with contextlib.suppress(EOFError, OSError, KeyboardInterrupt):
        conn.send(READY)
        while True:
            request = conn.recv()
            conn.send(plan_from(cell, task, model, request))


class PlanWorker:
    """The planning process and its pipe (spawned: no state of the service's is inherited)."""

    def __init__(self, cell: CellConfig, task: MasterTask) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_serve, args=(child, cell, task), name="rsi-preview-planner", daemon=True
        )
        self._process.start()
        child.close()
        # The spawned interpreter imports the model first (seconds): the service starts once
        # it can plan, as it does after planning a whole task, before any link is up.
        if not self._conn.poll(READY_TIMEOUT_S) or self._conn.recv() != READY:
            self.close()
            raise RuntimeError(
                f"the preview's planning process was not ready in {READY_TIMEOUT_S:g} s"
            )

    def submit(self, request: ReplanRequest) -> None:
        self._conn.send(request)

    def answer(self) -> Answer | None:
        """The answer to the last request if it is there (never waits)."""
        if not self._conn.poll():
            return None
        answer: Answer = self._conn.recv()
        return answer

    @property
    def alive(self) -> bool:
        return self._process.is_alive()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._conn.close()
        self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=1.0)


@dataclass
class ReplanCounts:
    requested: int = 0
    installed: int = 0
    late: int = 0  # came back more than the deadline after the request: thrown away
    failed: int = 0  # the solver failed: nothing to install
    worker_lost: bool = False  # the planning process died: no more plans (per-cycle QP)


class Replanner:
    """When to ask for a re-plan and which answers to install; time is the task's."""

    def __init__(self, worker: Any, every_s: float, deadline_s: float) -> None:
        self.worker = worker  # submit(request), answer() -> Answer | None, alive
        self.every_s = every_s
        self.deadline_s = deadline_s
        self.counts = ReplanCounts()
        self._asked_at: float | None = None  # task time of the outstanding request
        self._next_s = -float("inf")
        self._compute_s: list[float] = []

    def take(self, t_s: float) -> PreviewPlan | None:
        """The plan to install now, if one came back in time (counted either way)."""
        if self._asked_at is None:
            return None
        answer: Answer | None = self.worker.answer()
        if answer is None:
            if not self.worker.alive:
                self.counts.worker_lost = True
                self._asked_at = None
            return None
        plan, compute_s = answer
        asked_at, self._asked_at = self._asked_at, None
        self._compute_s.append(compute_s)
        if t_s - asked_at > self.deadline_s:
            self.counts.late += 1
            return None
        if plan is None:
            self.counts.failed += 1
            return None
        self.counts.installed += 1
        return plan

    @property
    def waiting(self) -> bool:
        """A request is out and its answer not taken yet."""
        return self._asked_at is not None

    def due(self, t_s: float) -> bool:
        return self._asked_at is None and not self.counts.worker_lost and t_s >= self._next_s

    def ask(self, request: ReplanRequest, t_s: float) -> None:
        self.worker.submit(request)
        self._asked_at = t_s
        self._next_s = t_s + self.every_s
        self.counts.requested += 1

    def summary(self) -> dict[str, Any]:
        c = np.asarray(self._compute_s) * 1e3
        return {
            "requested": self.counts.requested,
            "installed": self.counts.installed,
            "late": self.counts.late,
            "failed": self.counts.failed,
            "worker_lost": self.counts.worker_lost,
            "compute_ms_p50": round(float(np.median(c)), 2) if c.size else None,
            "compute_ms_max": round(float(c.max()), 2) if c.size else None,
        }

    def close(self) -> None:
        close = getattr(self.worker, "close", None)
        if close is not None:
            close()


def replanner_for(core: ServiceCore) -> Replanner | None:
    """The core's re-planner when its cell re-plans a streamed task's preview, else None."""
    pv = core.cell.preview
    comp = core.compensator
    if comp.preview is None or not comp.preview.replanning:
        return None
    return Replanner(PlanWorker(core.cell, core.task), pv.commit_s, pv.commit_s)


def replan_after_reply(core: ServiceCore) -> None:
    """After the slave's reply: install a plan that came back in time, ask for the next one
    from the slave's committed state (only while plainly running)."""
    rp = core.replanner
    if rp is None or core._compensator_failed:
        return
    t = core.task_t
    slave = core.channels[core.cell.slave.name]
    plan = rp.take(t)
    tracker = core.compensator.preview
    if core.task_done or core.safety.ramping or core.safety.state not in _PLANNING:
        # The task time stands still: a plan would give the same cycle's rate on and on.
        if tracker is not None and tracker.plan.cycles > 0:
            core.compensator.install_plan(no_plan(slave.link.cycle_s))
        return
    if plan is not None:
        core.compensator.install_plan(plan)
    if not rp.due(t):
        return
    # The slave's next step takes the pose it is at now, at the next cycle's task time.
    request = core.compensator.replan_request(
        t + slave.link.cycle_s, slave.guard.q_cmd, slave.guard.qd_cmd
    )
    if request is not None:
        rp.ask(request, t)
