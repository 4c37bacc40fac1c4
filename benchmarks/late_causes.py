"""Where a soak's late replies come from: the soak with a thread sampler beside it, then every
late cycle the emulated KRCs counted put down to who was late.

Run from the repository root (the soak's options after ``--``):

    nice -n 10 python3 benchmarks/late_causes.py --work /tmp/late-run -- --duration 600 \\
        --sched-fifo 80 --set controller.feedback_frame_integration=true \\
        --set controller.homing_time_constant_s=10
    python3 benchmarks/late_causes.py --work /tmp/late-run --analyse-only \\
        --out benchmarks/results/late_causes.json

Beside the soak a sampler (SCHED_FIFO ``--sampler-fifo``, 70 by default: below the service and
the emulator, above all time-shared work, so it keeps sampling when the machine is busy) reads
every ``--period-ms`` (4): each service thread's state, CPU, system call and CPU time
(``/proc/PID/task/TID/stat``, ``.../syscall``), the emulator's state, and each CPU's steal time
(``/proc/stat``). Each late cycle is then one of:

* ``emulator_sent_late``: the emulator sent that cycle's packet more than half a cycle after
  the cycle began (its ground truth ``sent_at_s``), so no reply could be in time: the emulator,
  or the host under it, stalled. A real KRC sends on its own clock.
* ``service_read_late``: the packet was on time but the service read it more than half a cycle
  after it was sent, or never (it answered a newer one): the reply path was not running.
* ``service_slow_reply``: read on time, answered more than half a cycle later.
* ``other``: none of these (e.g. the reply crossed the deadline by less).

and for the service's two kinds, what the sampler saw in that window: ``host`` (the sampler
itself missed three periods or a CPU had steal time: the whole machine stalled),
``gil_wait`` (the reply path in ``futex`` while another of the service's threads was runnable:
it waited for the GIL), ``runnable`` (the reply path runnable, not running), else ``unseen``.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
HALF_CYCLE_MS = 6.0  # of the 12 ms cycle the soak runs
SYS_FUTEX = "202"  # x86-64 system call numbers as /proc/TID/syscall shows them
SYS_IDLE = {"7", "232", "270", "271", "281"}  # poll, epoll_wait, pselect6, ppoll, epoll_pwait


# ---------------------------------------------------------------- sampling


def _find(cell: bytes, marker: bytes) -> int | None:
    """The process of this soak (its copied cell among the arguments) with ``marker`` too:
    other soaks and emulators may run on the same machine."""
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if argv and not argv[0].endswith(b"chrt") and cell in argv and marker in argv:
            return int(entry)
    return None


def _threads(pid: int) -> list[str]:
    out = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        f = stat[stat.rindex(")") + 2 :].split()
        try:
            call = Path(f"/proc/{pid}/task/{tid}/syscall").read_text().split()[0]
        except OSError:
            call = "?"
        # state : cpu : utime+stime ticks : policy : nice : system call : major faults
        out.append(
            f"S:{tid}:{f[0]}:{f[36]}:{int(f[11]) + int(f[12])}:{f[38]}:{f[16]}:{call}:{f[9]}"
        )
    return out


def sample(path: Path, cell: Path, period_s: float, stop_after_s: float) -> None:
    """Sample until the soak's processes are gone (or ``stop_after_s``): one line per period."""
    service = emulator = None
    seen = False
    end = time.time() + stop_after_s
    with path.open("w", buffering=1 << 20) as out:
        while time.time() < end:
            t = time.time()
            service = service or _find(bytes(cell), b"--log-format")
            emulator = emulator or _find(bytes(cell), b"rsi_emulator")
            parts = [f"{t:.6f}"]
            for pid, kind in ((service, "S"), (emulator, "E")):
                if pid is None:
                    continue
                try:
                    if kind == "S":
                        parts += _threads(pid)
                    else:
                        st = Path(f"/proc/{pid}/stat").read_text()
                        f = st[st.rindex(")") + 2 :].split()
                        parts.append(f"E:{f[0]}:{f[36]}:{int(f[11]) + int(f[12])}")
                    seen = True
                except (OSError, ValueError, IndexError):
                    if kind == "S":
                        service = None
                    else:
                        emulator = None
            if seen and service is None and emulator is None:
                return
            with open("/proc/stat") as stat:
                for line in stat:
                    if not line.startswith("cpu"):
                        break
                    if line[3] != " ":
                        v = line.split()
                        parts.append(f"C:{v[0]}:{v[8]}")
            out.write(" ".join(parts) + "\n")
            time.sleep(max(0.0, period_s - (time.time() - t)))


# ---------------------------------------------------------------- analysis


Sample = tuple[float, list[list[str]], tuple[str, int], dict[str, int]]


def _read_samples(path: Path) -> list[Sample]:
    rows = []
    for line in path.read_text().splitlines():
        p = line.split()
        threads, emu, steal = [], ("-", -1), {}
        for q in p[1:]:
            f = q.split(":")
            if f[0] == "S":
                threads.append(f[1:])
            elif f[0] == "E":
                emu = (f[1], int(f[3]))
            elif f[0] == "C":
                steal[f[1]] = int(f[2])
        rows.append((float(p[0]), threads, emu, steal))
    return rows


def _window_cause(
    samples: list[Any], times: np.ndarray, w0: float, w1: float, period: float
) -> str:
    a = bisect.bisect_left(times, w0 - period)
    b = bisect.bisect_right(times, w1 + period)
    win = samples[a:b]
    if len(win) < 2:
        return "host"  # the sampler did not run at all in the window
    gaps = np.diff([s[0] for s in win])
    steal = sum(win[-1][3].get(c, 0) - win[0][3].get(c, 0) for c in win[0][3])
    if gaps.max() > 3 * period or steal > 0:
        return "host"
    gil = runnable = False
    for _t, threads, _emu, _steal in win:
        if threads:
            gil = gil or _waits_for_gil(threads)
            main = _reply_path(threads)
            runnable = runnable or (main[1] == "R" and main[6] != "running")
    return "gil_wait" if gil else "runnable" if runnable else "unseen"


def _emulator_cause(samples: list[Sample], times: np.ndarray, w0: float, w1: float) -> str:
    """Why the emulator's send was late: ``host`` (steal time), ``runnable_no_cpu`` (runnable
    all along but given no CPU time: at SCHED_FIFO 80 that is the kernel's real-time
    throttling, sched_rt_runtime_us), ``running`` (it had the CPU: its own work), else
    ``unseen``."""
    win = samples[bisect.bisect_left(times, w0) : bisect.bisect_right(times, w1)]
    if len(win) < 2:
        return "unseen"
    if sum(win[-1][3].get(c, 0) - win[0][3].get(c, 0) for c in win[0][3]) > 0:
        return "host"
    states = [s[2][0] for s in win]
    ticks = win[-1][2][1] - win[0][2][1]
    if states.count("R") >= 0.8 * len(states):
        return "runnable_no_cpu" if ticks <= 1 else "running"
    return "unseen"


def _reply_path(threads: list[list[str]]) -> list[str]:
    """The process's first thread (tid = pid), which runs the event loop and the replies."""
    if not all(th[0].isdigit() for th in threads):
        return threads[0]  # samples without tids: /proc lists the first thread first
    return min(threads, key=lambda th: int(th[0]))


def _waits_for_gil(threads: list[list[str]]) -> bool:
    main = _reply_path(threads)
    other = any(th[1] == "R" for th in threads if th is not main)
    return main[1] == "S" and main[6] == SYS_FUTEX and other


def analyse(work: Path, samples_path: Path) -> dict[str, Any]:
    import pyarrow.parquet as pq

    from rsi_controller.recording import read_recording

    _, rows = read_recording(work / "soak.rec")
    cols = ["t"] + [f"{L}_{c}" for L in ("master", "slave") for c in ("ipoc", "sent_at_s", "late")]
    table = pq.read_table(work / "truth.parquet", columns=cols)
    truth = {c: table.column(c).to_numpy(zero_copy_only=False) for c in cols}
    up = next(
        json.loads(line)
        for line in (work / "controller.log").read_text().splitlines()
        if '"link_up"' in line and '"master"' in line
    )
    wall_up = datetime.fromisoformat(up["timestamp"].replace("Z", "+00:00")).timestamp()
    service_to_wall = wall_up - float(rows[rows["link"] == 0]["t_s"][0])
    samples = _read_samples(samples_path) if samples_path.exists() else []
    times = np.array([s[0] for s in samples])
    period = float(np.median(np.diff(times))) if len(samples) > 1 else 0.0
    result: dict[str, Any] = {"work": str(work), "links": {}, "sampler": {}}
    for li, link in enumerate(("master", "slave")):
        rec = rows[rows["link"] == li]
        index = {int(v): i for i, v in enumerate(rec["ipoc"])}
        t, sent = truth["t"], truth[f"{link}_sent_at_s"]
        at = np.array([index.get(int(v), -1) for v in truth[f"{link}_ipoc"]])
        ok = (at >= 0) & np.isfinite(sent)
        offset = float(np.median(rec["t_s"][at[ok]] - sent[ok]))  # service clock - emulator's
        late = np.nonzero(np.diff(truth[f"{link}_late"], prepend=0) > 0)[0]
        kinds: dict[str, int] = {}
        causes: dict[str, int] = {}
        emulator: dict[str, int] = {}
        cycles = []
        for i in late:
            send_ms = (sent[i] - t[i]) * 1e3 if np.isfinite(sent[i]) else np.nan
            j = at[i]
            read_ms = (rec["t_s"][j] - offset - sent[i]) * 1e3 if j >= 0 else np.nan
            reply_ms = rec["latency_us"][j] / 1e3 if j >= 0 else np.nan
            if send_ms > HALF_CYCLE_MS:
                kind = "emulator_sent_late"
            elif j < 0 or read_ms > HALF_CYCLE_MS:
                kind = "service_read_late"
            elif reply_ms > HALF_CYCLE_MS:
                kind = "service_slow_reply"
            else:
                kind = "other"
            kinds[kind] = kinds.get(kind, 0) + 1
            w0 = (sent[i] if np.isfinite(sent[i]) else t[i]) + offset + service_to_wall
            if kind == "emulator_sent_late":
                wk = t[i] + offset + service_to_wall  # when the cycle began
                cause = _emulator_cause(samples, times, wk, wk + send_ms / 1e3) if samples else "-"
                emulator[cause] = emulator.get(cause, 0) + 1
            else:
                cause = _window_cause(samples, times, w0, w0 + 0.012, period) if samples else "-"
                if kind.startswith("service"):
                    causes[cause] = causes.get(cause, 0) + 1
            cycles.append(
                {
                    "t_s": round(float(t[i]), 3),
                    "kind": kind,
                    "window": cause,
                    "sent_late_ms": round(float(send_ms), 2),
                    "read_late_ms": None if np.isnan(read_ms) else round(float(read_ms), 2),
                    "reply_ms": None if np.isnan(reply_ms) else round(float(reply_ms), 2),
                }
            )
        lat = rec["latency_us"]
        result["links"][link] = {
            "late": len(late),
            "kinds": kinds,
            "service_kinds_by_window": causes,
            "emulator_sent_late_by_window": emulator,
            "service_latency_us": {
                "p50": round(float(np.percentile(lat, 50)), 1),
                "p99.9": round(float(np.percentile(lat, 99.9)), 1),
                "max": round(float(lat.max()), 1),
            },
            "cycles": cycles,
        }
    if len(samples) < 2:
        result["sampler"] = None  # a soak run without the sampler: the kinds only
        return result
    gaps = np.diff(times)
    steal = sum(samples[-1][3].get(c, 0) - samples[0][3].get(c, 0) for c in samples[0][3])
    waits = _gil_waits(samples)
    result["sampler"] = {
        "samples": len(samples),
        "period_ms": round(period * 1e3, 2),
        "gaps_over_3_periods": int((gaps > 3 * period).sum()),
        "max_gap_ms": round(float(gaps.max()) * 1e3, 1),
        "steal_s_both_cpus": steal / os.sysconf("SC_CLK_TCK"),
        "reply_path_gil_waits": {
            "episodes_2_samples_or_more": sum(1 for w in waits if w >= 2),
            "longest_samples": max(waits, default=0),
        },
    }
    return result


def _gil_waits(samples: list[Sample]) -> list[int]:
    """Runs of consecutive samples with the reply path in futex and another thread runnable."""
    runs, n = [], 0
    for _t, threads, _emu, _steal in samples:
        if threads and _waits_for_gil(threads):
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="the soak's files and the samples")
    ap.add_argument("--out", type=Path, default=None, help="default: WORK/late_causes.json")
    ap.add_argument("--period-ms", type=float, default=4.0)
    ap.add_argument("--sampler-fifo", type=int, default=70, help="0: time-shared")
    ap.add_argument("--analyse-only", action="store_true", help="analyse an earlier run")
    ap.add_argument("--sample", action="store_true", help=argparse.SUPPRESS)  # the sampler itself
    ap.add_argument("soak_args", nargs="*", help="options for benchmarks/soak.py (after --)")
    args = ap.parse_args(argv)
    samples = args.work / "samples.txt"
    if args.sample:
        cell = (args.work / "work" / "cell.yaml").resolve()  # where soak.py copies the cell
        sample(samples, cell, args.period_ms / 1e3, stop_after_s=4 * 3600)
        return 0
    if not args.analyse_only:
        args.work.mkdir(parents=True, exist_ok=True)
        sampler_cmd = [sys.executable, __file__, "--work", str(args.work), "--sample"]
        sampler_cmd += ["--period-ms", str(args.period_ms)]
        if args.sampler_fifo:
            sampler_cmd = ["chrt", "-f", str(args.sampler_fifo), *sampler_cmd]
        sampler = subprocess.Popen(sampler_cmd)
        try:
            soak = [sys.executable, str(REPO / "benchmarks" / "soak.py"), *args.soak_args]
            work = (args.work / "work").resolve()  # absolute: the sampler finds it in argv
            soak += ["--work", str(work), "--out", str(args.work / "soak.json")]
            rc = subprocess.call(soak)
        finally:
            sampler.terminate()
            sampler.wait()
        if rc != 0:
            return rc
    result = analyse(args.work / "work", samples)
    soak = args.work / "soak.json"
    result["soak"] = json.loads(soak.read_text()) if soak.exists() else None
    if result["soak"] is not None:
        result["soak"].pop("rss_samples", None)
    out = args.out or args.work / "late_causes.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    for link, r in result["links"].items():
        print(f"{link}: late {r['late']} {r['kinds']}")
        print(f"  the service's, by what the sampler saw: {r['service_kinds_by_window']}")
        print(f"  the emulator's, by what the sampler saw: {r['emulator_sent_late_by_window']}")
    print(f"sampler: {result['sampler']}")
    print(f"saved {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
