"""The poll window before a KRC packet is due, on real loopback sockets and the real service.

The window's bounds are asserted on a clock that advances a fixed step per reading (no wall
clock in an assertion): however the sockets behave, the window ends within its length.
"""

from __future__ import annotations

import asyncio
import dataclasses
import select as select_module
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import test_service_runtime
import yaml
from e2e_helpers import write_cell
from test_service_runtime import TRACKING_FRAME, krc_packet, replies

from rsi_controller.config import ConfigError, load_cell
from rsi_controller.service import poll_window
from rsi_controller.service.poll_window import EARLY_LIMIT_S, TIMER_SLACK_S, PollWindow
from rsi_controller.service.runtime import Service

#: The socket shell's fixture: a service on free loopback ports and a KRC socket.
service = test_service_runtime.service

CYCLE_S = 0.012
LEAD_S, TAIL_S = 0.0003, 0.0005


class SteppingClock:
    """Each reading is ``step_s`` after the previous one: the window's polls are counted."""

    def __init__(self, step_s: float = 1e-5) -> None:
        self.t, self.step_s, self.readings = 100.0, step_s, 0

    def __call__(self) -> float:
        self.t += self.step_s
        self.readings += 1
        return self.t


def window_of(svc: Service, clock) -> PollWindow:  # type: ignore[no-untyped-def]
    assert svc.camera_sock is not None
    return PollWindow(
        lead_s=LEAD_S,
        tail_s=TAIL_S,
        fds={n: s.fileno() for n, s in svc.socks.items()},
        camera_fd=svc.camera_sock.fileno(),
        cycles={n: CYCLE_S for n in svc.socks},
        clock=clock,
    )


def test_a_packet_waiting_when_the_window_opens_is_answered_through_the_reply_path(service):
    svc, krc, cell = service
    clock = SteppingClock()
    window = window_of(svc, clock)
    window.note_arrival("slave", clock(), b"")  # the slave streams; its next packet is due
    opens_at = window.next_due(clock.t) - LEAD_S
    clock.t = opens_at
    krc.sendto(krc_packet(1000, cell.slave.start_pose), ("127.0.0.1", cell.slave.listen_port))
    time.sleep(0.01)  # queued before the window polls
    assert window.run(opens_at, svc._on_krc_readable, svc._on_camera_readable)
    assert replies(krc) == [1000]
    assert svc.core.channels["slave"].monitor.replies == 1
    assert (window.counters.answered, window.counters.expired) == (1, 0)


def test_a_silent_krc_cannot_hold_the_window_past_its_end(service):
    svc, _, _ = service
    clock = SteppingClock(step_s=1e-5)
    window = window_of(svc, clock)
    window.note_arrival("master", clock(), b"")
    window.note_arrival("slave", clock(), b"")
    opens_at = window.next_due(clock.t) - LEAD_S
    clock.t = opens_at
    before = clock.readings
    assert window.run(opens_at, svc._on_krc_readable, svc._on_camera_readable)
    assert window.counters.expired == 1 and window.counters.answered == 0
    # lead + tail at 10 us per reading: about 80 polls, then back to the event loop.
    assert clock.readings - before <= (LEAD_S + TAIL_S) / clock.step_s + 5


def test_junk_on_a_krc_port_does_not_extend_the_window(service):
    svc, krc, cell = service
    clock = SteppingClock(step_s=1e-5)
    window = window_of(svc, clock)
    window.note_arrival("slave", clock(), b"")
    opens_at = window.next_due(clock.t) - LEAD_S
    clock.t = opens_at
    for _ in range(40):
        krc.sendto(b"<Rob><IPOC>1</IPOC>", ("127.0.0.1", cell.slave.listen_port))
    time.sleep(0.01)
    before = clock.readings
    assert window.run(opens_at, svc._on_krc_readable, svc._on_camera_readable)
    assert window.counters.expired == 1
    assert svc.core.channels["slave"].monitor.replies == 0  # nothing answered that was junk
    assert clock.readings - before <= (LEAD_S + TAIL_S) / clock.step_s + 10


def test_the_camera_is_served_in_the_window(service):
    svc, _, cell = service
    cam = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam.bind(("127.0.0.1", 0))
    clock = SteppingClock()
    window = window_of(svc, clock)
    window.note_arrival("slave", clock(), b"")
    opens_at = window.next_due(clock.t) - LEAD_S
    clock.t = opens_at
    try:
        cam.sendto(TRACKING_FRAME, ("127.0.0.1", cell.camera.listen_port))
        time.sleep(0.01)
        window.run(opens_at, svc._on_krc_readable, svc._on_camera_readable)
    finally:
        cam.close()
    assert svc.core.estimator.frames == 1


class SleepingSelect:
    """``select`` for the window on a :class:`SteppingClock`: what is readable now is reported
    at once; a wait with nothing to read passes its whole timeout on the clock (the kernel
    sleep, without the wall clock)."""

    POLLIN = select_module.POLLIN
    poll = staticmethod(select_module.poll)

    def __init__(self, clock: SteppingClock) -> None:
        self.clock = clock

    def select(self, r, w, x, timeout):  # type: ignore[no-untyped-def]
        ready = select_module.select(r, w, x, 0)
        if not any(ready):
            self.clock.t += timeout
        return ready


def test_a_frame_before_the_window_opens_does_not_start_the_polling_early(service, monkeypatch):
    # The timer fires TIMER_SLACK_S before the opening and the window waits in the kernel until
    # then; a tracking frame that ends that wait is served, and the wait goes on: polling from
    # the frame on would spin up to EARLY_LIMIT_S + lead + tail instead of lead + tail.
    svc, _, cell = service
    clock = SteppingClock(step_s=1e-5)
    monkeypatch.setattr(poll_window, "select", SleepingSelect(clock))
    window = window_of(svc, clock)
    window.note_arrival("slave", clock(), b"")
    opens_at = window.next_due(clock.t) - LEAD_S
    clock.t = opens_at - TIMER_SLACK_S
    cam = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam.bind(("127.0.0.1", 0))
    try:
        cam.sendto(TRACKING_FRAME, ("127.0.0.1", cell.camera.listen_port))
        time.sleep(0.01)
        before = clock.readings
        assert window.run(opens_at, svc._on_krc_readable, svc._on_camera_readable)
    finally:
        cam.close()
    assert svc.core.estimator.frames == 1  # served while waiting
    assert window.counters.expired == 1  # no KRC packet came
    assert clock.readings - before <= (LEAD_S + TAIL_S) / clock.step_s + 10


def test_a_packet_before_the_window_opens_is_answered_and_ends_the_window(service, monkeypatch):
    svc, krc, cell = service
    clock = SteppingClock()
    monkeypatch.setattr(poll_window, "select", SleepingSelect(clock))
    window = window_of(svc, clock)
    window.note_arrival("slave", clock(), b"")
    opens_at = window.next_due(clock.t) - LEAD_S
    clock.t = opens_at - TIMER_SLACK_S
    krc.sendto(krc_packet(1000, cell.slave.start_pose), ("127.0.0.1", cell.slave.listen_port))
    time.sleep(0.01)
    assert window.run(opens_at, svc._on_krc_readable, svc._on_camera_readable)
    assert replies(krc) == [1000]
    assert (window.counters.answered, window.counters.expired) == (1, 0)
    assert clock.t < opens_at  # nothing left to wait for: back to the event loop at once


def test_a_window_reached_after_its_end_warms_and_polls_nothing(service):
    # The loop was held up past the window (a stall elsewhere): its packets are the event
    # loop's; a warm-up then would be CPU spent for nothing while the loop is behind.
    svc, _, _ = service
    clock = SteppingClock()
    warmed: list[str] = []
    window = dataclasses.replace(window_of(svc, clock), warm=lambda n, d: warmed.append(n))
    window.note_arrival("master", clock(), b"")
    window.note_arrival("slave", clock(), b"")
    opens_at = window.next_due(clock.t) - LEAD_S
    clock.t = opens_at + LEAD_S + TAIL_S + 0.001
    before = clock.readings
    assert window.run(opens_at, svc._on_krc_readable, svc._on_camera_readable)
    assert warmed == []
    assert window.counters.expired == 1
    assert clock.readings - before <= 5


def test_no_window_for_a_link_that_stopped_streaming_nor_before_one_streams(service):
    svc, _, _ = service
    clock = SteppingClock()
    window = window_of(svc, clock)
    assert window.next_due(clock()) is None  # no packet yet
    window.note_arrival("master", clock(), b"")
    assert window.next_due(clock.t) == pytest.approx(clock.t + CYCLE_S, abs=1e-4)
    clock.t += 5 * CYCLE_S  # silent for five cycles: not streaming, no CPU spent on it
    assert window.next_due(clock.t) is None


def test_a_timer_that_fires_far_too_early_does_nothing(service):
    svc, _, _ = service
    clock = SteppingClock()
    window = window_of(svc, clock)
    window.note_arrival("master", clock(), b"")
    calls: list[str] = []
    assert not window.run(clock.t + 2 * EARLY_LIMIT_S, calls.append, lambda: calls.append("cam"))
    assert calls == [] and window.counters.windows == 0


def test_the_window_is_configured_in_the_cell_and_bounded(tmp_path: Path) -> None:
    cell = write_cell(tmp_path)
    assert cell.service.realtime.poll_lead_ms == 0.3  # on by default (docs/design.md)
    assert cell.service.realtime.poll_tail_ms == 0.5
    data = yaml.safe_load(cell.source.read_text())
    data["service"]["realtime"]["poll_lead_ms"] = 5.0  # more than the bound: refused
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="poll_lead_ms"):
        load_cell(bad)


#: A KRC in its own process (as a real one is): a packet every cycle, each reply's IPOC printed.
KRC_PLAYER = """
import socket, sys, time
port, n, cycle, packet = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
s.settimeout(0.5)
t = time.perf_counter()
for k in range(n):
    t += cycle
    time.sleep(max(0.0, t - time.perf_counter()))
    s.sendto(packet.replace("IPOC_", str(1000 + 12 * k)).encode(), ("127.0.0.1", port))
    try:
        reply = s.recvfrom(65536)[0]
    except TimeoutError:
        continue
    print(int(reply.split(b"<IPOC>")[1].split(b"</IPOC>")[0]), flush=True)
"""


@pytest.mark.parametrize("lead_ms", [0.0, 0.3])
def test_a_streaming_krc_is_answered_every_cycle_with_the_window_on_or_off(
    tmp_path: Path, lead_ms: float
) -> None:
    base = write_cell(tmp_path)
    rt = dataclasses.replace(base.service.realtime, poll_lead_ms=lead_ms)
    cell = dataclasses.replace(base, service=dataclasses.replace(base.service, realtime=rt))
    svc = Service(cell)
    svc.poll_window_allowed = True  # as run_service grants it under SCHED_FIFO
    svc.open()
    n = 40
    packet = krc_packet(0, cell.slave.start_pose).decode().replace(">0<", ">IPOC_<")
    cmd = [sys.executable, "-c", KRC_PLAYER, str(cell.slave.listen_port), str(n), str(CYCLE_S)]
    out: list[str] = []

    def play_krc(loop: asyncio.AbstractEventLoop) -> None:
        out.append(subprocess.run([*cmd, packet], capture_output=True, text=True).stdout)
        loop.call_soon_threadsafe(svc.request_stop, "test over")
        loop.call_soon_threadsafe(svc.request_stop, "test over")  # the second: leave at once

    def ready() -> None:
        threading.Thread(target=play_krc, args=(asyncio.get_running_loop(),)).start()

    try:
        final = asyncio.run(svc.run(max_duration_s=20.0, on_ready=ready))
    finally:
        svc.close()
    # Every packet answered once, in order, through the reply path.
    assert [int(x) for x in out[0].split()] == [1000 + 12 * k for k in range(n)]
    assert svc.core.channels["slave"].monitor.replies == n
    if lead_ms:
        w = final["poll_window"]
        assert w["windows"] >= n // 2 and w["answered"] >= n // 4
    else:
        assert "poll_window" not in final


def test_the_warm_up_changes_no_state_and_sends_nothing(tmp_path: Path) -> None:
    """Two services fed the same packets, one warmed before each: the same replies byte for
    byte, the same summary, the codec's attributes untouched, and nothing on the wire."""
    for name in ("plain", "warmed"):
        (tmp_path / name).mkdir()
    services = [Service(write_cell(tmp_path / name)) for name in ("plain", "warmed")]
    krc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    krc.bind(("127.0.0.1", 0))
    got: dict[int, list[bytes]] = {0: [], 1: []}
    try:
        for svc in services:
            svc.open()
        warmed = services[1]
        codec = warmed.core.channels["slave"].codec
        before = dict(vars(codec))
        q = warmed.cell.slave.start_pose
        last = b"<Rob><IPOC>1</IPOC>"  # junk first: a warm-up of it does nothing either
        for k in range(30):
            data = krc_packet(1000 + 12 * k, q)
            warmed._warm_reply_path("slave", last)
            krc.settimeout(0.01)
            with pytest.raises(TimeoutError):
                krc.recvfrom(65536)  # the warm-up sent nothing
            for i, svc in enumerate(services):
                krc.sendto(data, ("127.0.0.1", svc.cell.slave.listen_port))
                time.sleep(0.002)
                assert svc._on_krc_readable("slave") == ["slave"]
                krc.settimeout(1.0)
                got[i].append(krc.recvfrom(65536)[0])
            last = data
        assert got[0] == got[1]
        assert vars(codec) == before
        assert all(vars(codec)[k] is v for k, v in before.items())
        summaries = [svc.core.summary() for svc in services]
        for s in summaries:
            for link in s["links"].values():
                for wall_clock in ("latency_us", "late"):  # this machine's timing, not state
                    link.pop(wall_clock)
        assert summaries[0] == summaries[1], [
            (k, summaries[0][k], summaries[1][k])
            for k in summaries[0]
            if summaries[0][k] != summaries[1][k]
        ]
    finally:
        krc.close()
        for svc in services:
            svc.close()


def test_a_late_packet_does_not_move_the_next_window_after_its_packet(service):
    svc, _, _ = service
    clock = SteppingClock()
    window = window_of(svc, clock)
    t0 = 50.0
    for k in range(5):
        window.note_arrival("slave", t0 + k * CYCLE_S, b"")
    # One packet 0.2 ms late (the KRC or the network): the next one is still due on the clock.
    window.note_arrival("slave", t0 + 5 * CYCLE_S + 0.0002, b"")
    assert window.next_due(t0 + 5 * CYCLE_S + 0.001) == pytest.approx(t0 + 6 * CYCLE_S, abs=2e-5)
    # An early one marks the clock at once.
    window.note_arrival("slave", t0 + 6 * CYCLE_S - 0.0001, b"")
    assert window.next_due(t0 + 6 * CYCLE_S) == pytest.approx(t0 + 7 * CYCLE_S - 0.0001, abs=1e-9)
    # A jump far beyond the window (RSI restarted on a new phase): followed at once.
    window.note_arrival("slave", t0 + 7 * CYCLE_S + 0.005, b"")
    assert window.next_due(t0 + 7 * CYCLE_S + 0.006) == pytest.approx(
        t0 + 8 * CYCLE_S + 0.005, abs=1e-9
    )
