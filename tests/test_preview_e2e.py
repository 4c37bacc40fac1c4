"""The preview on in a short lockstep run over real UDP against the emulator (tight limits)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from rsi_controller.experiments import SHORT, Lab, experiment
from tests.e2e_helpers import write_cell


@pytest.fixture(scope="module")
def metrics(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    cell = write_cell(tmp_path_factory.mktemp("cell"), rest_s=30.0, task="default")
    # Five runs: 4 s of the task each (16 re-plans) instead of SHORT's 6 s.
    plan = dataclasses.replace(SHORT, robust_duration_s=4.0)
    lab = Lab(cell, seed=3, plan=plan, progress=lambda _msg: None)
    out = tmp_path_factory.mktemp("preview")
    return experiment("preview", out, lab=lab, progress=lab.progress), out


def test_the_preview_runs_track_their_plans_within_the_limits(metrics: tuple[dict, Path]) -> None:
    m, out = metrics
    pv = m["preview"]["preview"]
    assert pv["failed_windows"] == 0 and pv["windows"] > 0
    assert pv["used_cycles"] > 0  # the plan steered the slave for part of the run at least
    # Re-planned: plans came back from the planning process in time and were tracked.
    for key in ("replan", "replan_calm"):
        rp = m["replan"][key]
        assert rp["requested"] > 5 and rp["installed"] > 0 and not rp["worker_lost"], rp
        assert rp["installed"] + rp["late"] + rp["failed"] <= rp["requested"]
        assert m["preview"][key]["used_cycles"] > 0 and m["preview"][key]["replans_installed"] > 0
    for key in ("qp", "preview", "replan", "qp_calm", "replan_calm"):
        run = m["runs"][key]
        assert run["controller"]["final_state"] in ("stopped", "running", "done", "idle"), run
        assert m["violations"][key] == {
            "limit_violations": 0,
            "tight_velocity_cycles": 0,
            "guard_check_failures": 0,
        }
        assert key in m["slave_reply_latency_us"]  # reported for every run
    assert m["runs"]["qp"]["controller"]["combine"] == "qp"
    for name in m["figures"]:
        assert (out / name).stat().st_size > 10_000
    assert set(m["share_of_joint_qp"]) == {"preview", "replan", "replan_calm"}
    for floor in (m["floor"], m["floor_calm"]):
        assert 0 < floor["share_rms_xy"] <= 1.0
