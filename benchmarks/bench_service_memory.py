"""The service's memory over a long run, faster than real time: where it grows and how much.

Run from the repository root:

    python3 benchmarks/bench_service_memory.py [--duration 600] [--tracemalloc]
        [--out benchmarks/results/service_memory.json]

Each case is one session of the real service path (``service.session.run_session``: the
service in its own process over loopback UDP against the emulator, lockstep, so faster than real
time) on the soak's cell (``benchmarks/soak.py``: the default cell, ``ff+fb``, the car-dusting
task repeated for the first half of ``--duration`` emulated seconds, then rest, camera noise),
recording every cycle (link silence raised to 1500 cycles, as on a shared machine a
lockstep emulator pauses for longer than the cell's 25), with the service's real-time set-up applied as ``rsi-controller run``
applies it (memory locked, so every page once touched stays resident and VmRSS is the heap's
high-water mark; gc frozen; no SCHED_FIFO, no cpu_dma_latency). Each case runs in a fresh child
process, one after the other in the same invocation:

* ``parts-by-groups``: the recorder closing a part only after 50 row groups (``record_part_s``
  at its maximum), as before parts were also closed by time;
* ``parts-by-time``: the cell's ``record_part_s`` (the default).

A thread samples every second: VmRSS, glibc's heap in use (``mallinfo2``), pyarrow's memory pool,
and the rows recorded (emulated time = rows / 2 links x 12 ms). Reported per case: RSS at the
soak's start point (60 s of wall time after the emulator started), at the end and the growth
between them, the growth over the second half alone scaled to MB per emulated hour (what grows
without end shows there, a warm-up does not), and the parts written. ``--tracemalloc`` adds a
third case, the default again with Python's tracemalloc on: the traced Python memory at the
start point and at the end, and the source lines that grew most between them (tracing slows
the service and costs memory of its own, so its RSS is not comparable with the others).
The machine is shared: the load average goes into the JSON.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))

from machine import machine_facts  # noqa: E402

#: The soak's start point: RSS growth is counted from this long after the emulator started.
WARMUP_S = 60.0
CYCLE_S = 0.012
#: Link silence is judged on the wall clock, and a lockstep emulator on a shared machine pauses
#: for longer than the cell's 25 cycles: this run measures memory, not link loss.
LINK_SILENT_CYCLES = 1500
LINKS = 2
CASES = {"parts-by-groups": 86400.0, "parts-by-time": None}  # record_part_s (None: the cell's)


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in (
            [
                "arena",
                "ordblks",
                "smblks",
                "hblks",
                "hblkhd",
                "usmblks",
                "fsmblks",
                "uordblks",
                "fordblks",
                "keepcost",
            ]
        )
    ]


_LIBC: list[Any] = []  # loaded once: a CDLL per call is a new class each time, kept alive


def _heap_in_use_kb() -> int | None:
    if not _LIBC:
        try:
            libc = ctypes.CDLL("libc.so.6")
            libc.mallinfo2.restype = _MallInfo2
        except (OSError, AttributeError):
            return None
        _LIBC.append(libc)
    info = _LIBC[0].mallinfo2()
    return int((info.uordblks + info.hblkhd) // 1024)


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def _slope_kb_per_hour(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of (emulated s, kB), per emulated hour."""
    if len(points) < 3:
        return None
    n = len(points)
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    if sxx == 0:
        return None
    return 3600.0 * sum((x - mx) * (y - my) for x, y in points) / sxx


def _snapshot() -> tracemalloc.Snapshot:
    """The service's live Python memory: cyclic garbage collected first, this script's own
    sampling and tracemalloc's bookkeeping left out."""
    gc.collect()
    return tracemalloc.take_snapshot().filter_traces(
        [
            tracemalloc.Filter(False, __file__),
            tracemalloc.Filter(False, tracemalloc.__file__),
            tracemalloc.Filter(False, ctypes.__file__),
        ]
    )


def _child(duration_s: float, part_s: float | None, traced: bool) -> dict[str, Any]:
    import pyarrow as pa
    import yaml
    from soak import make_cell

    from rsi_controller.config import load_cell
    from rsi_controller.recording import recording_parts
    from rsi_controller.service.core import ServiceCore
    from rsi_controller.service.realtime import RealtimeSetup
    from rsi_controller.service.recorder import Recorder
    from rsi_controller.service.session import RunSpec, run_session

    if traced:
        tracemalloc.start(1)
    work = Path(tempfile.mkdtemp(prefix="bench-service-memory-"))
    settings: list[tuple[list[str], Any]] = [(["service", "realtime", "cpu_dma_latency"], False)]
    if part_s is not None:
        settings.append((["service", "record_part_s"], part_s))
    cell_path, _ = make_cell(work, duration_s / 2, LINK_SILENT_CYCLES, settings=settings)
    cell = load_cell(cell_path)
    scenario = work / "scenario.yaml"
    scenario.write_text(yaml.safe_dump({"name": "memory", "camera": {"noise_mm": 0.3}}))
    recorders: list[Recorder] = []

    def core_with_recorder(c: Any, recorder: Recorder) -> ServiceCore:
        recorders.append(recorder)
        return ServiceCore(c, recorder=recorder)

    setup = RealtimeSetup(cell)
    realtime = setup.apply(lambda event, **kw: None)
    pool = pa.default_memory_pool()
    samples: list[dict[str, Any]] = []
    snapshots: dict[str, Any] = {}
    done = threading.Event()
    t_start = [0.0]

    def sample() -> None:
        while not done.wait(1.0):
            if not recorders:
                continue
            if not t_start[0]:
                t_start[0] = time.monotonic()
            wall = time.monotonic() - t_start[0]
            rows = recorders[0].rows
            samples.append(
                {
                    "wall_s": round(wall, 1),
                    "emulated_s": round(rows / LINKS * CYCLE_S, 1),
                    "rss_kb": _status_kb("VmRSS"),
                    "heap_in_use_kb": _heap_in_use_kb(),
                    "arrow_pool_kb": pool.bytes_allocated() // 1024,
                    "parts": len(recorders[0].parts),
                }
            )
            if traced and "start" not in snapshots and wall >= WARMUP_S:
                snapshots["start"] = _snapshot()
            if traced and rows / LINKS * CYCLE_S >= 0.97 * duration_s and "end" not in snapshots:
                snapshots["end"] = _snapshot()

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    spec = RunSpec(
        name="memory",
        cell=cell,
        out_dir=work,
        duration_s=duration_s,
        scenario=scenario,
        core_factory=core_with_recorder,
    )
    try:
        result = run_session(spec)
    finally:
        done.set()
        sampler.join()
        setup.close()
    rec = recorders[0]
    parts = recording_parts(rec.path)
    shutil.rmtree(work, ignore_errors=True)
    warm = next((s for s in samples if s["wall_s"] >= WARMUP_S), samples[0])
    end = samples[-1]
    half = [s for s in samples if s["emulated_s"] >= end["emulated_s"] / 2]
    out: dict[str, Any] = {
        "record_part_s": cell.service.record_part_s,
        "part_row_groups": rec.part_row_groups,
        "emulated_s": end["emulated_s"],
        "wall_s": round(result.wall_s, 1),
        "cycles_per_link": result.emulator.get("cycles"),
        "final_state": result.controller.get("state"),
        "rows": rec.rows,
        "dropped": rec.dropped,
        "parts": len(parts),
        "most_row_groups_open": rec.most_row_groups_open,
        "lock_memory": realtime.get("lock_memory"),
        "start": warm,
        "end": end,
        "rss_growth_kb": end["rss_kb"] - warm["rss_kb"],
        "heap_growth_kb": (end["heap_in_use_kb"] or 0) - (warm["heap_in_use_kb"] or 0),
        "rss_peak_kb": _status_kb("VmHWM"),
        "second_half_rss_kb_per_hour": _slope_kb_per_hour(
            [(s["emulated_s"], s["rss_kb"]) for s in half]
        ),
        "second_half_heap_kb_per_hour": _slope_kb_per_hour(
            [(s["emulated_s"], s["heap_in_use_kb"] or 0) for s in half]
        ),
        "samples": samples[:: max(1, len(samples) // 150)],
    }
    if traced and {"start", "end"} <= snapshots.keys():
        start_total = sum(s.size for s in snapshots["start"].statistics("filename"))
        end_total = sum(s.size for s in snapshots["end"].statistics("filename"))
        diff = snapshots["end"].compare_to(snapshots["start"], "lineno")
        out["python_traced_kb"] = {
            "start": start_total // 1024,
            "end": end_total // 1024,
            "growth": (end_total - start_total) // 1024,
        }
        out["python_top_growth"] = [
            {
                "where": f"{d.traceback[0].filename}:{d.traceback[0].lineno}",
                "size_diff_kb": round(d.size_diff / 1024, 1),
                "count_diff": d.count_diff,
            }
            for d in diff[:12]
        ]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="emulated s per case")
    ap.add_argument("--tracemalloc", action="store_true", help="add a traced case")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "service_memory.json"))
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        name = args.child.removesuffix("+tracemalloc")
        print(json.dumps(_child(args.duration, CASES[name], args.child.endswith("+tracemalloc"))))
        return 0
    load_before = os.getloadavg()
    names = list(CASES) + (["parts-by-time+tracemalloc"] if args.tracemalloc else [])
    cases: dict[str, Any] = {}
    for name in names:
        out = subprocess.run(
            [sys.executable, __file__, "--duration", str(args.duration), "--child", name],
            check=True,
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        cases[name] = json.loads(out.stdout.splitlines()[-1])
        cases[name]["load_after"] = os.getloadavg()
        c = cases[name]
        print(
            f"{name:26} {c['emulated_s']:6.0f} emulated s in {c['wall_s']:5.0f} s, {c['parts']:3}"
            f" parts: RSS {c['start']['rss_kb'] / 1024:6.1f} -> {c['end']['rss_kb'] / 1024:6.1f}"
            f" MB ({c['rss_growth_kb']:+6d} kB), second half"
            f" {(c['second_half_rss_kb_per_hour'] or 0) / 1024:+6.2f} MB/h; heap"
            f" {c['heap_growth_kb']:+6d} kB; load {c['load_after'][0]:.1f}",
            flush=True,
        )
        if "python_traced_kb" in c:
            print(f"  python traced {c['python_traced_kb']}")
            for d in c["python_top_growth"][:6]:
                print(f"    {d['size_diff_kb']:+8.1f} kB {d['count_diff']:+6d} {d['where']}")
    result = {
        "command": " ".join(["python3", "benchmarks/bench_service_memory.py", *sys.argv[1:]]),
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_facts(load_before),
        "warmup_s": WARMUP_S,
        "cases": cases,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
