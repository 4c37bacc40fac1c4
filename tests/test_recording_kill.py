"""A recording whose service was killed (SIGKILL, the watchdog, power loss) is still read.

The real service (``rsi-controller run --record``) against the emulator in real time, parts
closed every 0.8 s so that a few are complete within seconds, killed with SIGKILL while a part
is open; then the recording is read (the report on a torn recording: ``test_recorder.py``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml
from e2e_helpers import REPO, write_cell

from rsi_controller.recording import (
    LINKS,
    RecordingCutShort,
    cut_short,
    read_recording,
    recording_parts,
)


def _spawn(args: list[str], stderr: int | None = subprocess.DEVNULL) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=stderr,
        text=True,
    )


def _kill_while_a_part_is_open(recording: Path, complete: int) -> subprocess.Popen[str]:
    """Start the service and the emulator, SIGKILL the service once ``complete`` parts are
    closed and the next one holds at least a row group; returns the killed service."""
    cell = write_cell(recording.parent, rest_s=30.0)
    data = yaml.safe_load(cell.source.read_text())
    data["service"].update({"record_part_s": 0.8, "record_max_cycles": 20})
    cell.source.write_text(yaml.safe_dump(data, sort_keys=False))
    controller = _spawn(
        ["-m", "rsi_controller.cli", "run", str(cell.source), "--record", str(recording)],
        stderr=subprocess.PIPE,
    )
    emulator = None
    try:
        assert controller.stderr is not None
        for line in iter(controller.stderr.readline, ""):
            if "listening" in line:
                break
        emulator = _spawn(
            ["-m", "rsi_emulator", str(cell.source), "--realtime", "--duration", "60"]
        )
        for _ in range(600):
            parts = recording_parts(recording)
            last = parts[-1]
            if (
                len(parts) > complete
                and last.exists()
                and cut_short(last)
                and last.stat().st_size > 1000
            ):
                break
            assert controller.poll() is None, "the service ended before it was killed"
            time.sleep(0.05)
        controller.send_signal(signal.SIGKILL)
        controller.wait(timeout=10)
    finally:
        for proc in (controller, emulator):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    return controller


def test_a_killed_service_leaves_a_recording_read_up_to_its_torn_part(tmp_path: Path):
    recording = tmp_path / "killed.controller.parquet"
    controller = _kill_while_a_part_is_open(recording, complete=2)
    assert controller.returncode == -signal.SIGKILL
    parts = recording_parts(recording)
    torn = [p for p in parts if cut_short(p)]
    assert torn and torn[-1] == parts[-1], "the part being written when killed has no footer"
    complete_rows = sum(pq.ParquetFile(p).metadata.num_rows for p in parts if p not in torn)
    assert complete_rows > 0

    with pytest.warns(RecordingCutShort) as caught:
        header, rows = read_recording(recording)
    messages = [str(w.message) for w in caught if issubclass(w.category, RecordingCutShort)]
    assert any(parts[-1].name in m and "are lost" in m for m in messages), messages
    assert rows.size == complete_rows  # every complete part, in order
    assert header["cell"]
    for k in range(len(LINKS)):
        ipoc = rows["ipoc"][rows["link"] == k]
        assert ipoc.size and (ipoc[1:] > ipoc[:-1]).all()
