"""The ``rsi-controller`` command line: parse arguments, load the cell, call into the layers.

Exit codes: 0 success, 1 the command ran and found a problem (e.g. an infeasible task),
2 bad input (a broken cell file, a missing file, wrong arguments).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rsi_controller.config import CellConfig, ConfigError, LinkConfig, default_cell_path, load_cell
from rsi_controller.errors import RsiControllerError
from rsi_controller.service import SessionError

if TYPE_CHECKING:
    from rsi_controller.config import Variant
    from rsi_controller.control.task import MasterTask

EXIT_OK = 0
EXIT_PROBLEM = 1
EXIT_BAD_INPUT = 2


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _load(path: str | None) -> CellConfig:
    return load_cell(Path(path) if path else default_cell_path())


def _summary(cell: CellConfig) -> str:
    deg = math.degrees
    lines = [f"cell {cell.source}"]
    for link in cell.links:
        lines.append(
            f"  {link.name:<6} listen {link.listen_host}:{link.listen_port} <- KRC {link.krc_ip}  "
            f"SENTYPE={link.sentype} cycle={link.cycle_ms} ms {link.correction_mode} "
            f"Timeout={link.timeout_cycles}  send={len(link.send)} receive={len(link.receive)}"
        )
        lines.append(f"         {_rsi_generation(link)}")
        lines.append(
            "         start pose [deg] " + " ".join(f"{deg(a):7.2f}" for a in link.start_pose)
        )
    cam = cell.camera
    lines.append(
        f"  camera listen {cam.listen_host}:{cam.listen_port} <- {cam.source_ip}  body {cam.body_id}"
        f"  {cam.period_s * 1e3:.0f} ms period, {cam.latency_s * 1e3:.0f} ms latency"
    )
    lines.append(
        f"         body {cam.body_id} is the id on the wire (DTrack2's output counts from 0): "
        f'the DTrack2 GUI lists it as "body {cam.body_id + 1}"'
    )
    m = cell.model
    lines.append(
        f"  platform {m.platform.mass:.0f} kg {m.platform.size[0]}x{m.platform.size[1]}x"
        f"{m.platform.size[2]} m, {len(m.cables.anchors)} cables k={m.cables.stiffness:.3g} N/m"
    )
    lines.append(
        f"  payloads master {m.master_payload.name} {m.master_payload.mass:.1f} kg, "
        f"slave {m.slave_payload.name} {m.slave_payload.mass:.1f} kg"
    )
    s = cell.limits.slave
    lines.append("  slave limits [deg]  lower " + " ".join(f"{deg(x):7.1f}" for x in s.lower))
    lines.append("                      upper " + " ".join(f"{deg(x):7.1f}" for x in s.upper))
    lines.append("                  vel [deg/s] " + " ".join(f"{deg(x):7.1f}" for x in s.velocity))
    c = cell.controller
    lines.append(
        f"  controller mode={c.mode} variant={c.variant} combine={c.combine} "
        f"Kd={list(c.kd)} anti_windup={c.anti_windup}"
    )
    ident = c.identification
    lines.append(
        f"  identification {'on' if ident.enabled else 'off'}: payloads +-"
        f"{ident.payload_mass_range:.0%}, com {ident.payload_com_range_m * 1e3:g} mm, links +-"
        f"{ident.link_mass_range:.0%}, rate {ident.rate_limit_per_s:.0%} of a range per s"
    )
    lines.append(
        f"  task {cell.task.file} (source={cell.task.source}, rest {cell.task.rest_s:g} s)"
    )
    return "\n".join(lines)


def _rsi_generation(link: LinkConfig) -> str:
    from rsi_controller.protocol.krc_common import context_file_name, rsi_generation

    return (
        f"rsi_version {link.rsi_version}: {rsi_generation(link)}, context {context_file_name(link)}"
    )


def _cmd_check_config(args: argparse.Namespace) -> int:
    cell = _load(args.cell)
    print(_summary(cell))
    print("OK")
    return EXIT_OK


def _cmd_run(args: argparse.Namespace) -> int:
    from rsi_controller.service import logs
    from rsi_controller.service.runtime import run_service

    cell = _load(args.cell)
    writer = logs.configure(
        args.log_format or cell.service.log_format, args.log_level or cell.service.log_level
    )
    log = logs.get_logger(service="rsi-controller")
    log.info(
        "startup",
        cell=str(cell.source),
        master=f"{cell.master.listen_host}:{cell.master.listen_port}",
        slave=f"{cell.slave.listen_host}:{cell.slave.listen_port}",
        camera_port=cell.camera.listen_port,
        mode=cell.controller.mode,
        variant=cell.controller.variant,
        combine=cell.controller.combine,
        kd=list(cell.controller.kd),
        task=str(cell.task.file),
        task_source=cell.task.source,
    )
    record = Path(args.record) if args.record else cell.service.record_path
    try:
        final = run_service(cell, record=record, max_duration_s=args.max_duration)
    except OSError as exc:
        log.error("startup_failed", error=str(exc))
        writer.close()
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    writer.close()
    return EXIT_OK if final["state"] == "stopped" else EXIT_PROBLEM


def _cmd_monitor(args: argparse.Namespace) -> int:
    from rsi_controller.analysis.monitor import follow

    return follow(args.log, once=args.once)


def _cmd_krc_config(args: argparse.Namespace) -> int:
    from rsi_controller.protocol.krc_files import KrcFileError, compare_cell_files, write_cell_files

    cell = _load(args.cell)
    # By default the files go beside the cell, where the emulator looks for them; never into
    # an installed package's data (the bundled default cell).
    out = Path(args.out) if args.out else (cell.source.parent if args.cell else Path("krc_config"))
    try:
        if args.check:
            problems = compare_cell_files(cell, out, emulator=args.emulator)
            for problem in problems:
                print(problem)
            print(
                "KRC files differ; regenerate with: rsi-controller krc-config"
                if problems
                else f"KRC files under {out} match {cell.source.name}"
            )
            return EXIT_PROBLEM if problems else EXIT_OK
        for path in write_cell_files(cell, out, emulator=args.emulator):
            print(f"wrote {path}")
    except KrcFileError as exc:
        print(f"error: {exc.reason}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return EXIT_OK


def _cmd_init(args: argparse.Namespace) -> int:
    from rsi_controller.defaults import DefaultsError
    from rsi_controller.defaults.copy import write_editable_copy

    target = Path(args.dir)
    try:
        written = write_editable_copy(target)
    except DefaultsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for path in written:
        print(f"wrote {path}")
    cell = target / "cell.yaml"
    print(
        f"\nan editable cell for a new installation is in {target}/. Next:\n"
        f"  edit {cell} (KRC and camera addresses, ports, payloads, limits)\n"
        f"  rsi-controller check-config {cell}\n"
        f"  rsi-controller krc-config {cell} --out {target}   (after each edit; copy "
        f"{target}/master and {target}/slave to the KRCs)"
    )
    return EXIT_OK


def _cmd_lint_krc(args: argparse.Namespace) -> int:
    from rsi_controller.protocol.krc_files import KrcFileError, lint_krc_file

    link = limits = None
    if args.link:
        cell = _load(args.cell)
        link = cell.master if args.link == "master" else cell.slave
        limits = cell.limits.master if args.link == "master" else cell.limits.slave
    status = EXIT_OK
    for name in args.files:
        try:
            findings = lint_krc_file(
                Path(name),
                correction_mode=args.mode,
                link=link,
                limits=limits,
                emulator=args.emulator,
            )
        except KrcFileError as exc:
            print(f"{name}: error: {exc.reason}", file=sys.stderr)
            status = EXIT_BAD_INPUT
            continue
        for finding in findings:
            print(f"{name}: {finding}")
        if not findings:
            print(f"{name}: OK")
        elif status == EXIT_OK:
            status = EXIT_PROBLEM
    return status


def _cmd_check_correction(args: argparse.Namespace) -> int:
    from rsi_controller.config import AXIS_NAMES
    from rsi_controller.service.probe import ProbeError, run_probe

    cell = _load(args.cell)
    link = cell.master if args.link == "master" else cell.slave
    try:
        result = run_probe(link, AXIS_NAMES.index(args.axis), args.step_deg, wait_s=args.wait)
    except ProbeError as exc:
        print(f"error: {exc.reason}", file=sys.stderr)
        return EXIT_BAD_INPUT
    cycle = f"IPOC step {result.ipoc_step_ms} ms" if result.ipoc_step_ms else "IPOC step unknown"
    if result.applied:
        print(
            f"{link.name}: corrections apply: AIPos {args.axis} moved {result.moved_deg:+.4f} deg "
            f"for a {args.step_deg:+g} deg step, {result.cycles} packets after it ({cycle})"
        )
    elif not result.conclusive:
        print(
            f"{link.name}: inconclusive: AIPos {args.axis} moved {result.moved_deg:+.4f} deg, "
            "but the KRC counted late replies during the step; run the check again"
        )
    else:
        print(
            f"{link.name}: corrections do NOT apply: AIPos {args.axis} moved "
            f"{result.moved_deg:+.4f} deg for a {args.step_deg:+g} deg step ({cycle}). "
            "With #IPO use #IPO_FAST (cycle_ms: 4) and regenerate the KRC files."
        )
    if not result.stopped:
        print("RECEIVE has no Stop element: end the KRL program on the smartPAD")
    return EXIT_OK if result.applied else EXIT_PROBLEM


def _cmd_demo(args: argparse.Namespace) -> int:
    import time

    from rsi_controller.experiments import demo, demo_table
    from rsi_controller.experiments.progress import tracker_for

    out = Path(args.out)
    t0 = time.perf_counter()
    print(
        f"rsi-controller demo: car dusting against the bundled emulator (lockstep, real UDP "
        f"on loopback), output in {out}/",
        flush=True,
    )
    tracker = tracker_for(sys.stdout)
    try:
        metrics = demo(
            out,
            cell_path=Path(args.cell) if args.cell else None,
            seed=args.seed,
            duration_s=args.duration,
            progress=tracker.message,
            tracker=tracker,
        )
    finally:
        tracker.close()
    print()
    print(f"{metrics['scenario']} (seed {metrics['seed']}, {metrics['duration_s']:.0f} s per run)")
    print(demo_table(metrics))
    print()
    print(
        f"wrote {out}/metrics.json, "
        + ", ".join(f"{out}/{f}" for f in metrics["figures"])
        + f" and the recordings ({time.perf_counter() - t0:.0f} s)"
    )
    comp = metrics["runs"]["ff+fb"]
    broke = [r for r in ("master", "slave") if comp["links"][r]["broke_off"]]
    if broke or comp["slave"]["limit_violations"]:
        print(
            f"PROBLEM: broke off {broke}, slave limit violations "
            f"{comp['slave']['limit_violations']}",
            file=sys.stderr,
        )
        return EXIT_PROBLEM
    return EXIT_OK


def _cmd_posture(args: argparse.Namespace) -> int:
    from rsi_controller.control.posture import coupling_condition, optimal_start_pose
    from rsi_controller.dynamics import CellModel

    cell = _load(args.cell)
    model = CellModel(cell.model, gravity=False)
    for variant in ("decoupled", "full"):
        res = optimal_start_pose(cell, model, variant)
        current = coupling_condition(model, cell.slave.start_pose, variant)
        tool = "down" if res.tool_down else "up" if res.tool_down is False else "-"
        print(
            f"{variant:9s} optimum q_deg={list(res.q_deg)} kappa={res.condition_number:.3f} "
            f"(tool {tool}, {res.feasible_starts}/{res.starts} starts feasible); "
            f"cell start pose kappa={current:.3f}"
        )
    return EXIT_OK


def _cmd_check_task(args: argparse.Namespace) -> int:
    from rsi_controller.control.check import check_task, format_report
    from rsi_controller.control.task import TaskError
    from rsi_controller.task_file import load_task

    cell = _load(args.cell)
    task_path = Path(args.task) if args.task else cell.task.file
    try:
        task = load_task(task_path, cell.task.rest_s, cell.limits.master)
    except TaskError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    start_error = max(abs(a - b) for a, b in zip(task.start, cell.master.start_pose, strict=True))
    print(
        f"task {task_path}: {task.duration_s:.1f} s; slave start pose [deg] "
        + " ".join(f"{math.degrees(a):.2f}" for a in cell.slave.start_pose)
    )
    if start_error > math.radians(0.01):
        print(
            f"  note: the task starts {math.degrees(start_error):.2f} deg from "
            "links.master.start_pose_deg; the service will refuse to stream it"
        )
    variants = [args.variant] if args.variant else [cell.controller.variant]
    if args.retime:
        # The rest before the motion costs checking time and cannot need compensation.
        return _retime_task(cell, load_task(task_path, 0.0, cell.limits.master), variants[0], args)
    status = EXIT_OK
    for variant in variants:
        report = check_task(cell, task, variant)
        print(format_report(report, task))
        if not report.feasible:
            status = EXIT_PROBLEM
    return status


def _retime_task(
    cell: CellConfig, task: MasterTask, variant: Variant, args: argparse.Namespace
) -> int:
    """check-task --retime: stretch the task in time (same path) until the slave can follow."""
    import yaml

    from rsi_controller.control.check import format_report, retime_task

    if args.out is None:
        print("error: --retime needs --out FILE", file=sys.stderr)
        return EXIT_BAD_INPUT
    result = retime_task(cell, task, variant, max_slowdown=args.max_slowdown)
    print(format_report(result.before, task))
    out = Path(args.out)
    doc, rows = result.task.to_document()
    doc = {"description": f"{task.source} retimed for the {variant} slave", **doc}
    if rows is not None:
        csv_path = out.with_suffix(".csv")
        csv_path.write_text("\n".join(",".join(r) for r in rows) + "\n", encoding="utf-8")
        doc["csv"] = csv_path.name
    if result.slowdown == 1.0 and result.feasible:
        print("already feasible: the task is written unchanged")
    else:
        stretched = ", ".join(f"{i}: x{f:.2f}" for i, f in enumerate(result.factors) if f > 1.0)
        print(
            f"retimed: motion {task.motion_s:.2f} s -> {result.task.motion_s:.2f} s "
            f"(slow-down x{result.slowdown:.2f}; segments stretched {stretched})"
        )
        print(format_report(result.after, result.task))
    out.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None), encoding="utf-8")
    print(f"wrote {out}")
    if not result.feasible:
        print(
            f"error: no time scaling up to x{args.max_slowdown:g} makes the task feasible",
            file=sys.stderr,
        )
        return EXIT_PROBLEM
    return EXIT_OK


def _cmd_experiment(args: argparse.Namespace) -> int:
    import time

    from rsi_controller.experiments import ExperimentError, experiment, run_all
    from rsi_controller.experiments.progress import tracker_for
    from rsi_controller.service import SessionError

    out = Path(args.out)
    cell_path = Path(args.cell) if args.cell else None
    t0 = time.perf_counter()
    print(
        f"rsi-controller experiment {args.name}{' (short)' if args.short else ''}: lockstep "
        f"emulator runs over real UDP on loopback, output in {out}/",
        flush=True,
    )
    tracker = tracker_for(sys.stdout)
    progress = tracker.message
    jobs = args.jobs
    try:
        if args.name == "all":
            summary = run_all(
                out,
                cell_path=cell_path,
                seed=args.seed,
                short=args.short,
                progress=progress,
                jobs=jobs,
                tracker=tracker,
            )
            tracker.close()
            print(
                f"wrote {out}/summary.md, {out}/{summary['figure']} and one directory per "
                f"experiment ({summary['runs']} runs, {jobs} at a time, "
                f"{time.perf_counter() - t0:.0f} s)"
            )
        else:
            metrics = experiment(
                args.name,
                out,
                cell_path=cell_path,
                seed=args.seed,
                short=args.short,
                progress=progress,
                jobs=jobs,
                tracker=tracker,
            )
            tracker.close()
            print(
                f"wrote {out}/metrics.json, "
                + ", ".join(f"{out}/{f}" for f in metrics["figures"])
                + f" ({jobs} runs at a time, {time.perf_counter() - t0:.0f} s)"
            )
    except ExperimentError as exc:
        tracker.close()
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SessionError as exc:
        tracker.close()
        print(f"error: a run failed: {exc}", file=sys.stderr)
        return EXIT_PROBLEM
    except BaseException:
        tracker.close()
        raise
    return EXIT_OK


def _cmd_report(args: argparse.Namespace) -> int:
    from rsi_controller.analysis.report import ReportError, format_summary, report

    cell = _load(args.cell) if args.cell else None
    out = Path(args.out)
    try:
        result = report([Path(r) for r in args.recordings], out, cell=cell)
    except ReportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for entry in result["recordings"]:
        print(format_summary(entry))
    print(f"wrote {out}/report.json, {out}/report.txt and the figures")
    return EXIT_OK


Command = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rsi-controller",
        description="Reactionless control of two KUKA arms on a cable-suspended platform (KUKA RSI).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "check-config",
        help="validate a cell file and print its summary",
        description="Validate a cell YAML; exit 0 with a summary or 2 with every error.",
    )
    p.add_argument("cell", nargs="?", help="cell YAML (default: the bundled default cell)")
    p.set_defaults(func=_cmd_check_config)

    p = sub.add_parser(
        "run",
        help="the production service: talk RSI to both KRCs",
        description="Listen for both KRCs and the camera and run the compensation "
        "until SIGINT/SIGTERM (ramp down, Stop=1, exit 0). Start it "
        "before the KRL programs call RSI_ON.",
    )
    p.add_argument("cell", nargs="?", help="cell YAML (default: the bundled default cell)")
    p.add_argument(
        "--record",
        help="per-cycle recording, Parquet (default: service.record_path); a taken name "
        "becomes STEM-1, STEM-2 ... beside it, never overwritten",
    )
    p.add_argument("--log-format", choices=["json", "console"], help="override service.log_format")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    p.add_argument(
        "--max-duration",
        type=float,
        metavar="S",
        help="request a clean stop after S seconds (tests, trials)",
    )
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser(
        "monitor",
        help="live terminal view of a running service from its JSON log",
        description="Follow a service's JSON log (a growing file, or - for stdin, "
        "e.g. journalctl -o cat -f) and redraw about once a second.",
    )
    p.add_argument("log", nargs="?", default="-", help="log file, or - for stdin (default)")
    p.add_argument("--once", action="store_true", help="read what is there, print one screen, exit")
    p.set_defaults(func=_cmd_monitor)

    p = sub.add_parser(
        "krc-config",
        help="generate the RSI/KRL files for both KRCs",
        description="Write OUT/master/ and OUT/slave/: the RSI Ethernet config, the "
        "RSI context (.rsi.xml for rsi_version 3, .rsix for 4/5) and the KRL program "
        "(.src/.dat) of each KRC, generated from the cell. Output is byte-for-byte "
        "reproducible. Refuses addresses a KRC cannot send to (loopback, its internal "
        "192.168.0.x subnet, unspecified) unless --emulator.",
    )
    p.add_argument("cell", nargs="?", help="cell YAML (default: the bundled default cell)")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="output directory (default: the directory of CELL, where the emulator reads "
        "them; ./krc_config without CELL)",
    )
    p.add_argument(
        "--emulator",
        action="store_true",
        help="files for the bundled emulator on loopback; their headers say so",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="write nothing; exit 1 if the files under DIR differ from the cell's",
    )
    p.set_defaults(func=_cmd_krc_config)

    p = sub.add_parser(
        "init",
        help="write an editable copy of the default cell for a new installation",
        description="Write DIR/cell.yaml with its tasks, the arm model and both KRCs' files "
        "(DIR/master, DIR/slave) generated from it. Refuses to overwrite any file.",
    )
    p.add_argument(
        "dir", metavar="DIR", help="directory to create or fill (must not hold the files)"
    )
    p.set_defaults(func=_cmd_init)

    p = sub.add_parser(
        "lint-krc",
        help="check RSI Ethernet configs and contexts, e.g. ones from a KRC or RSIVisual",
        description="Read RSI Ethernet config XML files and list problems: HOLDON "
        "vs correction mode, channel INDX, missing AK/DEF_AIPos/"
        "DEF_Delay/Stop, IPOC listed. RSI contexts (.rsi.xml, .rsix) are checked for the "
        "objects and wiring the service needs and, with --link, compared parameter by "
        "parameter with the context the cell generates. Exit 0 clean, 1 findings, "
        "2 unreadable.",
    )
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument(
        "--mode",
        choices=["relative", "absolute"],
        help="correction mode the HOLDON values must fit",
    )
    p.add_argument(
        "--link",
        choices=["master", "slave"],
        help="also compare with this link of the cell (its mode wins over --mode)",
    )
    p.add_argument("--cell", help="cell YAML for --link (default: the bundled default cell)")
    p.add_argument(
        "--emulator", action="store_true", help="accept a loopback IP_NUMBER (emulator files)"
    )
    p.set_defaults(func=_cmd_lint_krc)

    p = sub.add_parser(
        "check-correction",
        help="on site: does this KRC apply RSI corrections (e.g. with #IPO)?",
        description="Answer one KRC like the service, send one small AK step on one axis, "
        "check that AIPos follows, take the step back and end RSI_MOVECORR() with Stop=1. "
        "Run it in T1 with the link's KRL program (docs/krc-setup.md, section 4). Exit 0 the "
        "correction applied, 1 it did not (or inconclusive), 2 no KRC or bad input.",
    )
    p.add_argument("cell", nargs="?", help="cell YAML (default: krc_config/cell.yaml)")
    p.add_argument("--link", choices=["master", "slave"], required=True)
    p.add_argument("--axis", choices=["A1", "A2", "A3", "A4", "A5", "A6"], default="A6")
    p.add_argument(
        "--step-deg", type=float, default=0.05, help="the step in deg (default 0.05, at most 0.5)"
    )
    p.add_argument(
        "--wait", type=float, default=120.0, metavar="S", help="wait this long for packets"
    )
    p.set_defaults(func=_cmd_check_correction)

    p = sub.add_parser(
        "demo",
        help="the car-dusting manoeuvre against the bundled emulator",
        description="Run the emulator (lockstep) and the service over real UDP on "
        "loopback: the default manoeuvre without and with "
        "compensation; print a comparison, write metrics.json, the "
        "recordings and PNG plots into --out.",
    )
    p.add_argument("--out", default="demo-out", help="output directory (default: demo-out)")
    p.add_argument("--cell", help="cell YAML (default: the bundled default cell)")
    p.add_argument("--seed", type=int, default=1, help="emulator seed (noise, faults)")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="emulated seconds per run (default: the whole task)",
    )
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser(
        "check-task",
        help="validate a master task for the slave on the model alone",
        description="Run the feedforward QP over a whole master task on the model "
        "(platform held at rest, no feedback) and print the share of "
        "fully cancelled cycles, worst/RMS unmet momentum, the tightest "
        "slave joint margins and the first limit hit. Exit 0 feasible, "
        "1 infeasible for the variant, 2 bad input.",
    )
    p.add_argument("cell", nargs="?", help="cell YAML (default: the bundled default cell)")
    p.add_argument("--task", metavar="FILE", help="task file (default: the cell's task.file)")
    p.add_argument(
        "--variant",
        choices=["3joint", "decoupled", "full"],
        help="slave variant (default: the cell's controller.variant)",
    )
    p.add_argument(
        "--retime",
        action="store_true",
        help="write a time scaling of the task (same path) that the slave can follow to --out",
    )
    p.add_argument("--out", metavar="FILE", help="retimed task file (with --retime)")
    p.add_argument(
        "--max-slowdown",
        type=float,
        default=20.0,
        metavar="X",
        help="longest motion allowed, as a multiple of the original (default 20)",
    )
    p.set_defaults(func=_cmd_check_task)

    p = sub.add_parser(
        "posture",
        help="the slave start pose of minimum coupling condition number (paper Eq. 17)",
        description="Search the slave's start configuration that minimises the condition "
        "number of the coupling the feedforward inverts, for the decoupled and the full "
        "variant, and compare with the cell's links.slave.start_pose_deg.",
    )
    p.add_argument("cell", nargs="?", help="cell YAML (default: the bundled default cell)")
    p.set_defaults(func=_cmd_posture)

    p = sub.add_parser(
        "experiment",
        help="rerun one of the paper's comparisons on the emulator",
        description="Lockstep emulator runs over real UDP: fig5 (3-joint vs "
        "decoupled slave), fig7 (no control vs feedforward), fig8 "
        "(feedback vs feedforward + feedback), fig9 (slave joints of "
        "fig8), fig10 (dissipation of an initial swing, two gain sets), "
        "robustness (model error, camera latency, datagram loss), "
        "combine (sum vs joint QP), all (every one + summary.md); beyond the paper, not in "
        "all: idle (hours at rest, cars in a row), latency (a late camera, the sway observer), "
        "identify (online identification of the model error). "
        "Writes metrics.json, PNG figures and the recordings.",
    )
    p.add_argument(
        "name",
        choices=[
            *("fig5", "fig7", "fig8", "fig9", "fig10", "robustness", "combine", "all"),
            *("preview", "idle", "latency", "identify"),
        ],
    )
    p.add_argument(
        "--out", default="experiments-out", help="output directory (default: experiments-out)"
    )
    p.add_argument("--cell", help="cell YAML (default: the bundled default cell)")
    p.add_argument("--seed", type=int, default=1, help="emulator seed (noise, faults)")
    p.add_argument(
        "--short", action="store_true", help="a few emulated seconds per run (tests, smoke checks)"
    )
    p.add_argument(
        "--jobs",
        type=_positive_int,
        default=os.cpu_count() or 1,
        metavar="N",
        help="lockstep runs at once, each in its own process (default: the cores, "
        f"{os.cpu_count() or 1} here)",
    )
    p.set_defaults(func=_cmd_experiment)

    from rsi_controller.experiments.sweep_cli import add_sweep_parser

    add_sweep_parser(sub, _positive_int)

    p = sub.add_parser(
        "report",
        help="figures and link statistics from controller recordings",
        description="Plot any recording (*.controller.parquet, from the emulator or "
        "from rsi-controller run on the cell): platform (emulator "
        "ground truth when a sibling *.truth.parquet exists, else the "
        "camera estimate), measured and commanded joints, latency "
        "histogram, late replies and IPOC gaps over time, uncancelled "
        "momentum; report.json and report.txt summarise.",
    )
    p.add_argument("recordings", nargs="+", metavar="RECORDING")
    p.add_argument("--out", default="report-out", help="output directory (default: report-out)")
    p.add_argument("--cell", help="cell YAML, for joint limit lines and limit checks (optional)")
    p.set_defaults(func=_cmd_report)

    # Each further subcommand: one add_parser block here, its _cmd_* function above.
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Command = args.func
    try:
        return func(args)
    except ConfigError as exc:
        print(f"error: {exc.source}: {len(exc.errors)} problem(s)", file=sys.stderr)
        for err in exc.errors:
            print(f"  {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:  # e.g. a port already in use by another service or emulator
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SessionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_PROBLEM
    except RsiControllerError as exc:  # anything else the package rejected: bad input, said once
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
