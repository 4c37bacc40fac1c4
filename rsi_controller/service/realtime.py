"""The process set-up the reply path needs, done once at start-up and reported with what was granted.

Each step is best effort (the service runs without it, slower in the tails) and is logged once in
the ``realtime`` line, with what was asked, what was granted and why not:

* ``lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``, so no page the process
  has used is paged out and faulted back in on the reply path (the systemd unit grants
  ``LimitMEMLOCK=infinity``). ONFAULT: pages are locked as they are touched, not all read in
  first (the mapped libraries are three times what the service uses).
  Attempted only with an unlimited ``RLIMIT_MEMLOCK`` or as root: under a finite limit
  ``MCL_FUTURE`` would make a later allocation fail once the limit is reached.
* ``cpu_dma_latency``: ``/dev/cpu_dma_latency`` held at 0 us for the life of the process (the
  request lasts while the file stays open): idle CPUs no longer sleep in deep C-states, so a
  packet's wake-up is fast (docs/design.md section 6: paced round trip 181 -> 34 us median).
  Needs write access to the device (root, or a udev rule on the sensor PC).
* ``cpu_affinity`` and ``sched_fifo_priority`` as configured (``CAP_SYS_NICE`` /
  ``LimitRTPRIO`` for SCHED_FIFO).
* ``helper_threads``: with the reply path under SCHED_FIFO (granted here or inherited), the
  service's other Python threads (the recorder's writer, the log writer, the metrics server;
  started before the set-up, so time-shared at the parent's nice, or at the reply path's own
  priority when SCHED_FIFO was inherited) go to SCHED_FIFO one priority below the reply path. A
  thread holding the GIL when a packet arrives keeps the reply path waiting until it runs
  again: time-shared, that is as long as the host's other work keeps it off a CPU (a soak at
  load average 5: the reply path 16 ms in ``futex`` while the recorder's thread, nice 10, was
  runnable and got 10 ms of CPU in 90). One below: the reply path still preempts them on a
  shared core.
* ``poll_window``: the poll window before each KRC packet is due (``poll_lead_ms``,
  service/poll_window.py) runs only with the reply path under SCHED_FIFO (set here or
  inherited). Its spin is bounded, but
  time-shared it takes the CPU from whatever shares the core, and on a machine where the packet's
  sender shares it too the worst runs had more late replies with the window on (docs/design.md
  section 6); under SCHED_FIFO on the sensor PC it holds nobody up.
* ``switch_interval``: ``sys.setswitchinterval`` 0.5 ms while running (given back on close): a
  thread holding the GIL keeps it up to that long before the waiting reply path may take it
  (5 ms by default, almost half a 12 ms cycle).
* ``gc_freeze``: start-up objects out of the collector's generations (a full collection with the
  start-up history costs 15-26 ms, more than a cycle).
* ``event_loop``: ``uvloop`` when configured and installed, else the standard asyncio loop
  (:func:`loop_factory`; the choice and its reason are in the same line).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import resource
import struct
import sys
import threading
from collections.abc import Callable
from typing import Any

from rsi_controller.config import CellConfig

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
#: How long a thread holding the GIL keeps it before a waiting one may take it (module doc).
SWITCH_INTERVAL_S = 0.0005

Log = Callable[..., None]


def _lock_memory() -> dict[str, Any]:
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
        return {
            "granted": False,
            "why": f"RLIMIT_MEMLOCK is {soft} bytes, not unlimited (LimitMEMLOCK=infinity)",
        }
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    # ONFAULT: resident pages and every page touched later stay in memory, without reading in
    # the whole of every mapped library first (0.4 s and 150 MB for this process).
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
        return {"granted": True, "on_fault": True}
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:  # a kernel before 4.4
        return {"granted": True, "on_fault": False}
    return {"granted": False, "why": f"mlockall: {os.strerror(ctypes.get_errno())}"}


class RealtimeSetup:
    """Applies the configured set-up; keeps what must stay held (the cpu_dma_latency request)."""

    def __init__(self, cell: CellConfig) -> None:
        self.config = cell.service.realtime
        self._dma_fd: int | None = None
        self._switch_interval_was: float | None = None
        self.report: dict[str, Any] = {}

    def apply(self, log: Log) -> dict[str, Any]:
        rt = self.config
        report: dict[str, Any] = {}
        report["lock_memory"] = _lock_memory() if rt.lock_memory else {"asked": False}
        report["cpu_dma_latency"] = (
            self._hold_dma_latency() if rt.cpu_dma_latency else {"asked": False}
        )
        if rt.cpu_affinity:
            try:
                os.sched_setaffinity(0, set(rt.cpu_affinity))
                report["cpu_affinity"] = {"granted": True, "cpus": sorted(os.sched_getaffinity(0))}
            except (OSError, AttributeError) as exc:
                report["cpu_affinity"] = {"granted": False, "why": str(exc)}
        else:
            report["cpu_affinity"] = {"asked": False, "cpus": sorted(os.sched_getaffinity(0))}
        if rt.sched_fifo_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.sched_fifo_priority))
                report["sched_fifo"] = {"granted": True, "priority": rt.sched_fifo_priority}
            except (OSError, AttributeError) as exc:
                report["sched_fifo"] = {
                    "granted": False,
                    "why": f"{exc} (needs CAP_SYS_NICE / LimitRTPRIO in the systemd unit)",
                }
        else:
            report["sched_fifo"] = {"asked": False}
        # What the reply path runs under, set above or inherited (chrt, the unit's
        # CPUSchedulingPolicy): the helper threads and the poll window follow that.
        fifo_priority = _fifo_priority()
        if fifo_priority > 0:
            report["helper_threads"] = _helper_threads_to_fifo(max(1, fifo_priority - 1))
        elif rt.sched_fifo_priority > 0:
            report["helper_threads"] = {"granted": False, "why": "no SCHED_FIFO for the service"}
        else:
            report["helper_threads"] = {"asked": False}
        report["poll_window"] = _poll_window(
            rt.poll_lead_ms, fifo_priority > 0, asked_fifo=rt.sched_fifo_priority > 0
        )
        self._switch_interval_was = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        report["switch_interval"] = {
            "granted": True,
            "ms": SWITCH_INTERVAL_S * 1e3,
            "was_ms": round(self._switch_interval_was * 1e3, 3),
        }
        if rt.gc_freeze:
            gc.collect()
            gc.freeze()
            report["gc_freeze"] = {"granted": True, "frozen_objects": gc.get_freeze_count()}
        else:
            report["gc_freeze"] = {"asked": False}
        report["event_loop"] = event_loop_choice(rt.event_loop)[1]
        denied = [k for k, v in report.items() if v.get("asked", True) and not v.get("granted")]
        log("realtime", level="warning" if denied else "info", denied=denied, **report)
        self.report = report
        return report

    def _hold_dma_latency(self) -> dict[str, Any]:
        try:
            fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
        except OSError as exc:
            return {"granted": False, "why": f"{CPU_DMA_LATENCY}: {exc.strerror}"}
        try:
            os.write(fd, struct.pack("i", 0))
        except OSError as exc:
            os.close(fd)
            return {"granted": False, "why": f"{CPU_DMA_LATENCY}: {exc.strerror}"}
        self._dma_fd = fd
        return {"granted": True, "us": 0}

    def close(self) -> None:
        """Release the cpu_dma_latency request and give the switch interval back (the other
        settings end with the process)."""
        if self._dma_fd is not None:
            os.close(self._dma_fd)
            self._dma_fd = None
        if self._switch_interval_was is not None:
            sys.setswitchinterval(self._switch_interval_was)
            self._switch_interval_was = None


def _poll_window(lead_ms: float, runs_fifo: bool, asked_fifo: bool) -> dict[str, Any]:
    """Whether the poll window may run: configured, and the reply path under SCHED_FIFO, set by
    this set-up or inherited (chrt, the unit's CPUSchedulingPolicy). A refusal is a warning only
    when SCHED_FIFO was asked for (the time-shared default cell is not warned about)."""
    if lead_ms <= 0:
        return {"asked": False}
    if runs_fifo:
        return {"granted": True, "lead_ms": lead_ms}
    return {
        "asked": asked_fifo,
        "granted": False,
        "why": "runs only under SCHED_FIFO (time-shared, its spin takes the CPU from others)",
    }


def _fifo_priority() -> int:
    """The calling thread's SCHED_FIFO priority; 0 when it is time-shared."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return 0
        return int(os.sched_getparam(0).sched_priority)
    except (OSError, AttributeError):  # no such call on this platform
        return 0


def _helper_threads_to_fifo(priority: int) -> dict[str, Any]:
    """Every other live Python thread to SCHED_FIFO at ``priority`` (module doc: why)."""
    me = threading.get_native_id()
    raised: list[str] = []
    refused: dict[str, str] = {}
    for thread in threading.enumerate():
        tid = thread.native_id
        if tid is None or tid == me or not thread.is_alive():
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:  # ended meanwhile: nothing left to hold the GIL
            continue
        except OSError as exc:
            refused[thread.name] = exc.strerror or str(exc)
            continue
        raised.append(thread.name)
    report: dict[str, Any] = {"granted": not refused, "priority": priority, "threads": raised}
    if refused:
        report["why"] = "; ".join(f"{name}: {why}" for name, why in refused.items())
    return report


def event_loop_choice(wanted: str) -> tuple[Callable[[], Any] | None, dict[str, Any]]:
    """The loop factory for ``asyncio.Runner`` (None: the standard loop) and its report."""
    if wanted == "uvloop":
        try:
            import uvloop
        except ImportError:
            return None, {"granted": False, "loop": "asyncio", "why": "uvloop not installed"}
        return uvloop.new_event_loop, {"granted": True, "loop": "uvloop"}
    return None, {"asked": False, "loop": "asyncio"}


__all__ = ["CPU_DMA_LATENCY", "SWITCH_INTERVAL_S", "RealtimeSetup", "event_loop_choice"]
