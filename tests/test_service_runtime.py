"""The socket shell on real loopback sockets, driven by hand (no event loop needed)."""

from __future__ import annotations

import asyncio
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import write_cell

from rsi_controller.service.runtime import Service


def krc_packet(ipoc: int, axes_rad) -> bytes:
    axes = " ".join(f'A{i + 1}="{np.degrees(a):.4f}"' for i, a in enumerate(axes_rad))
    cart = 'X="0" Y="0" Z="0" A="0" B="0" C="0"'
    return (
        f'<Rob Type="KUKA"><RIst {cart}/><RSol {cart}/><AIPos {axes}/><ASPos {axes}/>'
        f'<Delay D="0"/><IPOC>{ipoc}</IPOC></Rob>'
    ).encode()


#: One valid tracking frame: body 1 at (1, 2, 3) mm, unrotated.
TRACKING_FRAME = (
    b"fr 7\r\nts 1.000000\r\n6d 1 [1 1.000][1.000 2.000 3.000]"
    b"[1.000000 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000 0.000000 1.000000]\r\n"
)


@pytest.fixture
def service(tmp_path: Path):
    cell = write_cell(tmp_path)
    svc = Service(cell)
    svc.open()
    krc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    krc.bind(("127.0.0.1", 0))
    krc.settimeout(1.0)
    yield svc, krc, cell
    krc.close()
    svc.close()


def replies(krc: socket.socket) -> list[int]:
    out = []
    krc.settimeout(0.2)
    try:
        while True:
            data, _ = krc.recvfrom(65536)
            out.append(int(re.search(rb"<IPOC>(\d+)</IPOC>", data).group(1)))
    except TimeoutError:
        return out


def test_after_a_stall_only_the_newest_packet_is_answered(service):
    svc, krc, cell = service
    port = cell.slave.listen_port
    q = cell.slave.start_pose
    # Queued while the service was not reading, and reordered on the way: 1036 is the newest.
    for ipoc in (1000, 1012, 1036, 1024):
        krc.sendto(krc_packet(ipoc, q), ("127.0.0.1", port))
    svc._on_krc_readable("slave")
    assert replies(krc) == [1036]
    monitor = svc.core.channels["slave"].monitor
    assert monitor.replies == 1 and monitor.skipped_stale == 3
    # The next packet in order is answered; a late copy of an old one is not.
    krc.sendto(krc_packet(1048, q), ("127.0.0.1", port))
    svc._on_krc_readable("slave")
    krc.sendto(krc_packet(1024, q), ("127.0.0.1", port))
    svc._on_krc_readable("slave")
    assert replies(krc) == [1048]
    assert monitor.reordered == 1


def test_junk_queued_with_a_valid_packet_does_not_stop_its_reply(service):
    svc, krc, cell = service
    port = cell.slave.listen_port
    krc.sendto(krc_packet(2000, cell.slave.start_pose), ("127.0.0.1", port))
    # Malformed (no closing tag), but it claims the highest IPOC, so it is tried first.
    krc.sendto(b"<Rob><IPOC>999999999</IPOC>", ("127.0.0.1", port))
    svc._on_krc_readable("slave")
    assert replies(krc) == [2000]
    assert svc.core.channels["slave"].monitor.invalid == 1


def test_a_packet_that_waited_in_the_socket_counts_its_wait(service):
    svc, krc, cell = service
    krc.sendto(krc_packet(1000, cell.slave.start_pose), ("127.0.0.1", cell.slave.listen_port))
    # The service is busy (or stalled) for a while before it reads the packet: the KRC waited
    # that long for its reply, and so must the service's own latency, late count and record.
    wait_s = 0.05
    time.sleep(wait_s)
    svc._on_krc_readable("slave")
    assert replies(krc) == [1000]
    monitor = svc.core.channels["slave"].monitor
    assert monitor.window.percentiles()["max"] >= wait_s * 1e6
    assert monitor.late == 1  # 50 ms is more than half of the 12 ms cycle


def test_latency_figures_cover_one_summary_period_and_the_exporter_sees_them_all(service):
    svc, _, _ = service
    from rsi_controller.service.exporter import MetricsExporter

    exporter = MetricsExporter(svc.core)
    monitor = svc.core.channels["slave"].monitor
    monitor.on_reply(0.004)
    assert monitor.summary()["latency_us"]["max"] == pytest.approx(4000.0)
    monitor.end_period()
    monitor.on_reply(0.0002)
    assert monitor.summary()["latency_us"]["max"] == pytest.approx(200.0)
    monitor.end_period()
    assert monitor.summary()["latency_us"]["max"] == 0.0  # a period without replies
    # The period boundary is the summary's: the exporter's histogram still counts every reply.
    exporter.update()
    inf = [
        s.value
        for f in exporter.collect()
        if f.name == "rsi_link_reply_latency_seconds"
        for s in f.samples
        if s.name.endswith("_bucket") and s.labels == {"link": "slave", "le": "+Inf"}
    ]
    assert inf == [2.0]


def test_a_stop_signal_during_start_up_stops_the_service_once_it_runs(service):
    svc, _, _ = service
    svc.early_signals.append("SIGTERM")  # caught by run_service before the loop existed
    final = asyncio.run(asyncio.wait_for(svc.run(), timeout=10.0))
    assert final["state"] == "stopped"
    assert "SIGTERM" in str(final["cause"])


def test_run_service_keeps_a_stop_signal_that_comes_during_start_up(tmp_path):
    cell = write_cell(tmp_path)
    script = (
        "import os, signal, sys\n"
        "from rsi_controller.config import load_cell\n"
        "from rsi_controller.service import runtime\n"
        "real = runtime.RealtimeSetup.apply\n"
        "def slow(self, log):\n"
        "    os.kill(os.getpid(), signal.SIGTERM)  # arrives while the set-up runs\n"
        "    return real(self, log)\n"
        "runtime.RealtimeSetup.apply = slow\n"
        f"final = runtime.run_service(load_cell({str(cell.source)!r}))\n"
        "print('STATE', final['state'], final['cause'])\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "STATE stopped" in proc.stdout and "SIGTERM" in proc.stdout


def test_a_stall_of_the_service_itself_is_not_silence_of_the_krc(service):
    """A lockstep KRC waits for the reply: a packet that waited in the socket while the service
    was stalled counts its wait in the latency, but is no silence of the KRC's."""
    svc, krc, cell = service
    port = cell.slave.listen_port
    krc.sendto(krc_packet(1000, cell.slave.start_pose), ("127.0.0.1", port))
    svc._on_krc_readable("slave")
    monitor = svc.core.channels["slave"].monitor
    assert replies(krc) == [1000] and monitor.up
    krc.sendto(krc_packet(1012, cell.slave.start_pose), ("127.0.0.1", port))
    time.sleep(monitor.silent_s + 0.05)  # the service is stalled with the packet waiting
    svc._on_krc_readable("slave")
    svc.core.tick(svc.now())
    assert replies(krc) == [1012]
    assert monitor.up, "the KRC sent on time; the wait was the service's"
    assert monitor.window.percentiles()["max"] >= monitor.silent_s * 1e6


def test_a_tracking_frame_queued_before_a_krc_packet_is_taken_first(service):
    svc, krc, cell = service
    cam = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam.bind(("127.0.0.1", 0))
    seen: list[str] = []
    core = svc.core
    on_camera, on_krc = core.on_camera_datagram, core.on_krc_datagram
    core.on_camera_datagram = lambda *a: (seen.append("camera"), on_camera(*a))[1]  # type: ignore[method-assign]
    core.on_krc_datagram = lambda *a: (seen.append("krc"), on_krc(*a))[1]  # type: ignore[method-assign]
    try:
        cam.sendto(TRACKING_FRAME, ("127.0.0.1", cell.camera.listen_port))
        krc.sendto(krc_packet(1000, cell.slave.start_pose), ("127.0.0.1", cell.slave.listen_port))
        time.sleep(0.01)  # both queued before the loop reports either socket
        # The loop may report the KRC socket first: the frame is still handled before it.
        svc._on_krc_readable("slave")
    finally:
        cam.close()
    assert seen == ["camera", "krc"]
    assert core.estimator.frames == 1


def test_a_tracking_frame_that_comes_after_both_krc_packets_waits_for_their_replies(service):
    """Both KRCs send at the same instant and the tracking PC on its own clock: a frame that
    came after the packets is taken once both replies are out, not before them (it would hold
    them up and change the slave's state under its command computed ahead)."""
    svc, krc, cell = service
    cam = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam.bind(("127.0.0.1", 0))
    seen: list[str] = []
    core = svc.core
    on_camera, on_krc, sent = core.on_camera_datagram, core.on_krc_datagram, core.on_reply_sent
    core.on_camera_datagram = lambda *a: (seen.append("camera"), on_camera(*a))[1]  # type: ignore[method-assign]
    core.on_krc_datagram = lambda n, *a: (seen.append(f"{n} reply path"), on_krc(n, *a))[1]  # type: ignore[method-assign]
    core.on_reply_sent = lambda n, *a: (seen.append(f"{n} sent"), sent(n, *a))[1]  # type: ignore[method-assign]
    try:
        for link in (cell.master, cell.slave):
            krc.sendto(krc_packet(1000, link.start_pose), ("127.0.0.1", link.listen_port))
        time.sleep(0.002)
        cam.sendto(TRACKING_FRAME, ("127.0.0.1", cell.camera.listen_port))
        time.sleep(0.01)  # all three queued before the loop reports any socket
        svc._on_krc_readable("master")
    finally:
        cam.close()
    assert seen == [
        "master reply path",
        "master sent",
        "slave reply path",
        "slave sent",
        "camera",
    ]
    assert core.estimator.frames == 1  # taken in the same pass, once the replies were out
    assert sorted(replies(krc)) == [1000, 1000]
