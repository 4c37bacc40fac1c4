"""How much the recorder grows a process over an hour of rows: one file vs part files.

Run from the repository root:

    python3 benchmarks/bench_recorder_memory.py [--rows 600000] \
        [--out benchmarks/results/recorder_memory.json]

600 000 rows is an hour of both links on a 12 ms cycle (2 x 83 Hz). Each case runs in a fresh
child process (so one case's heap does not flatter the other), one after the other in the same
invocation:

* ``one-file``: rollover off (``part_row_groups`` above the number of row groups), the
  recorder's behaviour before parts: the Parquet writer keeps every row group's metadata until
  the file closes;
* ``parts``: the recorder's default ``PART_ROW_GROUPS``.

The child hands 1000-row chunks to the recorder's writer thread through the recorder's own
queues as fast as the writer takes them (the pool's back-pressure instead of dropped rows), so
an hour takes seconds; it samples its resident set (VmRSS) after every 50 row groups. Reported:
RSS after two default parts' worth of rows (the warm baseline), at the end before close, the
growth between them scaled to MB per hour of rows, and the peak (VmHWM). The machine is shared:
its load average goes into the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from machine import machine_facts

CHUNK = 1000
POOL = 4
ROWS_PER_HOUR = 600_000


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def _child(rows: int, part_row_groups: int) -> dict[str, Any]:
    from bench_recorder import _chunk

    from rsi_controller.recording import recording_parts
    from rsi_controller.service.recorder import PART_ROW_GROUPS, Recorder

    template = _chunk(CHUNK)
    groups = rows // CHUNK
    bound = part_row_groups or PART_ROW_GROUPS
    # Warm: two default parts in, the allocator has seen a part's metadata freed once.
    warm_at = min(2 * PART_ROW_GROUPS, groups)
    samples: list[tuple[int, float]] = []
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(Path(d) / "hour.controller.parquet", CHUNK, pool=POOL, part_row_groups=bound)
        for g in range(1, groups + 1):
            chunk = rec._free.get()  # blocks while the writer is behind: nothing dropped
            chunk[:] = template
            chunk["ipoc"] += g * CHUNK
            rec._full.put((chunk, CHUNK))
            if g % 50 == 0 or g == warm_at:
                samples.append((g, _status_kb("VmRSS") / 1024))
        # Wait until the writer has written every chunk (all but the recorder's own one back in
        # the pool), then measure, before close frees the open writer.
        taken = [rec._free.get() for _ in range(POOL - 1)]
        end_mb = _status_kb("VmRSS") / 1024
        for c in taken:
            rec._free.put(c)
        rec.close()
        parts = recording_parts(rec.path)
        size_mb = sum(p.stat().st_size for p in parts) / 2**20
    warm_mb = next(mb for g, mb in samples if g == warm_at)
    hours = (groups - warm_at) * CHUNK / ROWS_PER_HOUR
    return {
        "part_row_groups": bound,
        "row_groups": groups,
        "rows": groups * CHUNK,
        "parts": len(parts),
        "files_mb": round(size_mb, 1),
        "dropped": rec.dropped,
        "write_errors": rec.write_errors,
        "most_row_groups_open": rec.most_row_groups_open,
        "rss_warm_mb": round(warm_mb, 1),
        "rss_end_mb": round(end_mb, 1),
        "rss_growth_mb": round(end_mb - warm_mb, 2),
        "rss_growth_mb_per_hour": round((end_mb - warm_mb) / hours, 2) if hours else None,
        "rss_peak_mb": round(_status_kb("VmHWM") / 1024, 1),
        "rss_samples_mb": [[g, round(mb, 1)] for g, mb in samples],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=ROWS_PER_HOUR)
    ap.add_argument("--out", default="benchmarks/results/recorder_memory.json")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print(json.dumps(_child(args.rows, args.child)))
        return 0
    load_before = os.getloadavg()
    here = str(Path(__file__).resolve())
    cases: dict[str, Any] = {}
    for name, bound in (("one-file", 10**9), ("parts", 0)):
        out = subprocess.run(
            [sys.executable, here, "--rows", str(args.rows), "--child", str(bound)],
            check=True,
            capture_output=True,
            text=True,
        )
        cases[name] = json.loads(out.stdout)
    result = {
        "command": " ".join(sys.argv),
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_facts(load_before),
        "chunk_rows": CHUNK,
        "rows_per_hour": ROWS_PER_HOUR,
        "cases": cases,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    for name, c in cases.items():
        print(
            f"{name:8} {c['parts']:3} file(s), at most {c['most_row_groups_open']:4} row groups open:"
            f" RSS {c['rss_warm_mb']:6.1f} -> {c['rss_end_mb']:6.1f} MB"
            f" ({c['rss_growth_mb_per_hour']:+.2f} MB/h of rows), peak {c['rss_peak_mb']:.1f} MB,"
            f" dropped {c['dropped']}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
