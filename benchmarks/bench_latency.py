"""Reply latency as a KRC sees it, against the floor of this machine measured in the same run.

Run from the repository root:

    python3 benchmarks/bench_latency.py [--duration 20] [--rounds 2] [--cycles 12,4]
                                        [--load idle,busy] [--baseline-python PY]
                                        [--out benchmarks/results/latency.json]

The client is ``benchmarks/krc_client.c``, built here with ``gcc -O2`` at run time: it plays
both KRCs and the tracking PC, sends the master's and the slave's packet at the same instant
every cycle, integrates each reply's corrections into the axes it reports next (so the
controller streams a KRC that follows it), and takes each reply's kernel receive time
(SO_TIMESTAMPNS) minus the time just before its packet's ``sendto``. A Python client would be
its own floor; this one's echo floor is tens of microseconds.

Two responders on the same free ports, **alternating** (floor, controller, floor, controller ...
``--rounds`` times per cycle and load), because other work shares this machine and changes by
the minute; each figure is the pool of its rounds:

* ``floor``: ``krc_client echo``, answering every packet at once with zero corrections;
* ``controller``: ``rsi-controller run CELL --log-format json`` on the default car-dusting task
  (rest shortened so the master moves), mode ``ff+fb``: the slave solves its QP every packet.

* ``before`` (with ``--baseline-python PY``): the same command of another install (e.g. the
  previous release in its own venv), so a change's before and after are measured in the same
  alternation, on the same machine load; or (with ``--baseline-set KEY=VALUE``, repeatable) this
  install on a copy of the cell with those settings changed (e.g.
  ``service.realtime.poll_lead_ms=0``: a feature off against on).

``--fifo PRIO`` runs the echo and the controller under SCHED_FIFO at ``PRIO`` and the client two
above it (the KRCs are machines of their own: nothing the controller does may hold up their
packets; the busy loop of ``busy`` stays SCHED_OTHER), so other work on a shared machine
preempts them less; the figures then say what a real-time sensor PC would see more nearly.

Loads: ``idle`` (no affinity, the kernel places everything) and ``busy`` (a busy loop pinned to
the last CPU during the case: "the other core busy"). Cycles: 12 ms and 4 ms (``#IPO_FAST``).

Printed per cycle, load and link: p50/p99/p99.9/max and late replies (none within the cycle)
for the floor and the controller, the controller/floor ratio, and the controller's own
receive->send latency from its final log line beside the client's. Targets: controller median
at most 3x the floor's, p99.9 under 1 ms, no more late replies than the floor. The verdict is
printed and saved, never adjusted. Exit status 0: measured (targets met or not); 2: a case
could not run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from e2e_helpers import write_cell  # noqa: E402  (the cell copy on free ports the e2e tests use)

LINKS = ("master", "slave")
KINDS = ("floor", "controller")
P999_TARGET_US = 1000.0
MEDIAN_RATIO_TARGET = 3.0
#: Master at rest this long before the car-dusting strokes start.
REST_S = 2.0
CLIENT_SOURCE = REPO / "benchmarks" / "krc_client.c"
CONTROLLER_CMD = "import sys; from rsi_controller.cli import main; sys.exit(main(sys.argv[1:]))"
BURN_CMD = "while True: pass"


class BenchError(RuntimeError):
    """A case could not be run (a process did not start, wrote nothing ...)."""


def build_client(directory: Path) -> Path:
    exe = directory / "krc_client"
    proc = subprocess.run(
        ["gcc", "-O2", "-Wall", "-o", str(exe), str(CLIENT_SOURCE)],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        raise BenchError(f"gcc failed:\n{proc.stderr}")
    return exe


def _env() -> dict[str, str]:
    return dict(
        os.environ,
        PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]),
    )


def _pinned(cpus: set[int] | None) -> Callable[[], None] | None:
    if not cpus:
        return None
    return lambda: os.sched_setaffinity(0, cpus)


#: SCHED_FIFO priority of the measured processes (0: SCHED_OTHER); set from --fifo.
FIFO_PRIORITY = 0
#: The client (the KRCs) runs this much above them.
CLIENT_PRIORITY_ABOVE = 2


def _fifo(above: int = 0) -> Callable[[], None] | None:
    if FIFO_PRIORITY <= 0:
        return None
    prio = min(99, FIFO_PRIORITY + above)
    return lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))


def _spawn(cmd: list[str], log: Path, plain_env: bool = False) -> subprocess.Popen[bytes]:
    # A baseline install finds its own code (and leaves no bytecode in its tree).
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"} if plain_env else _env()
    with log.open("wb") as fh:
        return subprocess.Popen(
            cmd,
            cwd=str(log.parent),
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            preexec_fn=_fifo(),
        )


def _wait_for(proc: subprocess.Popen[bytes], log: Path, marker: str, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if marker in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise BenchError(
                f"{log.name}: exited with {proc.returncode} before '{marker}':\n"
                f"{log.read_text(errors='replace')[-2000:]}"
            )
        time.sleep(0.05)
    raise BenchError(f"{log.name}: no '{marker}' within {timeout_s:g} s")


def _terminate(proc: subprocess.Popen[bytes], timeout_s: float) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()
    return int(proc.returncode)


@contextlib.contextmanager
def _burner(cpu: int | None):  # type: ignore[no-untyped-def]
    """A busy loop pinned to ``cpu`` for the duration of the block (``None``: nothing)."""
    if cpu is None:
        yield None
        return
    proc = subprocess.Popen([sys.executable, "-c", BURN_CMD], preexec_fn=_pinned({cpu}))
    try:
        yield proc.pid
    finally:
        proc.kill()
        proc.wait()


def make_cell(
    directory: Path, cycle_ms: int, event_loop: str | None = None
) -> tuple[Path, dict[str, Any]]:
    """A copy of the default cell on free ports with ``cycle_ms`` on both links, controller ff+fb."""
    directory.mkdir(parents=True, exist_ok=True)
    write_cell(directory, rest_s=REST_S, task="default", controller={"mode": "ff+fb"})
    path = directory / "cell.yaml"
    data = yaml.safe_load(path.read_text())
    for link in LINKS:
        data["links"][link]["cycle_ms"] = cycle_ms
    if event_loop is not None:
        data.setdefault("service", {}).setdefault("realtime", {})["event_loop"] = event_loop
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, data


def parse_settings(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` (dotted key into the cell, YAML value) -> {key: value}."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--baseline-set {item!r}: expected KEY=VALUE")
        out[key.strip()] = yaml.safe_load(value)
    return out


def cell_with_settings(cell: Path, settings: dict[str, Any]) -> Path:
    """A copy of ``cell`` beside it with ``settings`` applied (the baseline of a feature)."""
    data = yaml.safe_load(cell.read_text())
    for key, value in settings.items():
        *parents, leaf = key.split(".")
        node = data
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    path = cell.with_name("cell_baseline.yaml")
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _controller_log(log: Path) -> dict[str, Any]:
    stopped = None
    transitions: list[dict[str, Any]] = []
    warnings: dict[str, int] = {}
    realtime: list[dict[str, Any]] = []
    periods: dict[str, list[dict[str, float]]] = {n: [] for n in LINKS}
    for line in log.read_text(errors="replace").splitlines():
        try:
            ev = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not isinstance(ev, dict):
            continue
        name = ev.get("event")
        if name in ("summary", "stopped"):
            for n in LINKS:
                lat = ev.get("links", {}).get(n, {}).get("latency_us")
                if lat and lat.get("p50"):
                    periods[n].append(lat)
        if name == "stopped":
            stopped = ev
        elif name == "safety_state":
            transitions.append({k: ev.get(k) for k in ("before", "after", "reason")})
        elif name == "realtime":
            realtime.append({k: v for k, v in ev.items() if k not in ("timestamp", "service")})
        if ev.get("level") in ("warning", "error"):
            warnings[str(name)] = warnings.get(str(name), 0) + 1
    if stopped is None:
        raise BenchError(f"{log}: no 'stopped' line:\n{log.read_text(errors='replace')[-2000:]}")
    links = stopped.get("links", {})
    return {
        "state": stopped.get("state"),
        "cause": stopped.get("cause"),
        # The service's own figures are per summary period: the median period's p50 and the
        # worst period's p99.9 stand for the run.
        "own_latency_us": {
            n: {
                "p50": float(np.median([p["p50"] for p in periods[n]])),
                "p999": max(p["p999"] for p in periods[n]),
                "periods": len(periods[n]),
            }
            if periods[n]
            else None
            for n in LINKS
        },
        "own_late": {n: links.get(n, {}).get("late") for n in LINKS},
        "compute_ahead": stopped.get("compute_ahead"),
        "poll_window": stopped.get("poll_window"),
        "solver": stopped.get("solver"),
        "safety_transitions": transitions,
        "realtime": realtime,
        "warnings_and_errors": warnings,
    }


def run_case(
    exe: Path,
    kind: str,
    cycle_ms: int,
    duration_s: float,
    work: Path,
    cell: Path,
    data: dict,
    baseline_python: Path | None = None,
) -> dict[str, Any]:
    """One responder (``floor``, ``controller`` or ``before``) for ``duration_s``; latencies in us."""
    ports = [data["links"][n]["listen_port"] for n in LINKS]
    sentype = data["links"]["master"]["sentype"]
    log = work / f"{kind}.log"
    if kind == "floor":
        cmd = [str(exe), "echo", str(ports[0]), str(ports[1]), sentype]
        ready = "echo: ready"
    elif kind == "before" and baseline_python is None:  # this install, the baseline cell
        cmd = [
            sys.executable,
            "-c",
            CONTROLLER_CMD,
            "run",
            str(cell.with_name("cell_baseline.yaml")),
        ]
        cmd += ["--log-format", "json"]
        ready = '"event": "listening"'
    elif kind == "before":
        cmd = [str(baseline_python), "-c", CONTROLLER_CMD, "run", str(cell)]
        cmd += ["--log-format", "json"]
        ready = '"event": "listening"'
    else:
        cmd = [sys.executable, "-c", CONTROLLER_CMD, "run", str(cell), "--log-format", "json"]
        ready = '"event": "listening"'
    out = work / f"{kind}_lat.txt"
    qm, qs = (",".join(f"{a:g}" for a in data["links"][n]["start_pose_deg"]) for n in LINKS)
    client_cmd = [
        str(exe),
        "client",
        str(ports[0]),
        str(ports[1]),
        str(data["camera"]["listen_port"]),
        str(cycle_ms),
        f"{duration_s:g}",
        qm,
        qs,
        sentype,
        str(out),
    ]
    case: dict[str, Any] = {"load_avg_before": list(os.getloadavg())}
    responder = _spawn(cmd, log, plain_env=kind == "before" and baseline_python is not None)
    try:
        _wait_for(responder, log, ready, timeout_s=60.0)
        client = subprocess.run(
            client_cmd,
            capture_output=True,
            text=True,
            timeout=duration_s + 30,
            preexec_fn=_fifo(above=CLIENT_PRIORITY_ABOVE),
        )
        if client.returncode != 0:
            raise BenchError(f"krc_client failed: {client.stderr}")
        case["client"] = client.stderr.strip()
    finally:
        case["responder_rc"] = _terminate(responder, 20.0)
    case["load_avg_after"] = list(os.getloadavg())
    raw = np.loadtxt(out, dtype=np.int64, ndmin=2)
    case["latency_us"] = {n: (raw[raw[:, 0] == i, 2] / 1e3).tolist() for i, n in enumerate(LINKS)}
    if kind != "floor":
        case["controller_log"] = _controller_log(log)
    return case


def stats(samples: Sequence[float]) -> dict[str, Any]:
    """p50/p99/p99.9/max of the answered replies (us); ``late``: no reply within the cycle."""
    x = np.asarray(samples, dtype=float)
    ok = x[x >= 0]
    late = int((x < 0).sum())
    if ok.size == 0:
        return {"n": int(x.size), "late": late, "p50": None, "p99": None, "p999": None, "max": None}
    p50, p99, p999 = np.percentile(ok, [50, 99, 99.9])
    return {
        "n": int(x.size),
        "late": late,
        "p50": round(float(p50), 1),
        "p99": round(float(p99), 1),
        "p999": round(float(p999), 1),
        "max": round(float(ok.max()), 1),
    }


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 2) if a is not None and b else None


def compare(floor: dict[str, Any], ctrl: dict[str, Any]) -> dict[str, Any]:
    ratio = _ratio(ctrl["p50"], floor["p50"])
    v = {
        "ratio_p50": ratio,
        "ratio_p999": _ratio(ctrl["p999"], floor["p999"]),
        "median_within_3x": ratio is not None and ratio <= MEDIAN_RATIO_TARGET,
        "p999_under_1ms": ctrl["p999"] is not None and ctrl["p999"] < P999_TARGET_US,
        "late_not_above_floor": ctrl["late"] <= floor["late"],
    }
    v["all_met"] = all(x for x in v.values() if isinstance(x, bool))
    return v


def _f(x: float | None) -> str:
    return "       -" if x is None else f"{x:8.0f}"


def print_table(entries: list[dict[str, Any]]) -> None:
    head = (
        f"{'cycle':>5} {'load':<5} {'link':<6} {'who':<10} {'p50':>8} {'p99':>8} {'p99.9':>8} "
        f"{'max':>8} {'late':>5} {'n':>6}  {'ctrl/floor p50':>14} {'p99.9':>6}  {'own p50/p99.9':>14}"
    )
    print(head)
    print("-" * len(head))
    for e in entries:
        for kind, w in e.get("poll_window", {}).items():
            if w:
                print(
                    f"{e['cycle_ms']:>3}ms {e['load']:<5} poll window ({kind}, last round): "
                    f"{w['windows']} windows, {w['answered']} answered, {w['expired']} expired, "
                    f"{w['cpu_ms_per_window']} ms CPU each (longest {w['longest_ms']} ms), "
                    f"CPU {100 * (w['cpu_share'] or 0):.1f} % of a core"
                )
        for link in LINKS:
            for kind in [k for k in ("floor", "before", "controller") if k in e["stats"]]:
                s = e["stats"][kind][link]
                extra = ""
                if kind == "before":
                    c = e["comparison_before"][link]
                    extra = (
                        f"  {'-' if c['ratio_p50'] is None else c['ratio_p50']:>14} "
                        f"{'-' if c['ratio_p999'] is None else c['ratio_p999']:>6}"
                    )
                if kind == "controller":
                    c = e["comparison"][link]
                    own = e["own_latency_us"][link]
                    own_txt = "-" if not own else f"{own['p50']:.0f}/{own['p999']:.0f}"
                    extra = (
                        f"  {'-' if c['ratio_p50'] is None else c['ratio_p50']:>14} "
                        f"{'-' if c['ratio_p999'] is None else c['ratio_p999']:>6}  {own_txt:>14}"
                    )
                print(
                    f"{e['cycle_ms']:>3}ms {e['load']:<5} {link:<6} {kind:<10} {_f(s['p50'])} "
                    f"{_f(s['p99'])} {_f(s['p999'])} {_f(s['max'])} {s['late']:>5} {s['n']:>6}{extra}"
                )
            c = e["comparison"][link]
            print(
                f"      targets {e['cycle_ms']} ms {e['load']} {link}: median<=3x floor "
                f"{_yn(c['median_within_3x'])}, p99.9<1ms {_yn(c['p999_under_1ms'])}, "
                f"late<=floor {_yn(c['late_not_above_floor'])}"
            )
    print(
        "us, reply kernel receive minus packet send at the client; 'late': no reply within the "
        "cycle; 'own': the controller's logged kernel-receive->send: median period p50 / worst "
        "period p99.9"
    )


def _yn(ok: bool) -> str:
    return "met" if ok else "MISSED"


def machine_facts() -> dict[str, Any]:
    model = "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    commit = None
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5
        ).stdout.strip()
    return {
        "nproc": os.cpu_count(),
        "cpu_model": model,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_avg_at_start": list(os.getloadavg()),
        "git_commit": commit,
    }


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python3 benchmarks/bench_latency.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--duration", type=float, default=20.0, metavar="S", help="seconds per case")
    ap.add_argument("--rounds", type=int, default=2, help="floor/controller pairs per cycle, load")
    ap.add_argument("--cycles", default="12,4", help="comma-separated, of 12 and 4")
    ap.add_argument("--load", default="idle,busy", help="comma-separated, of idle and busy")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "latency.json")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR", help="keep logs here")
    ap.add_argument(
        "--baseline-python",
        type=Path,
        default=None,
        metavar="PY",
        help="also run 'rsi-controller run' of another install (its python), in the same "
        "alternation: the 'before' of a change, measured in the same run",
    )
    ap.add_argument(
        "--baseline-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="the 'before' is this install on the cell with KEY (dotted, e.g. "
        "service.realtime.poll_lead_ms) set to VALUE; repeatable",
    )
    ap.add_argument(
        "--fifo",
        type=int,
        default=0,
        metavar="PRIO",
        help="run echo and controller under SCHED_FIFO PRIO, the client at PRIO+2 (0: SCHED_OTHER)",
    )
    ap.add_argument(
        "--event-loop",
        choices=("uvloop", "asyncio"),
        default=None,
        help="the controller's service.realtime.event_loop (default: the cell's)",
    )
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    global FIFO_PRIORITY
    args = build_parser().parse_args(argv)
    try:
        baseline_settings = parse_settings(args.baseline_set)
    except ValueError as exc:
        print(f"bench_latency: {exc}", file=sys.stderr)
        return 2
    if baseline_settings and args.baseline_python:
        print("bench_latency: --baseline-set or --baseline-python, not both", file=sys.stderr)
        return 2
    if not 0 <= args.fifo < 100:
        print("bench_latency: --fifo of 0..99", file=sys.stderr)
        return 2
    FIFO_PRIORITY = args.fifo
    try:
        cycles = [int(c) for c in args.cycles.split(",") if c.strip()]
    except ValueError:
        cycles = []
    loads = [x.strip() for x in args.load.split(",") if x.strip()]
    if (
        not cycles
        or any(c not in (4, 12) for c in cycles)
        or not loads
        or any(x not in ("idle", "busy") for x in loads)
        or not args.duration > 0
        or args.rounds < 1
    ):
        print(
            "bench_latency: --cycles of 12,4; --load of idle,busy; positive --duration, --rounds",
            file=sys.stderr,
        )
        return 2
    doc: dict[str, Any] = {
        "what": "KRC-side reply latency (us): C client, C echo floor vs rsi-controller run, alternating",
        "command": " ".join(["python3", *sys.argv]),
        "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_facts(),
        "targets": {
            "median_ratio": MEDIAN_RATIO_TARGET,
            "p999_us": P999_TARGET_US,
            "late": "controller <= floor",
        },
        "controller_setup": {
            "mode": "ff+fb",
            "task": "car_dusting",
            "rest_s": REST_S,
            "event_loop": args.event_loop or "the cell's",
            "sched_fifo": args.fifo,
            "baseline_set": baseline_settings or None,
        },
        "results": [],
    }
    work_root = args.keep or Path(tempfile.mkdtemp(prefix="bench_latency_"))
    work_root.mkdir(parents=True, exist_ok=True)
    ncpu = os.cpu_count() or 1
    print(
        f"bench_latency: {args.rounds} x (floor, controller) of {args.duration:g} s per cycle and "
        f"load; work in {work_root}",
        flush=True,
    )
    try:
        exe = build_client(work_root)
        for cycle in cycles:
            for load in loads:
                cell, data = make_cell(work_root / f"{cycle}ms_{load}", cycle, args.event_loop)
                if baseline_settings:
                    cell_with_settings(cell, baseline_settings)
                with_before = args.baseline_python or baseline_settings
                kinds = ("floor", "before", "controller") if with_before else KINDS
                pooled: dict[str, dict[str, list[float]]] = {
                    k: {n: [] for n in LINKS} for k in kinds
                }
                rounds: list[dict[str, Any]] = []
                own: dict[str, Any] = {}
                windows: dict[str, Any] = {}
                with _burner(ncpu - 1 if load == "busy" else None):
                    for r in range(args.rounds):
                        for kind in kinds:
                            print(f"  {cycle} ms {load} round {r + 1} {kind} ...", flush=True)
                            work = work_root / f"{cycle}ms_{load}" / f"r{r}"
                            work.mkdir(parents=True, exist_ok=True)
                            case = run_case(
                                exe,
                                kind,
                                cycle,
                                args.duration,
                                work,
                                cell,
                                data,
                                args.baseline_python,
                            )
                            for n in LINKS:
                                pooled[kind][n].extend(case["latency_us"][n])
                            summary = {
                                "kind": kind,
                                "round": r,
                                "stats": {n: stats(case["latency_us"][n]) for n in LINKS},
                                **{k: v for k, v in case.items() if k != "latency_us"},
                            }
                            rounds.append(summary)
                            if kind == "controller":
                                own = case["controller_log"]["own_latency_us"]
                            if kind != "floor":
                                windows[kind] = case["controller_log"]["poll_window"]
                st = {k: {n: stats(pooled[k][n]) for n in LINKS} for k in pooled}
                doc["results"].append(
                    {
                        "cycle_ms": cycle,
                        "load": load,
                        "stats": st,
                        "comparison": {
                            n: compare(st["floor"][n], st["controller"][n]) for n in LINKS
                        },
                        "comparison_before": {
                            n: compare(st["floor"][n], st["before"][n]) for n in LINKS
                        }
                        if "before" in st
                        else None,
                        "own_latency_us": own,
                        "poll_window": windows,
                        "rounds": rounds,
                    }
                )
    except BenchError as exc:
        print(f"bench_latency: {exc}", file=sys.stderr)
        return 2
    doc["finished_utc"] = datetime.now(UTC).isoformat(timespec="seconds")
    doc["machine"]["load_avg_at_end"] = list(os.getloadavg())
    print()
    print_table(doc["results"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
