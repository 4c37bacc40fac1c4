"""Every stop keeps the platform still: each stop path against the lockstep emulator, judged on
the emulator's ground truth (``stop_paths``: peak horizontal sway over [stop - 2 s, stop + 8 s]
against the RMS sway of the running part before the stop). The camera has its default noise, so
the running residual is that of a real cell (noise-driven sway of the feedback, ~0.07 mm)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from stop_paths import PATHS, run_path

from rsi_controller.recording import LINKS, read_recording


def _states(result) -> list[str]:
    events = [json.loads(x) for x in result.log.read_text().splitlines() if x.strip()]
    return [str(e["after"]) for e in events if e["event"] == "safety_state"]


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
    result, fig = run_path(tmp_path, PATHS["master_link_lost"])
    assert _states(result)[:2] == ["running", "stopping"]
    assert result.emulator["links"]["master"]["broke_off"], "the master's KRC broke off and braked"
    assert result.emulator["links"]["slave"]["state"] == "stopped"
    # Before the slave compensated the master's braking it kept compensating a master moving on
    # at its last velocity until the loss was noticed: 2 mm of sway, 30x the running residual.
    # Now the braking transient is below the camera-noise floor of the feedback, whose peaks
    # reach about twice its RMS on their own.
    assert fig["ratio"] <= 2.5, fig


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
