"""The emulator over real UDP on loopback, against the echo responder (bounded, a few seconds)."""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rsi_controller.config import default_cell_path, load_cell
from rsi_emulator import Emulator
from rsi_emulator.cli import main as cli_main
from rsi_emulator.echo import EchoResponder
from rsi_emulator.scenario import Fault, Scenario, ScenarioError, load_scenario, parse_scenario
from rsi_emulator.testing import NO_DEPLOYED_FILES, cell_on_free_ports, write_cell_file

BASE = load_cell(default_cell_path())
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture()
def cell():  # type: ignore[no-untyped-def]
    return cell_on_free_ports(BASE)


def emulator(
    cell, scenario: Scenario | str | None = None, mode: str = "lockstep", seed: int = 1, **kw
) -> Emulator:  # type: ignore[no-untyped-def]
    return Emulator(cell, scenario, mode, seed, krc_dirs=NO_DEPLOYED_FILES, **kw)


def test_clean_lockstep_run_with_camera_frames(cell, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    cam = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam.bind(("127.0.0.1", cell.camera.listen_port))
    cam.settimeout(0.0)
    record = tmp_path / "truth.parquet"
    try:
        with EchoResponder(cell, krc_dirs=NO_DEPLOYED_FILES) as echo:
            summary = emulator(cell, "swing", record=record).run(
                1.2, summary_path=tmp_path / "s.json"
            )
        frames = []
        while True:
            try:
                frames.append(cam.recv(65536).decode())
            except BlockingIOError:
                break
    finally:
        cam.close()
    for link in summary.links.values():
        assert link["packets"] == 100 and link["replies"] == 100
        assert link["late"] == link["invalid"] == 0 and not link["broke_off"]
        assert link["latency_us"]["p50"] is not None
    assert echo.answered == {"master": 100, "slave": 100}
    # 1.2 s at 80 ms with 60 ms latency: frames sampled at 0, 80, ..., 1120 ms, all released by 1.2 s.
    assert len(frames) == 15
    stamps = [float(f.split("\r\n")[1].split()[1]) for f in frames]
    assert np.allclose(np.diff(stamps), 0.080, atol=1e-6)
    first = frames[0].split("\r\n")
    assert (
        first[0] == "fr 1" and first[1].startswith("ts ") and first[2].startswith("6d 1 [1 1.000][")
    )
    # The swing scenario starts 30 mm / -20 mm off centre.
    pos = [float(v) for v in first[2].split("][")[1].split()]
    assert pos[0] == pytest.approx(30.0, abs=3.0) and pos[1] == pytest.approx(-20.0, abs=3.0)
    # Read with Parquet's own reader: flat columns, one row per cycle.
    table = pq.read_table(record)
    assert table.num_rows == 100
    assert {"platform_q_x", "platform_q_qw", "slave_q_a6", "master_reply"} <= set(
        table.column_names
    )
    assert (table.column("master_reply").to_numpy() == 0).all()
    assert json.loads((tmp_path / "s.json").read_text())["links"]["slave"]["packets"] == 100
    assert summary.platform["xy_peak_mm"] == pytest.approx(36.06, abs=1.0)


def _faulty_scenario() -> Scenario:
    return dataclasses.replace(
        load_scenario("faults"),
        faults=(
            Fault("loss", "both", "both", 0.1, 0.5, probability=0.3),
            Fault("delay", "slave", "to_krc", 0.6, 0.7, delay_s=0.030),
            Fault("duplicate", "master", "from_krc", 0.7, 0.8, probability=0.5),
            Fault("reorder", "slave", "to_krc", 0.8, 0.9, probability=0.5),
            Fault("krc_restart", "master", "both", 0.9, 0.9, ipoc_jump=4000),
            Fault("silent", "master", "both", 1.0, 1.1),
        ),
        initial_xyz=(0.02, 0.0, 0.0),
        # Long enough that no reply misses it on a loaded machine: determinism, not timing.
        lockstep_timeout_s=1.0,
    )


def test_lockstep_is_deterministic(cell) -> None:  # type: ignore[no-untyped-def]
    results = []
    for _ in range(2):
        with EchoResponder(cell, krc_dirs=NO_DEPLOYED_FILES):
            emu = emulator(cell, _faulty_scenario(), seed=7)
            summary = emu.run(1.3)
        wall_clock = ("latency", "sent_at")  # wall-clock diagnostics, not emulated behaviour
        rec = {k: np.asarray(v) for k, v in emu._rec.items() if not any(w in k for w in wall_clock)}
        counts = {
            r: {k: v for k, v in link.items() if k != "latency_us"}
            for r, link in summary.links.items()
        }
        results.append((rec, counts))
    (rec_a, counts_a), (rec_b, counts_b) = results
    assert counts_a == counts_b
    assert counts_a["master"]["late"] > 0, "the faults must have bitten"
    assert counts_a["master"]["faults"].get("krc_restart") == 1
    for key in rec_a:
        assert np.array_equal(rec_a[key], rec_b[key]), key
    different_seed = emulator(cell, _faulty_scenario(), seed=8)
    with EchoResponder(cell, krc_dirs=NO_DEPLOYED_FILES):
        other = different_seed.run(1.3)
    assert (
        other.links["master"]["late"] != counts_a["master"]["late"]
        or other.links["slave"]["late"] != counts_a["slave"]["late"]
    )


@pytest.mark.parametrize("behaviour, kind", [("silent", "RSITimeout"), ("wrong_ipoc", "RSIBad")])
def test_break_off_after_timeout_over_udp(cell, behaviour: str, kind: str) -> None:  # type: ignore[no-untyped-def]
    scenario = dataclasses.replace(Scenario(), timeout_cycles=10, lockstep_timeout_s=0.1)
    with EchoResponder(cell, behaviour, after=20, krc_dirs=NO_DEPLOYED_FILES) as echo:
        summary = emulator(cell, scenario).run(2.0)
    for role, link in summary.links.items():
        assert link["broke_off"] and kind in link["reason"] and "KSS29002" in link["reason"]
        assert link["replies"] == 20
        assert link["late"] + link["invalid"] == 10
        assert link["packets"] == 30, "no packet may leave after the break-off"
        assert echo.received[role] == 30
    assert summary.cycles == 30, "the run ends when both KRCs have stopped"


def _start_echo(cell_file: Path, *args: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "rsi_emulator.echo", str(cell_file), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    assert proc.stderr is not None
    line = proc.stderr.readline()  # blocks until bound (or the process died)
    assert "ready" in line, line + proc.stderr.read()
    return proc


def test_realtime_packet_period_statistics(cell, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    # The responder in its own process, so the statistics are the emulator's, not the GIL's.
    proc = _start_echo(write_cell_file(cell, tmp_path), "--duration", "30")
    try:
        emu = emulator(cell, None, "realtime")
        summary = emu.run(2.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    echo = json.loads(out)
    arrivals = np.array(echo["arrivals"]["master"])
    sent = np.asarray(emu._rec["master_sent_at_s"])
    stats = {}
    for name, times in (("send", sent), ("arrival", arrivals)):
        periods_ms = np.diff(times) * 1000.0
        stats[name] = {
            "n": int(periods_ms.size),
            "mean_ms": round(float(periods_ms.mean()), 4),
            "std_ms": round(float(periods_ms.std()), 4),
            "p01_ms": round(float(np.percentile(periods_ms, 1)), 3),
            "p99_ms": round(float(np.percentile(periods_ms, 99)), 3),
            "max_ms": round(float(periods_ms.max()), 3),
        }
    lateness_ms = (sent - np.arange(sent.size) * 0.012) * 1000.0
    stats["send_lateness_vs_deadline_ms"] = {
        "p50": round(float(np.median(lateness_ms)), 4),
        "p99": round(float(np.percentile(lateness_ms, 99)), 4),
        "max": round(float(lateness_ms.max()), 4),
    }
    stats["reply_latency_us"] = summary.links["master"]["latency_us"]
    with capsys.disabled():
        print(f"\nrealtime packet timing over 2 s: {json.dumps(stats)}")
    # Timing is reported, not asserted; the protocol facts are.
    assert np.all(np.diff(echo["ipocs"]["master"]) == 12)
    assert summary.links["master"]["packets"] == 167 == echo["received"]["master"]


def test_cli_runs_and_reports(cell, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    cell_file = write_cell_file(cell, tmp_path)
    with EchoResponder(load_cell(cell_file)):
        code = cli_main(
            [
                str(cell_file),
                "--lockstep",
                "--duration",
                "0.24",
                "--seed",
                "3",
                "--summary",
                str(tmp_path / "s.json"),
            ]
        )
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["links"]["master"]["replies"] == 20
    assert json.loads((tmp_path / "s.json").read_text())["seed"] == 3
    assert cli_main([str(tmp_path / "missing.yaml")]) == 2
    assert cli_main([str(cell_file), "--scenario", str(tmp_path / "no-such-scenario.yaml")]) == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("faults: [{kind: loss, probability: 2}]\n")
    assert cli_main([str(cell_file), "--scenario", str(bad)]) == 2
    assert "probability" in capsys.readouterr().err


def test_scenario_errors_name_the_key() -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(
            {
                "duration_s": -1,
                "servo": {"lag_ms": "x"},
                "bogus": 1,
                "faults": [{"kind": "nope"}, {"kind": "delay", "start_s": 2, "end_s": 1}],
            }
        )
    text = str(exc.value)
    for needle in (
        "duration_s",
        "servo.lag_ms",
        "bogus",
        "faults[0].kind",
        "faults[1].delay_ms",
        "end_s must be after",
    ):
        assert needle in text


def test_bundled_scenarios_load() -> None:
    names = [
        p.stem
        for p in (Path(__file__).resolve().parent.parent / "tools/emulator/scenarios").glob(
            "*.yaml"
        )
    ]
    assert {"default", "swing", "faults", "krc_task", "model_error"} <= set(names)
    for name in names:
        assert load_scenario(name).name == name


def test_realtime_fault_schedule(cell, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    scenario = dataclasses.replace(
        Scenario(),
        faults=(
            Fault("delay", "slave", "to_krc", 0.3, 0.5, delay_s=0.030),
            Fault("duplicate", "master", "from_krc", 0.6, 0.8),
            Fault("delay", "master", "from_krc", 0.9, 1.0, delay_s=0.040),
        ),
    )
    proc = _start_echo(write_cell_file(cell, tmp_path), "--duration", "30")
    try:
        summary = emulator(cell, scenario, "realtime").run(1.3)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=10)
    master, slave = summary.links["master"], summary.links["slave"]
    # 30 ms on every reply for 0.2 s: each of those ~17 cycles is late, the replies stale.
    # Both bounds are loose: a stalled shared VM may add late cycles of its own, and a stall
    # inside the window sends fewer packets in it (13 seen on a loaded machine); without the
    # fault there are none.
    assert 10 <= slave["late"] <= 60 and slave["stale"] >= 10
    # Every packet sent twice for 0.2 s: the responder answers both, the KRC takes one.
    assert 10 <= master["duplicates"] <= 20
    # Packets held 40 ms: their replies answer old IPOCs.
    assert master["late"] >= 6
    assert not master["broke_off"] and not slave["broke_off"]


def test_first_packet_ipoc_only_is_answered(cell) -> None:  # type: ignore[no-untyped-def]
    scenario = dataclasses.replace(Scenario(), first_packet_ipoc_only=True)
    with EchoResponder(cell, krc_dirs=NO_DEPLOYED_FILES):
        summary = emulator(cell, scenario).run(0.12)
    assert summary.links["master"]["replies"] == summary.links["master"]["packets"] == 10


def test_master_krc_runs_its_own_program(cell, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    start = [round(math.degrees(a), 4) for a in cell.master.start_pose]
    moved = list(start)
    moved[0] += 5.0
    task = tmp_path / "task.yaml"
    task.write_text(
        "format: keyframes\nkeyframes:\n"
        f"  - {{t: 0.0, q_deg: {start}}}\n  - {{t: 0.6, q_deg: {moved}}}\n"
    )
    quick = dataclasses.replace(cell, task=dataclasses.replace(cell.task, rest_s=0.0))
    scenario = dataclasses.replace(Scenario(), master_source="krc", task_file=task)
    with EchoResponder(quick, krc_dirs=NO_DEPLOYED_FILES):
        emu = emulator(quick, scenario)
        summary = emu.run(1.2)
    programmed = np.degrees(np.asarray(emu._rec["master_programmed"]))
    actual = np.degrees(np.asarray(emu._rec["master_q"]))
    assert programmed[-1, 0] - start[0] == pytest.approx(5.0, abs=1e-6)
    assert actual[-1, 0] - start[0] == pytest.approx(5.0, abs=0.05), "the drives follow the program"
    assert np.allclose(np.asarray(emu._rec["master_correction_total"]), 0.0), "RSI only observes"
    assert summary.platform["yaw_peak_mrad"] > 0.01, "the arm's motion moves the platform"
    assert (np.asarray(emu._rec["slave_q"]) == np.asarray(emu._rec["slave_q"])[0]).all()
