"""The start-up set-up: each item reported once with what was granted, nothing asked silently."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest

from rsi_controller.config import ConfigError, default_cell_path, load_cell
from rsi_controller.service.realtime import (
    CPU_DMA_LATENCY,
    RealtimeSetup,
    _poll_window,
    event_loop_choice,
)

CELL = load_cell(default_cell_path())


def cell_with(**realtime: object):  # type: ignore[no-untyped-def]
    rt = dataclasses.replace(CELL.service.realtime, **realtime)
    return dataclasses.replace(CELL, service=dataclasses.replace(CELL.service, realtime=rt))


def test_each_item_is_reported_once_with_what_was_granted() -> None:
    lines: list[tuple[str, dict]] = []
    # Memory locking of the test process itself is not wanted here; the rest as in the cell.
    setup = RealtimeSetup(cell_with(lock_memory=False, gc_freeze=False, event_loop="asyncio"))
    try:
        setup.apply(lambda event, **fields: lines.append((event, fields)))
    finally:
        setup.close()
    assert [e for e, _ in lines] == ["realtime"]
    fields = lines[0][1]
    for item in (
        "lock_memory",
        "cpu_dma_latency",
        "cpu_affinity",
        "sched_fifo",
        "poll_window",
        "gc_freeze",
    ):
        report = fields[item]
        assert report.get("asked", True) is False or isinstance(report["granted"], bool)
        if report.get("asked", True) and not report["granted"]:
            assert report["why"], item  # a refusal says why
            assert item in fields["denied"]
    assert fields["lock_memory"] == {"asked": False}
    assert fields["event_loop"]["loop"] == "asyncio"
    dma = fields["cpu_dma_latency"]
    assert dma["granted"] == os.access(CPU_DMA_LATENCY, os.W_OK)
    assert fields["level"] == ("warning" if fields["denied"] else "info")


def test_the_poll_window_runs_only_under_sched_fifo(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The window runs exactly when the reply path is SCHED_FIFO, set by the set-up or inherited
    (as bench_latency and a unit's CPUSchedulingPolicy give it); the time-shared default cell
    runs none and warns of nothing; a refused SCHED_FIFO that was asked for is a warning."""
    assert _poll_window(0.3, True, asked_fifo=False) == {"granted": True, "lead_ms": 0.3}
    refused = _poll_window(0.3, False, asked_fifo=True)
    assert refused["asked"] is True and refused["granted"] is False and refused["why"]
    assert _poll_window(0.3, False, asked_fifo=False)["asked"] is False
    assert _poll_window(0.0, True, asked_fifo=True) == {"asked": False}
    lines: list[tuple[str, dict]] = []
    cell = cell_with(
        lock_memory=False,
        gc_freeze=False,
        event_loop="asyncio",
        poll_lead_ms=0.3,
        sched_fifo_priority=0,
    )
    setup = RealtimeSetup(cell)
    try:
        report = setup.apply(lambda event, **fields: lines.append((event, fields)))
    finally:
        setup.close()
    assert report["poll_window"]["granted"] is (os.sched_getscheduler(0) == os.SCHED_FIFO)
    assert "poll_window" not in lines[0][1]["denied"]
    # The service itself, time-shared and then under an inherited SCHED_FIFO (where permitted):
    # the window in its final summary exactly when it ran SCHED_FIFO. (Imported here: another
    # test's subprocess imports this module without tests/ on its path.)
    from e2e_helpers import write_cell

    source = write_cell(tmp_path, realtime={"poll_lead_ms": 0.3, "sched_fifo_priority": 0}).source
    script = (
        "import os, sys\n"
        "from rsi_controller.config import load_cell\n"
        "from rsi_controller.service import runtime\n"
        "if sys.argv[1] == 'fifo':\n"
        "    try:\n"
        "        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))\n"
        "    except OSError:\n"
        "        pass\n"
        "fifo = os.sched_getscheduler(0) == os.SCHED_FIFO\n"
        f"final = runtime.run_service(load_cell({str(source)!r}), max_duration_s=0.3)\n"
        "print('FIFO', fifo, 'WINDOW', 'poll_window' in final)\n"
    )
    for policy in ("other", "fifo"):
        proc = subprocess.run(
            [sys.executable, "-c", script, policy], capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        line = proc.stdout.strip().splitlines()[-1].split()
        assert line[0] == "FIFO" and line[2] == "WINDOW", line
        assert line[3] == line[1], (policy, line)
        if policy == "other":
            assert line[1] == "False"


def test_the_event_loop_falls_back_to_asyncio_only_without_uvloop() -> None:
    factory, report = event_loop_choice("asyncio")
    assert factory is None and report["loop"] == "asyncio"
    factory, report = event_loop_choice("uvloop")
    try:
        import uvloop
    except ImportError:
        assert factory is None and report == {
            "granted": False,
            "loop": "asyncio",
            "why": "uvloop not installed",
        }
    else:
        assert factory is uvloop.new_event_loop and report["loop"] == "uvloop"


def test_a_wrong_event_loop_name_is_a_clear_config_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    text = default_cell_path().read_text().replace("event_loop: uvloop", "event_loop: trio")
    (tmp_path / "cell.yaml").write_text(text)
    with pytest.raises(ConfigError, match="event_loop"):
        load_cell(tmp_path / "cell.yaml")


def test_locked_memory_does_not_read_in_every_mapped_page() -> None:
    """mlockall locks what is resident and what is touched later, not every mapped page: the
    service's libraries map far more than it uses, and reading all of it in took 0.4 s of
    start-up here (seconds under load) and the memory of the whole mapping."""
    script = (
        "import re, json\n"
        "import numpy, scipy.linalg, pinocchio, clarabel\n"
        "from rsi_controller.service import realtime\n"
        "def vm():\n"
        "    s = open('/proc/self/status').read()\n"
        "    return {k: int(re.search(k + r':\\s+(\\d+)', s).group(1)) for k in ('VmSize', 'VmRSS')}\n"
        "before = vm()\n"
        "lock = realtime._lock_memory()\n"
        "print(json.dumps({'before': before, 'after': vm(), 'lock': lock}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    lock = result["lock"]
    if not lock["granted"]:  # an unprivileged run: it must say why
        assert "RLIMIT_MEMLOCK" in lock["why"] or "mlockall" in lock["why"]
        return
    before, after = result["before"], result["after"]
    mapped_not_resident = before["VmSize"] - before["VmRSS"]
    assert after["VmRSS"] - before["VmRSS"] < 0.25 * mapped_not_resident
    assert lock["on_fault"] is True


@pytest.mark.parametrize("fifo_from", ["config", "inherited"])
def test_the_service_threads_run_real_time_just_below_the_reply_path(tmp_path, fifo_from) -> None:  # type: ignore[no-untyped-def]
    """A thread left time-shared (at the parent's nice) that holds the GIL when a packet
    arrives keeps the SCHED_FIFO reply path waiting for as long as the host's other work keeps
    that thread off a CPU: soaks under load saw packets wait 11-22 ms in the socket with the
    emulator on time. The recorder's and the log writer's threads (started before the set-up)
    must run real-time too, one priority below the reply path so that it still preempts them."""
    script = (
        "import json, os, sys\n"
        "from pathlib import Path\n"
        "config_priority = 10\n"
        "if sys.argv[2] == 'inherited':\n"
        "    # As chrt or a unit's CPUSchedulingPolicy give it: before any thread starts, so\n"
        "    # every thread inherits priority 10; the cell asks for nothing.\n"
        "    config_priority = 0\n"
        "    try:\n"
        "        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))\n"
        "    except OSError:\n"
        "        pass\n"
        "from rsi_controller.service.logs import QueuedWriter\n"
        "from rsi_controller.service.recorder import Recorder\n"
        "from tests.test_service_realtime import cell_with\n"
        "from rsi_controller.service.realtime import RealtimeSetup\n"
        "recorder = Recorder(Path(sys.argv[1]) / 'r.controller.parquet')\n"
        "writer = QueuedWriter(open(os.devnull, 'w'))\n"
        "lines = []\n"
        "setup = RealtimeSetup(cell_with(sched_fifo_priority=config_priority, lock_memory=False,\n"
        "    gc_freeze=False, cpu_dma_latency=False, event_loop='asyncio'))\n"
        "report = setup.apply(lambda event, **f: lines.append(f))\n"
        "def policy(tid):\n"
        "    return [os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority]\n"
        "threads = {'recorder': recorder._thread.native_id, 'writer': writer._thread.native_id}\n"
        "out = {'report': report, 'main': policy(0),\n"
        "       'threads': {k: policy(t) for k, t in threads.items()}}\n"
        "setup.close(); recorder.close(); writer.close()\n"
        "print(json.dumps(out))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path), fifo_from],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
        cwd=default_cell_path().parents[1],
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    report = result["report"]
    if result["main"][0] != os.SCHED_FIFO:  # without CAP_SYS_NICE: nothing raised, and said so
        assert report["helper_threads"] == (
            {"granted": False, "why": "no SCHED_FIFO for the service"}
            if fifo_from == "config"
            else {"asked": False}
        )
        return
    assert result["main"] == [os.SCHED_FIFO, 10]
    assert result["threads"] == {"recorder": [os.SCHED_FIFO, 9], "writer": [os.SCHED_FIFO, 9]}
    assert report["helper_threads"]["granted"] is True
    assert report["helper_threads"]["priority"] == 9
    assert {"recorder", "log-writer"} <= set(report["helper_threads"]["threads"])


def test_the_gil_is_handed_over_within_half_a_millisecond_while_running() -> None:
    """A helper thread holding the GIL keeps it up to ``sys.getswitchinterval()`` (5 ms by
    default) before the reply path can take it; the set-up shortens it for the run and gives
    the old value back on close."""
    before = sys.getswitchinterval()
    setup = RealtimeSetup(cell_with(lock_memory=False, gc_freeze=False, event_loop="asyncio"))
    try:
        report = setup.apply(lambda event, **fields: None)
        assert sys.getswitchinterval() == pytest.approx(0.0005)
        assert report["switch_interval"] == {
            "granted": True,
            "ms": 0.5,
            "was_ms": round(before * 1e3, 3),
        }
    finally:
        setup.close()
    assert sys.getswitchinterval() == before
