"""The start-up set-up: each item reported once with what was granted, nothing asked silently."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest

from rsi_controller.config import ConfigError, default_cell_path, load_cell
from rsi_controller.service.realtime import CPU_DMA_LATENCY, RealtimeSetup, event_loop_choice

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
    for item in ("lock_memory", "cpu_dma_latency", "cpu_affinity", "sched_fifo", "gc_freeze"):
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
