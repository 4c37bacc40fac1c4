"""The soak's cell: --set changes existing settings only, --sched-fifo asks the service for it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import soak


def test_settings_reach_the_copied_cell_and_the_cell_checks_them(tmp_path: Path):
    settings = [
        soak.parse_setting("controller.homing_time_constant_s=10"),
        soak.parse_setting("controller.feedback_frame_integration=true"),
    ]
    cell, _ = soak.make_cell(tmp_path, 30.0, None, "ff+fb", settings, sched_fifo=80)
    data = yaml.safe_load(cell.read_text())
    assert data["controller"]["homing_time_constant_s"] == 10
    assert data["controller"]["feedback_frame_integration"] is True
    assert data["service"]["realtime"]["sched_fifo_priority"] == 80
    default = yaml.safe_load(soak.default_cell_path().read_text())
    assert data["safety"]["link_silent_cycles"] == default["safety"]["link_silent_cycles"]


def test_a_misspelt_or_invalid_setting_is_refused_before_anything_runs(tmp_path: Path):
    with pytest.raises(soak.BenchError, match="no section 'controler'"):
        soak.make_cell(tmp_path, 30.0, None, "ff+fb", [soak.parse_setting("controler.kd=1")])
    with pytest.raises(Exception, match="homing_time_constant_s"):
        soak.make_cell(
            tmp_path,
            30.0,
            None,
            "ff+fb",
            [soak.parse_setting("controller.homing_time_constant_s=-1")],
        )
    with pytest.raises(argparse.ArgumentTypeError):
        soak.parse_setting("homing_time_constant_s")
