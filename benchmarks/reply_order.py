"""Where each link's reply time goes in the live service, and whether a reply ever waited for
work that is not a reply (the links' after-reply work, the camera's).

Run from the repository root:

    python3 benchmarks/reply_order.py [--duration 4] [--cycles 12] [--fifo 70]
                                      [--out benchmarks/results/reply_order.json]

The same set-up as ``bench_latency.py`` (its C client plays both KRCs, sending the master's and
the slave's packet at the same instant, and the camera; the default cell on free ports, ff+fb),
but the controller runs with timing stamps (``time.perf_counter``, the service's own clock)
around its parts, put in by wrapping the methods from outside (``serve``): each reader pass,
each link's reply path (``ServiceCore.on_krc_datagram``), the reply sent
(``on_reply_sent``), the after-reply work (``after_reply``) and the camera's
(``on_camera_datagram``, ``after_camera``). A packet's arrival is its kernel stamp, taken back
from the latency the service itself measured. The stamps cost a few microseconds each, so the
absolute figures are a little above ``bench_latency``'s; the order of work is what is measured.

Printed and saved per link (us, p50/p90/p99): arrival -> its reader pass began (negative: the
packet came while the pass was already running), arrival -> its reply path began, the reply
path, the sendto, arrival -> sent; for the link answered second, the time it spent waiting on
the other link's reply (path and sendto); and in how many cycles any after-reply or camera work
ran between a packet's arrival and the start of its reply path (the rule that a queued packet
is answered before any link's after-reply work), with the time it took.
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import select
import sys
import tempfile
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import bench_latency as bl
import numpy as np

REPO = Path(__file__).resolve().parent.parent
TRACE_ENV = "RSI_REPLY_ORDER_TRACE"
#: Work that is not a reply: it must not stand between a queued packet and its reply.
BACKGROUND = ("after_reply", "on_camera_datagram", "after_camera")


def serve(argv: Sequence[str]) -> int:
    """``rsi-controller`` with its parts stamped; the stamps go to $RSI_REPLY_ORDER_TRACE."""
    from rsi_controller.cli import main
    from rsi_controller.service.core import ServiceCore
    from rsi_controller.service.runtime import Service

    stamps: list[tuple[Any, ...]] = []
    clock = time.perf_counter

    def stamped(cls: type, method: str) -> None:
        inner = getattr(cls, method)

        def wrapper(self: Any, *args: Any) -> Any:
            t0 = clock()
            result = inner(self, *args)
            name = args[0] if args and isinstance(args[0], str) else ""
            extra = [a for a in args[1:2] if isinstance(a, float)]
            stamps.append((method, name, t0, clock(), *extra))
            return result

        setattr(cls, method, wrapper)

    inner_readable = Service._on_krc_readable

    def on_krc_readable(self: Service, name: str) -> list[str]:
        t0 = clock()
        queued = select.select(list(self.socks.values()), [], [], 0)[0]
        names = [n for n, s in self.socks.items() if s in queued]
        answered = inner_readable(self, name)
        stamps.append(("pass", name, t0, clock(), names, answered))
        return answered

    Service._on_krc_readable = on_krc_readable  # type: ignore[method-assign]
    stamped(ServiceCore, "on_krc_datagram")
    stamped(ServiceCore, "on_reply_sent")  # args: name, latency (kernel arrival -> sendto)
    for method in BACKGROUND:
        stamped(ServiceCore, method)

    def dump() -> None:
        Path(os.environ[TRACE_ENV]).write_text(json.dumps(stamps))

    atexit.register(dump)
    return main(list(argv))


def _pcts(values: Sequence[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "p50": None, "p90": None, "p99": None}
    a = np.asarray(values, dtype=float)
    return {
        "n": len(values),
        "p50": round(float(np.percentile(a, 50)), 1),
        "p90": round(float(np.percentile(a, 90)), 1),
        "p99": round(float(np.percentile(a, 99)), 1),
    }


def analyse(stamps: list[list[Any]]) -> dict[str, Any]:
    """Per link: where a reply's time went, from the stamps of one run (see the docstring)."""
    # Stamps are appended when a call returns: a pass's own calls come before it.
    background = [(s[2], s[3]) for s in stamps if s[0] in BACKGROUND]
    passes: list[dict[str, Any]] = []
    calls: list[list[Any]] = []
    for s in stamps:
        if s[0] == "pass":
            passes.append({"t0": s[2], "queued": s[4], "answered": s[5], "calls": calls})
            calls = []
        else:
            calls.append(s)
    links = ("master", "slave")
    parts: dict[str, dict[str, list[float]]] = {
        n: {
            k: []
            for k in (
                "arrival_to_pass",
                "arrival_to_reply_path",
                "reply_path",
                "sendto",
                "arrival_to_sent",
                "waited_for_other_link",
                "background_before_reply_path",
            )
        }
        for n in links
    }
    waited_on_background = dict.fromkeys(links, 0)
    second = dict.fromkeys(links, 0)
    both_in_one_pass = 0
    for p in passes:
        paths = {c[1]: c for c in p["calls"] if c[0] == "on_krc_datagram"}
        sent = {c[1]: c for c in p["calls"] if c[0] == "on_reply_sent"}
        if len(sent) == 2:
            both_in_one_pass += 1
        order = sorted(sent, key=lambda n: sent[n][2])
        for i, n in enumerate(order):
            path, reply = paths[n], sent[n]
            t_rx = path[3] - reply[4]  # stamped just before its sendto
            q = parts[n]
            q["arrival_to_pass"].append(1e6 * (p["t0"] - t_rx))
            q["arrival_to_reply_path"].append(1e6 * (path[2] - t_rx))
            q["reply_path"].append(1e6 * (path[3] - path[2]))
            q["sendto"].append(1e6 * (reply[2] - path[3]))
            q["arrival_to_sent"].append(1e6 * reply[4])
            if i > 0:
                second[n] += 1
                other = order[i - 1]
                begun = max(t_rx, paths[other][2])
                q["waited_for_other_link"].append(1e6 * max(0.0, sent[other][3] - begun))
            overlap = sum(
                max(0.0, min(end, path[2]) - max(start, t_rx)) for start, end in background
            )
            q["background_before_reply_path"].append(1e6 * overlap)
            waited_on_background[n] += overlap > 0
    return {
        "cycles_both_answered_in_one_pass": both_in_one_pass,
        "links": {
            n: {
                "answered_second": second[n],
                "cycles_background_work_before_reply": waited_on_background[n],
                **{k: _pcts(v) for k, v in parts[n].items()},
            }
            for n in links
        },
    }


def print_report(result: dict[str, Any]) -> None:
    print(
        f"cycles with both links answered in one reader pass: {result['cycles_both_answered_in_one_pass']}"
    )
    print(f"{'link':6s} {'us':32s} {'p50':>8s} {'p90':>8s} {'p99':>8s} {'n':>6s}")
    for n, link in result["links"].items():
        for k, v in link.items():
            if isinstance(v, dict):
                print(
                    f"{n:6s} {k:32s} {bl._f(v['p50']):>8s} {bl._f(v['p90']):>8s} "
                    f"{bl._f(v['p99']):>8s} {v['n']:6d}"
                )
        print(
            f"{n:6s} answered second in {link['answered_second']} cycles; after-reply or camera "
            f"work before its reply path in {link['cycles_background_work_before_reply']}"
        )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=4.0, metavar="S")
    ap.add_argument("--cycles", type=int, default=12, choices=(12, 4), help="ms")
    ap.add_argument("--fifo", type=int, default=0, metavar="PRIO", help="as bench_latency's")
    ap.add_argument(
        "--out", type=Path, default=REPO / "benchmarks" / "results" / "reply_order.json"
    )
    args = ap.parse_args(argv)
    bl.FIFO_PRIORITY = args.fifo
    here = Path(__file__).resolve().parent
    bl.CONTROLLER_CMD = (
        f"import sys; sys.path.insert(0, {str(here)!r}); from reply_order import serve; "
        "sys.exit(serve(sys.argv[1:]))"
    )
    facts = bl.machine_facts()
    with tempfile.TemporaryDirectory(prefix="reply_order_") as tmp:
        work = Path(tmp)
        exe = bl.build_client(work)
        cell, data = bl.make_cell(work / "cell", args.cycles)
        trace = work / "trace.json"
        os.environ[TRACE_ENV] = str(trace)
        try:
            case = bl.run_case(exe, "controller", args.cycles, args.duration, work, cell, data)
        except bl.BenchError as exc:
            print(f"reply_order: {exc}", file=sys.stderr)
            return 2
        result = analyse(json.loads(trace.read_text()))
    result["client_latency_us"] = {n: bl.stats(v) for n, v in case["latency_us"].items()}
    result["compute_ahead"] = case["controller_log"]["compute_ahead"]
    result["poll_window"] = case["controller_log"]["poll_window"]
    out = {
        "command": "python3 benchmarks/reply_order.py " + " ".join(argv or sys.argv[1:]),
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": facts,
        "load_avg_before": case["load_avg_before"],
        "load_avg_after": case["load_avg_after"],
        "cycle_ms": args.cycles,
        "fifo": args.fifo,
        "result": result,
    }
    print_report(result)
    print(
        f"client (rx - send): master p50 {result['client_latency_us']['master']['p50']}, "
        f"slave p50 {result['client_latency_us']['slave']['p50']} us; "
        f"load {case['load_avg_before'][0]:.2f} -> {case['load_avg_after'][0]:.2f}"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
