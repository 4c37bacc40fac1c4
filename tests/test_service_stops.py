"""Every stop keeps the platform still: each stop path against the lockstep emulator, judged on
the emulator's ground truth (``stop_paths``: peak horizontal sway over [stop - 2 s, stop + 8 s]
against the RMS sway of the running part before the stop). The camera has its default noise, so
the running residual is that of a real cell (noise-driven sway of the feedback, ~0.07 mm)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import write_cell, write_scenario
from stop_paths import PATHS, run_path

from rsi_controller.analysis.metrics import load_truth
from rsi_controller.recording import LINKS, read_recording
from rsi_controller.service.session import RunSpec, run_session


def _states(result) -> list[str]:
    events = [json.loads(x) for x in result.log.read_text().splitlines() if x.strip()]
    return [str(e["after"]) for e in events if e["event"] == "safety_state"]


def _triggers(result) -> list[str]:
    events = [json.loads(x) for x in result.log.read_text().splitlines() if x.strip()]
    return [str(e["trigger"]) for e in events if e["event"] == "safety_state"]


def _krc_states(result) -> dict[str, str]:
    return {role: result.emulator["links"][role]["state"] for role in ("master", "slave")}


# Each path is ~20 s of a lockstep run: the slave-limits variant of a stop (the same stop with a
# stretched ramp) and the camera loss (no stop of motion) run with -m slow.
@pytest.mark.parametrize(
    "name", ["sigterm", "fault", pytest.param("slave_limits", marks=pytest.mark.slow)]
)
def test_a_stop_of_both_arms_keeps_the_platform_still(tmp_path: Path, name: str):
    result, fig = run_path(tmp_path, PATHS[name])
    assert fig["window_covered_s"] >= 8.0
    assert _krc_states(result) == {"master": "stopped", "slave": "stopped"}, "Stop=1 reached both"
    assert _states(result)[1] == ("fault" if name == "fault" else "stopping")
    assert fig["ratio"] <= 2.0, fig
    _, rows = read_recording(result.recording)
    slave = rows[rows["link"] == LINKS.index("slave")]
    stopping = slave[np.isin(slave["state"], ["stopping", "fault"])]
    assert np.abs(stopping["qd_cmd"]).max() > 1e-3, "the slave compensated during the stop"


def test_master_link_loss_the_slave_compensates_its_braking(tmp_path: Path):
    # Noise-free, so the figure is the stop's own transient, not the feedback's noise; judged on
    # the peak alone, it needs no running residual: one stroke and 6 s after the stop (the peak
    # comes 0.15-0.18 s after it, before the fix and after; two strokes and 8 s gave the same;
    # the slave's Stop=1 goes out ~4.6 s after the stop).
    result, fig = run_path(
        tmp_path, PATHS["master_link_lost"], noise_mm=0.0, strokes=1, after_s=6.0
    )
    # (A noise-free camera reads as frozen: degraded, the feedback out, before the stop.)
    assert _triggers(result)[-2:] == ["master_link_lost", "ramp_done"], _triggers(result)
    assert result.emulator["links"]["master"]["broke_off"], "the master's KRC broke off and braked"
    assert result.emulator["links"]["slave"]["state"] == "stopped"
    # Before the slave compensated the master's braking it kept compensating a master moving on
    # at its last velocity until the loss was noticed: 2 mm of sway. Then, with the loss
    # noticed after three slave packets without a master packet, the braking model started
    # late, nothing paid back and its velocity mirrored a lead too short: 0.085-0.16 mm peak.
    # Noticed on the cycle clock (the shell waits briefly for a master packet due now), the
    # braking from the last measured cycle, what was missed paid back: ~0.02 mm (this one-stroke
    # path: 0.0785 mm before, 0.0196 mm after).
    assert fig["peak_window_mm"] <= 0.05, fig


@pytest.mark.slow
def test_master_link_loss_with_camera_noise_is_within_twice_the_running_residual(tmp_path: Path):
    _, fig = run_path(tmp_path, PATHS["master_link_lost"])
    assert fig["ratio"] <= 2.2, fig


def test_a_late_master_packet_does_not_stop_the_session(tmp_path: Path):
    """One master packet a cycle late mid-stroke: the slave takes that cycle for a missing one
    and pays back what it then compensated wrongly; the session goes on, the platform still."""
    cell = write_cell(tmp_path, rest_s=1.0, safety={"link_silent_cycles": 25})
    at = 1.0 + 1.25 + 0.024  # mid-stroke, near top speed
    scenario = write_scenario(
        tmp_path,
        "camera: {noise_mm: 0, noise_mrad: 0}\nfaults:\n"
        f"  - {{kind: delay, link: master, direction: from_krc, delay_ms: 15, "
        f"probability: 1.0, start_s: {at}, end_s: {at + 0.012}}}\n",
    )
    result = run_session(
        RunSpec(name="late", cell=cell, out_dir=tmp_path / "out", duration_s=3.5, scenario=scenario)
    )
    # Every packet to the end of the run was answered running (a noise-free camera reads as
    # frozen: degraded); only the emulator's end then silences both links.
    _, rows = read_recording(result.recording)
    assert set(rows["state"]) <= {"waiting", "running", "degraded"}, set(rows["state"])
    master = result.emulator["links"]["master"]
    assert master["late"] >= 1 and not master["broke_off"], master
    truth = load_truth(result.truth)
    # One late packet gave the platform 0.044 mm before (a cycle of motion compensated that
    # the master never made, the hold of its KRC never paid back); now 0.013 mm.
    assert float(truth.xy_mm[truth.t > at - 0.5].max()) <= 0.025


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 4])
def test_camera_loss_ramps_the_feedback_out_without_a_kick(tmp_path: Path, seed: int):
    result, fig = run_path(tmp_path, PATHS["camera_lost"], seed=seed)
    assert _states(result)[:2] == ["running", "degraded"]
    # The task goes on under feedforward alone and nothing damps the platform any more, so it
    # keeps the sway it had, but gets no kick: the feedback gives its momentum back over longer
    # than the sway periods and stops integrating the tracker's last sample once the next one
    # is overdue. Before, a 1 s ramp and a 300 ms hold of that sample gave 2.30-2.67 (six
    # runs); now 1.59-1.98 (eight), against 1.78-2.05 for the same run with nothing happening
    # (``undisturbed``: the noise-driven sway's own peaks over the window).
    assert fig["ratio"] <= 2.15, fig
    _, rows = read_recording(result.recording)
    slave = rows[rows["link"] == LINKS.index("slave")]
    degraded = slave[slave["state"] == "degraded"]
    fb = np.abs(degraded["qd_feedback"]).max(axis=1)
    assert fb[: int(2.0 / 0.012)].min() > 0.0, "the feedback ramps out over more than 2 s"
