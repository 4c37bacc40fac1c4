"""benchmarks/late_causes.py puts a late cycle down to the right party from the samples."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import late_causes as lc

PERIOD = 0.004


def thread(tid: int, state: str, call: str, ticks: int = 0) -> list[str]:
    # tid, state, cpu, cpu ticks, policy, nice, system call, major faults (the sampler's order)
    return [str(tid), state, "0", str(ticks), "1", "10", call, "0"]


def samples(rows: list[tuple[list[list[str]], tuple[str, int], int]], gap_at: int = -1):  # type: ignore[no-untyped-def]
    out, t = [], 100.0
    for k, (threads, emu, steal) in enumerate(rows):
        t += 0.05 if k == gap_at else PERIOD
        out.append((t, threads, emu, {"cpu0": steal, "cpu1": 0}))
    return out, np.array([s[0] for s in out])


IDLE = [thread(10, "S", "281"), thread(11, "S", "202")]
GIL = [thread(11, "R", "running"), thread(10, "S", "202")]  # listed out of order on purpose


def test_the_reply_path_waiting_in_futex_beside_a_runnable_thread_is_a_gil_wait() -> None:
    assert lc._waits_for_gil(GIL)
    assert not lc._waits_for_gil(IDLE)
    assert not lc._waits_for_gil([thread(10, "S", "202"), thread(11, "S", "202")])
    s, t = samples([(IDLE, ("S", 0), 0)] * 3 + [(GIL, ("S", 0), 0)] * 4 + [(IDLE, ("S", 0), 0)])
    assert lc._window_cause(s, t, t[0], t[-1], PERIOD) == "gil_wait"
    assert lc._gil_waits(s) == [4]


def test_a_stalled_sampler_or_steal_time_is_the_host() -> None:
    s, t = samples([(GIL, ("S", 0), 0)] * 6, gap_at=3)
    assert lc._window_cause(s, t, t[0], t[-1], PERIOD) == "host"
    s, t = samples([(IDLE, ("S", 0), k) for k in range(6)])
    assert lc._window_cause(s, t, t[0], t[-1], PERIOD) == "host"
    s, t = samples([(IDLE, ("S", 0), 0)] * 6)
    assert lc._window_cause(s, t, t[0], t[-1], PERIOD) == "unseen"


def test_an_emulator_runnable_without_cpu_time_is_told_from_one_at_work() -> None:
    s, t = samples([(IDLE, ("R", 500), 0)] * 10)
    assert lc._emulator_cause(s, t, t[0], t[-1]) == "runnable_no_cpu"
    s, t = samples([(IDLE, ("R", 500 + k), 0) for k in range(10)])
    assert lc._emulator_cause(s, t, t[0], t[-1]) == "running"
    s, t = samples([(IDLE, ("R", 500), k) for k in range(10)])
    assert lc._emulator_cause(s, t, t[0], t[-1]) == "host"
