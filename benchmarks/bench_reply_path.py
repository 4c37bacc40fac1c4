"""Time of the reply path per packet, with and without compute ahead (no sockets).

Run: python3 benchmarks/bench_reply_path.py [--cycles N] [--gap-ms MS] [--spin-ms MS] [--warm-codec]
                                            [--out FILE]
     python3 benchmarks/bench_reply_path.py --identification --cycles 1500 \
         --out benchmarks/results/reply_path_identification.json

Two ``ServiceCore`` of the default cell (task rest shortened to 0.5 s, so the strokes run) are fed
the same hand-written KRC packets and tracking frames, cycle by cycle and interleaved, so both see
the same load: one as the runtime feeds it (``after_reply`` after both links are answered: each
link's next command computed ahead), one without. The KRCs apply the corrections. Timed per
packet (perf_counter, in-process): ``on_krc_datagram`` (parse, every per-packet check, the
command, the reply), what stands between a packet's arrival and its reply, and separately
``after_reply`` (the work moved off the reply path). Reported per link and mode (us): median,
p90, p99, max, and how many packets were answered from a command computed ahead. The replies
of both cores are compared byte for byte. Results go to benchmarks/results/reply_path.json.

``--identification``: two more cores, the same two modes with online identification on
("ahead+id", "full+id"; "ahead" and "full" then have it off), interleaved in the same loop, the
replies compared within each setting; every second frame comes with the packets (the runtime
takes it first and the slave's packet takes the full path), the others between the cycles.
Reported besides: each packet's CPU time (the thread's clock, less disturbed by other work on a
shared machine), the slave's on the cycles that bring a frame and the cycle after (where the
identifier's per-frame update falls), and ``after_reply``'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from machine import machine_facts

from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.service.core import ServiceCore
from rsi_controller.service.poll_window import warm_codec

REPO = Path(__file__).resolve().parents[1]
DT_MS = 12
MODES = ("ahead", "full")


def rob(ipoc: int, axes_deg: np.ndarray) -> bytes:
    axes = " ".join(f'A{i + 1}="{a:.4f}"' for i, a in enumerate(axes_deg))
    cart = 'X="0" Y="0" Z="0" A="0" B="0" C="0"'
    return (
        f'<Rob Type="KUKA"><RIst {cart}/><RSol {cart}/><AIPos {axes}/><ASPos {axes}/>'
        f'<Delay D="0"/><IPOC>{ipoc}</IPOC></Rob>'
    ).encode()


def frame(n: int, t: float) -> bytes:
    x, y = 2.0 * math.sin(1.8 * t), 1.5 * math.cos(2.3 * t)  # mm: a sway for the feedback
    return (
        f"fr {n}\r\nts {t:.6f}\r\n6d 1 [1 1.000][{x:.3f} {y:.3f} 0.000]"
        "[1.000000 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000 0.000000 1.000000]\r\n"
    ).encode()


def stats(us: list[float]) -> dict[str, float]:
    a = np.asarray(us)
    return {
        "mean_us": round(float(a.mean()), 1),
        "median_us": round(float(np.median(a)), 1),
        "p90_us": round(float(np.percentile(a, 90)), 1),
        "p99_us": round(float(np.percentile(a, 99)), 1),
        "max_us": round(float(a.max()), 1),
        "n": int(a.size),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3000, help="12 ms cycles (3000: 36 s)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "reply_path.json")
    ap.add_argument(
        "--gap-ms",
        type=float,
        default=0.0,
        help="sleep this long before each cycle, as the service waits for the next packet "
        "(0: back to back, caches warm; 12: the caches and the CPU as a live 12 ms cycle finds them)",
    )
    ap.add_argument(
        "--spin-ms",
        type=float,
        default=0.0,
        help="of the gap, spend the last this long polling (busy, as the service's poll window "
        "before a packet is due) instead of sleeping",
    )
    ap.add_argument(
        "--warm-codec",
        action="store_true",
        help="every other cycle, before its packets, warm each link's codec on its previous "
        "packet (service/poll_window.py warm_codec, as the poll window does); the compute-ahead "
        "reply path is reported apart for the warmed and the other cycles",
    )
    ap.add_argument(
        "--identification",
        action="store_true",
        help="two more cores, the same two modes with online identification on ('ahead' and "
        "'full' then have it off); CPU time per packet; every second frame with the packets",
    )
    args = ap.parse_args(argv)
    load_before = os.getloadavg()
    base = load_cell(default_cell_path())
    cell = dataclasses.replace(base, task=dataclasses.replace(base.task, rest_s=0.5))
    settings = {"": cell}
    if args.identification:
        settings = {"": identification(cell, False), "+id": identification(cell, True)}
    cores = {f"{mode}{suffix}": ServiceCore(c) for suffix, c in settings.items() for mode in MODES}
    q = {
        mode: {
            "master": np.degrees(cell.master.start_pose),
            "slave": np.degrees(cell.slave.start_pose),
        }
        for mode in cores
    }
    reply_us: dict[str, dict[str, list[float]]] = {m: {"master": [], "slave": []} for m in cores}
    by_warm: dict[bool, dict[str, list[float]]] = {w: {"master": [], "slave": []} for w in (0, 1)}
    cpu_by_warm: dict[bool, dict[str, list[float]]] = {
        w: {"master": [], "slave": []} for w in (0, 1)
    }
    previous: dict[str, bytes] = {}
    after_us: dict[str, list[float]] = {"master": [], "slave": []}
    # --identification: CPU time per packet, the slave's on the cycles that bring a frame and
    # the cycle after (where the identifier's per-frame update falls), after_reply's.
    cpu_us: dict[str, dict[str, list[float]]] = {m: {"master": [], "slave": []} for m in cores}
    frame_cpu_us: dict[str, list[float]] = {m: [] for m in cores}
    after_cpu_us: dict[str, dict[str, list[float]]] = {
        m: {"master": [], "slave": []} for m in cores if m.startswith("ahead")
    }
    differ = 0
    gc.collect()
    gc.freeze()
    clock = time.perf_counter_ns
    for k in range(args.cycles):
        if args.gap_ms > 0:
            spin_s = min(args.spin_ms, args.gap_ms) / 1000
            time.sleep(args.gap_ms / 1000 - spin_s)
            until = time.perf_counter() + spin_s
            while time.perf_counter() < until:
                pass
        t = k * DT_MS / 1000
        replies: dict[str, dict[str, bytes]] = {m: {} for m in cores}
        warmed = args.warm_codec and k % 2 == 0 and bool(previous)
        if warmed:
            for name, data in previous.items():
                warm_codec(cores["ahead"].channels[name].codec, data)
        for mode, core in cores.items():
            ahead = mode.startswith("ahead")
            if k % 7 == 0:
                core.on_camera_datagram(frame(k // 7 + 1, t), t)
                # As the runtime: a frame between the cycles has the slave's next command
                # computed again; one that came with the packet is taken first, and the packet
                # then takes the full path (with --identification, every second frame).
                with_packet = args.identification and k % 14 == 7
                if ahead and not with_packet:
                    core.after_camera()
            for name, ipoc0 in (("master", 10_000_000), ("slave", 20_000_000)):
                data = rob(ipoc0 + DT_MS * (k + 1), q[mode][name])
                t0, c0 = clock(), time.thread_time_ns()
                reply = core.on_krc_datagram(name, data, t)
                reply_us[mode][name].append((clock() - t0) / 1e3)
                cpu_us[mode][name].append((time.thread_time_ns() - c0) / 1e3)
                if name == "slave" and k % 7 in (0, 1):
                    frame_cpu_us[mode].append(cpu_us[mode][name][-1])
                if mode == "ahead":
                    by_warm[warmed][name].append(reply_us[mode][name][-1])
                    cpu_by_warm[warmed][name].append((time.thread_time_ns() - c0) / 1e3)
                    previous[name] = data
                assert reply is not None
                replies[mode][name] = reply
                core.on_reply_sent(name, 1e-4)
                ak = reply.split(b"<AK ", 1)[1].split(b"/>", 1)[0].decode()
                inc = [float(v.split('"')[1]) for v in ak.split()]
                q[mode][name] = q[mode][name] + np.asarray(inc)
            if ahead:
                for name in ("master", "slave"):
                    t0, c0 = clock(), time.thread_time_ns()
                    core.after_reply(name)
                    after_cpu_us[mode][name].append((time.thread_time_ns() - c0) / 1e3)
                    if mode == "ahead":
                        after_us[name].append((clock() - t0) / 1e3)
        for suffix in settings:
            differ += int(replies[f"ahead{suffix}"] != replies[f"full{suffix}"])
    result = {
        "command": " ".join([Path(sys.argv[0]).name, *(argv or sys.argv[1:])]),
        "machine": machine_facts(load_before),
        "cycles": args.cycles,
        "gap_ms": args.gap_ms,
        "spin_ms": args.spin_ms,
        "cycles_with_differing_replies": differ,
        "reply_path": {
            mode: {name: stats(v) for name, v in per.items()} for mode, per in reply_us.items()
        },
        "after_reply": {name: stats(v) for name, v in after_us.items()},
        "compute_ahead": cores["ahead"].summary()["compute_ahead"],
        "warm_codec": {
            ("warmed" if w else "not_warmed"): {
                name: {"wall": stats(v), "cpu": stats(cpu_by_warm[w][name])}
                for name, v in per.items()
            }
            for w, per in by_warm.items()
        }
        if args.warm_codec
        else None,
        "state": {mode: core.safety.state.value for mode, core in cores.items()},
    }
    if args.identification:
        result["identification"] = {
            "reply_path_cpu": {
                mode: {name: stats(v) for name, v in per.items()} for mode, per in cpu_us.items()
            },
            "slave_frame_cycles_cpu": {mode: stats(v) for mode, v in frame_cpu_us.items()},
            "after_reply_cpu": {
                mode: {name: stats(v) for name, v in per.items()}
                for mode, per in after_cpu_us.items()
            },
            "compute_ahead": cores["ahead+id"].summary()["compute_ahead"],
            "summary": {
                mode: core.compensator.identification_summary() for mode, core in cores.items()
            },
        }
    for mode, per in result["reply_path"].items():
        for name, s in per.items():
            print(
                f"reply path {mode:5s} {name:6s}: median {s['median_us']} us, p99 {s['p99_us']} us"
            )
    for name, s in result["after_reply"].items():
        print(f"after_reply      {name:6s}: median {s['median_us']} us, p99 {s['p99_us']} us")
    for label, per in (result["warm_codec"] or {}).items():
        for name, s in per.items():
            print(
                f"ahead, {label:10s} {name:6s}: median {s['wall']['median_us']} us "
                f"(CPU {s['cpu']['median_us']} us), p99 {s['wall']['p99_us']} us"
            )
    for mode, s in (result.get("identification") or {}).get("slave_frame_cycles_cpu", {}).items():
        c = result["identification"]["reply_path_cpu"][mode]["slave"]
        print(
            f"slave CPU {mode:8s}: frame cycle and the next mean {s['mean_us']} us, p90"
            f" {s['p90_us']} us; all cycles mean {c['mean_us']} us, p99 {c['p99_us']} us"
        )
    for mode, per in (result.get("identification") or {}).get("after_reply_cpu", {}).items():
        print(f"after_reply CPU {mode:8s} slave: mean {per['slave']['mean_us']} us")
    print(f"compute ahead: {result['compute_ahead']}; cycles with differing replies: {differ}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if differ == 0 else 1


def identification(cell: CellConfig, enabled: bool) -> CellConfig:
    ident = dataclasses.replace(cell.controller.identification, enabled=enabled)
    return dataclasses.replace(
        cell, controller=dataclasses.replace(cell.controller, identification=ident)
    )


if __name__ == "__main__":
    raise SystemExit(main())
