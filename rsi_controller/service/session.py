"""One controller run against the bundled emulator over real loopback UDP (demo, experiments).

The controller runs in this process on the cell's listen ports, exactly as ``rsi-controller
run`` does; the emulator runs as a separate process (``python -m rsi_emulator``, installed with
this package), as a KRC would be a separate machine. The controller is listening before the
emulator starts, the way the sensor PC must be before ``RSI_ON``. Controller-side variations
(mode, gains, variant) are applied to the in-memory cell; plant-side variations (model error,
faults, camera latency) are the emulator's scenario file. Every path handed to the emulator is
absolute, so it needs neither this process's working directory nor the repository.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rsi_controller.config import CellConfig
from rsi_controller.service import SessionError, logs
from rsi_controller.service.core import ServiceCore
from rsi_controller.service.recorder import SUFFIX, Recorder, recording_parts
from rsi_controller.service.runtime import Service


@dataclass(frozen=True)
class RunSpec:
    name: str
    cell: CellConfig  # the controller's cell (controller overrides applied)
    out_dir: Path
    duration_s: float
    seed: int = 1
    scenario: Path | None = None
    realtime: bool = False  # default lockstep
    emulator_args: tuple[str, ...] = ()
    # The service's core for this run (tests: a core that injects a fault or a stop request at
    # a point of the task); None: the standard one.
    core_factory: Callable[[CellConfig, Recorder], ServiceCore] | None = None
    # How long the service gets to stop by itself once the emulator has finished, before the
    # second stop request ends it (a stop ramps, then the slave damps for a few seconds).
    stop_grace_s: float = 10.0


@dataclass
class RunResult:
    name: str
    controller: dict[str, Any]  # the service's final summary
    emulator: dict[str, Any]  # the emulator's ground-truth summary
    recording: Path  # controller per-cycle telemetry
    truth: Path  # emulator per-cycle ground truth
    log: Path
    wall_s: float
    emulator_rc: int
    emulator_stderr: str


def emulator_command(spec: RunSpec, truth: Path, summary: Path) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "rsi_emulator",
        str(spec.cell.source.resolve()),
        "--realtime" if spec.realtime else "--lockstep",
        "--duration",
        f"{spec.duration_s:g}",
        "--seed",
        str(spec.seed),
        "--record",
        str(truth.resolve()),
        "--summary",
        str(summary.resolve()),
    ]
    if spec.scenario is not None:
        cmd += ["--scenario", str(spec.scenario.resolve())]
    return cmd + list(spec.emulator_args)


async def _run(spec: RunSpec, progress: Callable[[str], None] | None) -> RunResult:
    out = spec.out_dir
    out.mkdir(parents=True, exist_ok=True)
    rec_path = out / f"{spec.name}{SUFFIX}"
    truth = out / f"{spec.name}.truth.parquet"
    summary_path = out / f"{spec.name}.emulator.json"
    log_path = out / f"{spec.name}.log"
    # This run's own outputs, from a rerun (every part of its recording).
    for stale in (truth, summary_path, *recording_parts(rec_path)):
        stale.unlink(missing_ok=True)
    log_file = log_path.open("w", encoding="utf-8")
    writer = logs.configure("json", spec.cell.service.log_level, stream=log_file)
    recorder = Recorder(
        rec_path,
        chunk_rows=spec.cell.service.record_max_cycles,
        meta={"run": spec.name, "cell": str(spec.cell.source), "mode": spec.cell.controller.mode},
        part_s=spec.cell.service.record_part_s,
    )
    core = spec.core_factory(spec.cell, recorder) if spec.core_factory is not None else None
    service = Service(spec.cell, core=core, recorder=recorder)
    t0 = time.perf_counter()
    try:
        service.open()
        proc = await asyncio.create_subprocess_exec(
            *emulator_command(spec, truth, summary_path),
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
        )
        controller_task = asyncio.create_task(service.run())

        async def report_progress() -> None:
            while True:
                await asyncio.sleep(2.0)
                if progress is not None:
                    core = service.core
                    progress(
                        f"  {spec.name}: t={core.task_t:6.1f} s of the task, "
                        f"state {core.safety.state.value}, "
                        f"{time.perf_counter() - t0:5.1f} s wall"
                    )

        progress_task = asyncio.create_task(report_progress())
        assert proc.stderr is not None
        stderr_task = asyncio.create_task(proc.stderr.read())
        rc = await proc.wait()
        stderr = (await stderr_task).decode(errors="replace")
        service.request_stop("emulator finished")
        try:
            # Shielded: on timeout wait_for would cancel the service's run, and with it the
            # summary; the second request below ends it cleanly instead.
            final = await asyncio.wait_for(
                asyncio.shield(controller_task), timeout=spec.stop_grace_s
            )
        except TimeoutError:
            service.request_stop("emulator finished (second request)")
            final = await controller_task
        progress_task.cancel()
    finally:
        service.close()
        recorder.close()
        writer.close()
        log_file.close()
    wall = time.perf_counter() - t0
    if not summary_path.is_file():
        raise SessionError(f"the emulator wrote no summary (exit {rc}):\n{stderr[-3000:]}")
    emulator = json.loads(summary_path.read_text())
    return RunResult(
        name=spec.name,
        controller=final,
        emulator=emulator,
        recording=rec_path,
        truth=truth,
        log=log_path,
        wall_s=wall,
        emulator_rc=rc,
        emulator_stderr=stderr,
    )


def run_session(spec: RunSpec, progress: Callable[[str], None] | None = None) -> RunResult:
    """Run one controller + emulator session to its end (blocking)."""
    return asyncio.run(_run(spec, progress))


def finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
