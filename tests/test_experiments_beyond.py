"""Pieces of the experiments beyond the paper that need no emulator run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from rsi_controller.config import default_cell_path, load_cell
from rsi_controller.experiments.catalogue import _RUNNERS
from rsi_controller.experiments.idle import (
    CarsInARow,
    car_figures,
    idle_figures,
    limit_distance,
    repeated_task,
    today,
)
from rsi_controller.task_file import load_task

CELL = load_cell(default_cell_path())


def test_cars_in_a_row_is_a_valid_task_with_wider_lanes_and_pauses(tmp_path: Path) -> None:
    one = load_task(CELL.task.file, 0.0, CELL.limits.master)
    path = repeated_task(CELL.task.file, tmp_path / "cars.yaml", 3, 8.0, 20.0)
    three = load_task(path, 0.0, CELL.limits.master)  # validated against the boxes
    assert math.isclose(three.duration_s, 3 * one.duration_s + 2 * 20.0)
    frames = yaml.safe_load(path.read_text())["keyframes"]
    a1 = [f["q_deg"][0] for f in frames]
    assert max(a1) == 8.0 and min(a1) == -8.0
    # Every car starts and ends at the master's start pose.
    start = list(CELL.master.start_pose)
    for t0 in (0.0, one.duration_s + 20.0, 2 * (one.duration_s + 20.0)):
        np.testing.assert_allclose(three.sample(t0)[0], start, atol=1e-9)
    # And each car is the same motion as the first, every 12 ms of it.
    t = np.arange(0.0, one.duration_s, 0.012)
    first = np.array([three.sample(x)[0] for x in t])
    assert np.degrees(np.ptp(first[:, 0])) == pytest.approx(16.0)  # the lanes are in it
    for car in (1, 2):
        offset = car * (one.duration_s + 20.0)
        again = np.array([three.sample(offset + x)[0] for x in t])
        np.testing.assert_allclose(again, first, atol=1e-9)


def test_limit_distance_is_to_the_nearer_soft_limit() -> None:
    lim = CELL.limits.slave
    q = np.array([lim.lower]) + 0.1
    d = limit_distance(q, CELL)
    np.testing.assert_allclose(d, 0.1)


def test_beyond_experiments_are_registered_and_today_turns_the_additions_off() -> None:
    assert {"idle", "latency"}.issubset(_RUNNERS)
    ctl = today(CELL).controller
    assert ctl.homing_time_constant_s == 0.0 and not ctl.feedback_frame_integration
    assert ctl.feedback_rest_gain == 1.0 and not ctl.homing_while_moving
    assert not ctl.observer and not ctl.identification.enabled  # on in the cell, off in today
    assert CELL.controller.identification.enabled
    # The cell's defaults are today's controller: the additions are opt-in.
    assert CELL.controller.homing_time_constant_s == 0.0
    assert not CELL.controller.feedback_frame_integration and not CELL.controller.observer


def test_idle_goal_is_judged_after_the_start_transient_and_at_every_instant() -> None:
    t = np.arange(0.0, 600.0, 0.012)
    q = np.zeros((t.size, 6))
    q[(t > 5.0) & (t < 30.0), 1] = np.radians(3.0)  # the settling, damped and homed back
    q[:, 5] = np.radians(1.0) * np.sin(t / 7.0)
    fine = idle_figures(t, q)
    assert fine["goal_met"]
    assert fine["max_deg"][1] == pytest.approx(3.0)
    assert fine["max_after_settling_deg"][1] == 0.0
    q[t > 400.0, 5] += np.radians(1.8)  # one late excursion past 2 deg, back by the end
    q[t > 401.0, 5] -= np.radians(1.8)
    late = idle_figures(t, q)
    assert not late["goal_met"]
    assert late["final_deg"][5] < 2.0


def test_car_figures_split_each_car_by_its_start_and_its_feedback() -> None:
    cars = CarsInARow(Path("cars.yaml"), repeats=3, rest_s=2.0, car_s=10.0, pause_s=4.0)
    t = np.arange(0.0, cars.start_s(2) + cars.car_s + 1.0, 0.012)
    q = np.tile(np.radians(CELL.slave.start_pose), (t.size, 1))
    feedback = np.zeros_like(q)
    # Per car: how far A1 reaches out, the feedback's part of that, where the car starts from.
    shapes = [(30.0, 1.0, 0.0), (30.0, -0.5, -0.2), (29.0, 0.0, 0.3)]
    for car, (reach_deg, fb_deg, offset_deg) in enumerate(shapes):
        start = cars.start_s(car)
        during = (t >= start) & (t < start + cars.car_s)
        shape = np.sin(np.pi * (t[during] - start) / cars.car_s) ** 2  # from rest, and back
        q[during, 0] = np.radians(offset_deg - reach_deg * shape)
        feedback[during, 0] = np.radians(fb_deg * shape)
        feedback[t >= start + cars.car_s, 0] = feedback[during, 0][-1]
    out = car_figures(t, q, feedback, cars, CELL)
    lower = np.degrees(CELL.limits.slave.lower[0])
    a1 = [car[0] for car in out["min_limit_distance_deg_per_car"]]
    np.testing.assert_allclose(a1, [-30.0 - lower, -30.2 - lower, -28.7 - lower], atol=0.01)
    # Car 2 reaches as far as car 1, from 0.2 deg nearer the limit; car 3 not as far.
    assert out["closer_than_first_car_by_deg"] == [{"A1": pytest.approx(0.2, abs=0.01)}, {}]
    assert out["joints_closer_than_first_car"] == [[1], []]
    assert not out["goal_met"]
    start = [car[0] for car in out["start_deviation_deg_per_car"]]
    assert start == pytest.approx([0.0, -0.2, 0.3], abs=0.01)
    fb = [car[0] for car in out["feedback_part_at_closest_deg_per_car"]]
    assert fb == pytest.approx([1.0, -0.5, 0.0], abs=0.01)
