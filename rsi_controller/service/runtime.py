"""The I/O shell: UDP sockets, the asyncio loop, signals and the clock around ``ServiceCore``.

Event-driven: a reply is computed in the socket's reader callback, right after ``recvmsg``;
no timer sits on the reply path. A datagram's receive time is the kernel's arrival stamp. Each
reader drains its socket, so after a stall only the newest queued KRC packet is answered (the older ones are counted as skipped). A drain reads at most
``MAX_DATAGRAMS_PER_WAKEUP`` datagrams, so a flood cannot hold the loop: the rest wait for the
next wake-up, after the other sockets and the timers had their turn. The only timers are the
silence/camera check and the once-a-second summary.

Nothing that goes wrong inside the loop ends it: an exception in a reader, the reply path, the
recorder or the periodic checks is logged with its traceback and faults the session, which then
ramps both arms down and sends Stop=1 like any other fault (``_contain``).
"""

from __future__ import annotations

import asyncio
import contextlib
import faulthandler
import re
import select
import signal
import socket
import struct
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rsi_controller.config import CellConfig
from rsi_controller.service.core import ServiceCore
from rsi_controller.service.logs import RateLimiter, get_logger
from rsi_controller.service.master_watch import master_wait_s
from rsi_controller.service.poll_window import TIMER_SLACK_S, PollWindow, warm_codec
from rsi_controller.service.realtime import RealtimeSetup, event_loop_choice
from rsi_controller.service.recorder import Recorder, free_name
from rsi_controller.service.systemd import Notifier

if TYPE_CHECKING:
    from rsi_controller.service.exporter import MetricsExporter

RECV_BUFFER = 65536
#: Datagrams read from one socket per wake-up. A KRC sends one per cycle and the camera one per
#: frame; even after a 100 ms stall a drain holds fewer than this.
MAX_DATAGRAMS_PER_WAKEUP = 16
#: Once stopping, give the KRCs this long to take Stop=1 before leaving anyway.
SHUTDOWN_GRACE_S = 3.0


#: Linux SO_TIMESTAMPNS (= SCM_TIMESTAMPNS): the kernel stamps each datagram on arrival
#: (CLOCK_REALTIME, struct timespec), so a packet's latency includes the wake-up and any time it
#: waited in the socket while the service was busy or stalled.
_SO_TIMESTAMPNS: int | None = getattr(
    socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None
)
_TIMESPEC = struct.Struct("@qq")
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)


def _bind_udp(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER)
    if _SO_TIMESTAMPNS is not None:
        with contextlib.suppress(OSError):  # without it: stamped when read (later, not earlier)
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(exc.errno, f"cannot listen on {host}:{port}: {exc.strerror}") from None
    sock.setblocking(False)
    return sock


_IPOC_HINT = re.compile(rb"<IPOC>\s*([0-9]{1,20})\s*</IPOC>")


def _ipoc_hint(d: _Datagram) -> int:
    """The IPOC a datagram seems to carry, for ordering only (-1: none found)."""
    m = _IPOC_HINT.search(d.data)
    return int(m.group(1)) if m else -1


@dataclass
class _Datagram:
    data: bytes
    addr: tuple[str, int]
    t_rx: float  # arrival (the kernel's stamp): where the reply's latency starts
    t_read: float  # when the service took it: the time of its cycle for the core


class Service:
    """Runs a ``ServiceCore`` on real sockets until stopped."""

    def __init__(
        self,
        cell: CellConfig,
        core: ServiceCore | None = None,
        recorder: Recorder | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.cell = cell
        self.clock = clock
        self.t0 = clock()
        self.logger = get_logger(service="rsi-controller")
        self.rate = RateLimiter(1.0)
        self.recorder = recorder
        self.core = core or ServiceCore(cell, log=self._log, recorder=recorder)
        self.core.log = self._log
        self.socks: dict[str, socket.socket] = {}
        self.camera_sock: socket.socket | None = None
        self.poll_window: PollWindow | None = None  # set up by run() when configured
        # Set by run_service when the realtime set-up granted the window (SCHED_FIFO). A service
        # run otherwise (the lockstep sessions of the demo and the experiments, time-shared with
        # their emulator) polls nothing: there the spin cost 100 us of CPU a cycle.
        self.poll_window_allowed = False
        self._window_timer: asyncio.TimerHandle | None = None
        self._stop_requested_at: float | None = None
        self._terminal_at: float | None = None
        self._done = asyncio.Event()
        # Stop signals caught before the loop took them over (run_service): honoured once it runs.
        self.early_signals: list[str] = []
        self.notifier = Notifier(log=self._log)
        self.exporter: MetricsExporter | None = None
        if cell.service.metrics is not None:
            from rsi_controller.service.exporter import MetricsExporter  # only when asked for

            self.exporter = MetricsExporter(self.core, recorder)

    # --------------------------------------------------------------- logging

    def _log(
        self, event: str, level: str = "info", rate_key: str | None = None, **fields: Any
    ) -> None:
        if rate_key is not None:
            now = self.clock()
            if not self.rate.allow(rate_key, now):
                return
            held = self.rate.take_suppressed(rate_key)
            if held:
                fields["suppressed_since_last"] = held
        getattr(self.logger, level if level in ("info", "warning", "error", "debug") else "info")(
            event, **fields
        )

    def now(self) -> float:
        return self.clock() - self.t0

    # --------------------------------------------------------------- sockets

    def open(self) -> None:
        """Bind every socket: the sensor PC must listen before the KRCs start RSI."""
        for link in self.cell.links:
            self.socks[link.name] = _bind_udp(link.listen_host, link.listen_port)
        cam = self.cell.camera
        self.camera_sock = _bind_udp(cam.listen_host, cam.listen_port)
        metrics = self.cell.service.metrics
        if self.exporter is not None and metrics is not None:
            try:
                port = self.exporter.start(metrics.host, metrics.port)
            except OSError as exc:
                raise OSError(
                    exc.errno, f"cannot serve metrics on {metrics.host}:{metrics.port}: {exc}"
                ) from None
            self._log("metrics_serving", url=f"http://{metrics.host}:{port}/metrics")

    def close(self) -> None:
        for sock in [*self.socks.values(), self.camera_sock]:
            if sock is not None:
                sock.close()
        self.notifier.close()
        if self.exporter is not None:
            self.exporter.close()
        if self.core.replanner is not None:
            self.core.replanner.close()

    def _drain(
        self, sock: socket.socket, allowed_ip: str, on_foreign: Callable[[str], None]
    ) -> list[_Datagram]:
        out: list[_Datagram] = []
        for _ in range(MAX_DATAGRAMS_PER_WAKEUP):
            try:
                data, ancillary, _flags, addr = sock.recvmsg(RECV_BUFFER, _ANCILLARY)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:  # e.g. ICMP port unreachable reported on a UDP socket
                self._log("socket_error", level="warning", rate_key="socket-error", error=str(exc))
                return out
            if addr[0] != allowed_ip:
                on_foreign(addr[0])
                continue
            out.append(_Datagram(data, addr, *self._arrival(ancillary)))
        return out

    def _arrival(self, ancillary: list[tuple[int, int, bytes]]) -> tuple[float, float]:
        """When the datagram arrived and when it was read, on the service clock. Arrival is the
        kernel's stamp (wall clock), taken back from now by how long ago it was in wall time
        (now without a stamp). The core gets the read time: a packet that waited while the
        service was stalled is no silence of the KRC (a lockstep KRC waits for the reply)."""
        now, wall_ns = self.clock(), time.time_ns()
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                sec, nsec = _TIMESPEC.unpack_from(payload)
                # Never later than now: a wall-clock step must not make a packet young.
                return float(now - max(0, wall_ns - (sec * 1_000_000_000 + nsec)) * 1e-9), now
        return now, now

    def _contain(self, where: str, exc: Exception) -> None:
        """An unexpected exception in the loop: log it and fault, so the session ramps down."""
        self._log(
            "loop_error",
            level="error",
            rate_key=f"loop-error-{where}",
            where=where,
            error=repr(exc),
            traceback=traceback.format_exc(limit=8),
        )
        try:
            self.core.internal_error(f"{where}: {type(exc).__name__}: {exc}")
        except Exception as again:  # the fault path itself failed: the log must still say so
            self._log("fault_path_error", level="error", where=where, error=repr(again))

    def _on_krc_readable(self, name: str) -> list[str]:
        """Answer the packets waiting on ``name`` and the other links; the links answered."""
        if not self._anything_queued():
            # Both KRCs send at about the same instant: the first reader answers both links,
            # and the loop still calls the other link's reader (as does the periodic check).
            return []
        # The queued tracking frames are read now and taken in the order they came: one that
        # came before the slave's packet just before its reply (the command uses the newest
        # pose, whatever order the loop reports the sockets in), the rest once the replies are
        # out. A frame that came after the packets (the tracking PC sends on its own clock)
        # must not hold up their replies, nor change the slave's state so that its command
        # computed ahead no longer holds.
        frames = self._read_frames()
        taken = bool(frames)
        # The links never wait for each other's bookkeeping: a packet already waiting on the
        # other link (both KRCs send at about the same instant) is answered before either
        # link's recording row and next command (computed ahead) are done.
        answered = []
        order = [name, *(other for other in self.socks if other != name)]
        try:
            if self._wait_for_master():  # the master's packet came: answered (seen) first
                order = [self.cell.master.name, self.cell.slave.name]
        except Exception as exc:
            self._contain("wait for master", exc)
        for n in order:
            try:
                if self._answer_newest(n, frames if n == self.cell.slave.name else None):
                    answered.append(n)
            except Exception as exc:
                self._contain(f"{n} reader", exc)
        self.core.master_watch.waited_for_master = False
        self._take_frames(frames, until=None)
        for n in answered:
            try:
                self.core.after_reply(n)
            except Exception as exc:
                self._contain(f"{n} after reply", exc)
        if taken and self.cell.slave.name not in answered:
            try:
                self.core.after_camera()  # the replies are out: now off the reply path
            except Exception as exc:
                self._contain("camera after reply", exc)
        if answered:
            self._arm_poll_window()
        return answered

    def _anything_queued(self) -> bool:
        """Whether any KRC or camera socket has a datagram (or an error) to read: one select
        instead of the empty reads of every socket a reader's pass would make."""
        assert self.camera_sock is not None
        readable, _, _ = select.select([*self.socks.values(), self.camera_sock], [], [], 0)
        return bool(readable)

    def _arm_poll_window(self) -> None:
        """Start the next poll window ``lead`` before the next packet is due (none: off)."""
        window = self.poll_window
        if window is None:
            return
        if self._window_timer is not None:
            self._window_timer.cancel()
            self._window_timer = None
        now = self.clock()
        due = window.next_due(now)
        if due is not None:
            opens_at = due - window.lead_s
            self._window_timer = asyncio.get_running_loop().call_later(
                max(0.0, opens_at - TIMER_SLACK_S - now), self._poll_window_opens, opens_at
            )

    def _warm_reply_path(self, name: str, data: bytes) -> None:
        try:
            warm_codec(self.core.channels[name].codec, data)
        except Exception as exc:  # a warm-up is never worth a fault: off, and said once
            assert self.poll_window is not None
            self.poll_window.warm = None
            self._log("poll_warm_disabled", level="warning", link=name, error=repr(exc))

    def _poll_window_opens(self, opens_at: float) -> None:
        self._window_timer = None
        assert self.poll_window is not None
        try:
            self.poll_window.run(opens_at, self._on_krc_readable, self._on_camera_readable)
        except Exception as exc:
            self._contain("poll window", exc)
        self._arm_poll_window()  # also after a timer that fired too early (nothing done)

    def _wait_for_master(self) -> bool:
        """Before the slave's reply: wait briefly for a master packet due at about the same
        instant (service/master_watch.py); True if one came (or is queued). In vain, the watch
        is told so: that master cycle is missing."""
        watch, sock = self.core.master_watch, self.socks[self.cell.master.name]
        if not watch.master_due():
            return False
        queued, _, _ = select.select([self.socks[self.cell.slave.name], sock], [], [], 0)
        if sock in queued:
            return True
        if not queued:
            return False  # no slave packet waiting (a periodic check): nothing to wait for
        readable, _, _ = select.select([sock], [], [], master_wait_s(self.cell.slave.cycle_s))
        watch.waited_for_master = not readable
        return bool(readable)

    def _answer_newest(self, name: str, frames: list[_Datagram] | None = None) -> bool:
        """Answer the newest queued packet of ``name``, if there is one; True if answered.
        ``frames``: tracking frames read, not yet taken; those that came before the packet
        answered are taken (and removed) just before its reply path."""
        sock = self.socks[name]
        link = self.core.channels[name]
        datagrams = self._drain(sock, link.link.krc_ip, lambda ip: self._foreign(name, ip))
        if len(datagrams) > 1:
            # After a stall (or a reordering network) answer only the newest packet: the one
            # with the highest IPOC, which need not be the last to arrive. The full parse of the
            # chosen one still decides; this only orders the candidates.
            datagrams.sort(key=_ipoc_hint)
        # Newest first: answer the newest packet that parses, skip the older ones.
        for i in range(len(datagrams) - 1, -1, -1):
            d = datagrams[i]
            if frames:
                self._take_frames(frames, until=d.t_rx)
            try:
                reply = self.core.on_krc_datagram(name, d.data, d.t_read - self.t0)
            except Exception as exc:
                self._contain(f"{name} reply path", exc)
                # The KRC still gets an answer for its cycle: the ramp towards rest, then Stop.
                reply = self.core.emergency_reply(name, _ipoc_hint(d))
            if reply is None:
                continue
            # Stamped before sendto: on loopback the KRC can have the reply before sendto
            # returns (the receiver is woken inside the call).
            sent = self.clock()
            try:
                sock.sendto(reply, d.addr)
            except OSError as exc:
                self._log(
                    "send_failed",
                    level="warning",
                    rate_key=f"send-{name}",
                    link=name,
                    error=str(exc),
                )
                return False
            self.core.on_reply_sent(name, sent - d.t_rx)
            if self.poll_window is not None:
                self.poll_window.note_arrival(name, d.t_rx, d.data)
            # The older ones are not parsed: those with an IPOC were packets whose cycle has
            # passed, those without one could never have been answered (junk in a flood).
            stale = sum(1 for older in datagrams[:i] if _ipoc_hint(older) >= 0)
            link.monitor.skipped_stale += stale
            link.monitor.skipped_no_ipoc += i - stale
            if stale:
                self._log(
                    "stale_packets_skipped",
                    level="warning",
                    rate_key=f"stale-{name}",
                    link=name,
                    skipped=stale,
                )
            return True
        return False

    def _foreign(self, name: str, ip: str) -> None:
        self.core.channels[name].monitor.foreign += 1
        self._log(
            "foreign_datagram_dropped",
            level="warning",
            rate_key=f"foreign-{name}",
            link=name,
            source=ip,
            expected=self.core.channels[name].link.krc_ip,
        )

    def _on_camera_readable(self) -> bool:
        """Take the queued tracking frames and compute the slave's next command again from
        them (none of its packets is waiting); True if there were any."""
        frames = self._read_frames()
        self._take_frames(frames, until=None)
        if frames:
            try:
                self.core.after_camera()
            except Exception as exc:
                self._contain("camera reader", exc)
        return bool(frames)

    def _read_frames(self) -> list[_Datagram]:
        """The queued tracking frames, read (and stamped) but not yet taken."""
        assert self.camera_sock is not None
        try:
            return self._drain(self.camera_sock, self.cell.camera.source_ip, self._camera_foreign)
        except Exception as exc:
            self._contain("camera reader", exc)
            return []

    def _take_frames(self, frames: list[_Datagram], until: float | None) -> None:
        """Take the frames of ``frames`` that arrived by ``until`` (None: all), in order, and
        remove them from it."""
        while frames and (until is None or frames[0].t_rx <= until):
            d = frames.pop(0)
            try:
                self.core.on_camera_datagram(d.data, d.t_read - self.t0)
            except Exception as exc:
                self._contain("camera reader", exc)

    def _camera_foreign(self, ip: str) -> None:
        self.core.camera_invalid += 1
        self._log(
            "foreign_datagram_dropped",
            level="warning",
            rate_key="foreign-camera",
            link="camera",
            source=ip,
            expected=self.cell.camera.source_ip,
        )

    # --------------------------------------------------------------- loop

    def request_stop(self, reason: str) -> None:
        if self._stop_requested_at is None:
            self._stop_requested_at = self.now()
            self._log("stop_requested", reason=reason)
            self.notifier.stopping(f"stopping: {reason}")
            self.core.request_stop(reason)
        else:
            self._done.set()  # a second signal: leave now

    def _summary(self) -> dict[str, Any]:
        summary = self.core.summary()
        if self.poll_window is not None:
            summary["poll_window"] = self.poll_window.summary(self.clock())
        return summary

    def _finished(self) -> bool:
        core = self.core
        if not core.safety.terminal or not core.stop_ramps_over:
            return False  # a fault ramps (and the slave compensates) before Stop=1 is due
        waiting_for_stop = [
            n
            for n, ch in core.channels.items()
            if ch.monitor.up and ch.has_stop and not core.stop_sent[n]
        ]
        if not waiting_for_stop:
            return True
        if self._terminal_at is None:
            self._terminal_at = self.now()
        return self.now() - self._terminal_at > SHUTDOWN_GRACE_S

    async def run(
        self, max_duration_s: float | None = None, on_ready: Callable[[], None] | None = None
    ) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        if not self.socks:
            self.open()
        for name, sock in self.socks.items():
            loop.add_reader(sock.fileno(), self._on_krc_readable, name)
        assert self.camera_sock is not None
        loop.add_reader(self.camera_sock.fileno(), self._on_camera_readable)
        rt = self.cell.service.realtime
        if rt.poll_lead_ms > 0 and self.poll_window_allowed:
            self.poll_window = PollWindow(
                lead_s=rt.poll_lead_ms / 1e3,
                tail_s=rt.poll_tail_ms / 1e3,
                fds={n: s.fileno() for n, s in self.socks.items()},
                camera_fd=self.camera_sock.fileno(),
                cycles={link.name: link.cycle_s for link in self.cell.links},
                clock=self.clock,
                warm=self._warm_reply_path if rt.poll_warm else None,
            )
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
        for name in self.early_signals:
            self.request_stop(name)
        self._log(
            "listening",
            **{n: f"{s.getsockname()[0]}:{s.getsockname()[1]}" for n, s in self.socks.items()},
            camera=f"{self.camera_sock.getsockname()[0]}:{self.camera_sock.getsockname()[1]}",
        )
        if on_ready is not None:
            on_ready()
        self.notifier.ready(f"listening, {self.core.safety.state.value}")
        period = min(link.cycle_s for link in self.cell.links) / 2
        next_summary = self.now() + self.cell.service.summary_period_s
        try:
            while not self._done.is_set():
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(self._done.wait(), timeout=period)
                # Read what is queued before judging silence: after a stall of this process
                # the packets are waiting in the socket, the KRC is not silent.
                for name in self.socks:
                    self._on_krc_readable(name)
                self._on_camera_readable()
                now = self.now()
                # Fed here, by the loop that answers the KRCs: if it hangs, systemd kills us.
                self.notifier.feed(now)
                try:
                    self.core.tick(now)
                    if now >= next_summary:
                        next_summary = now + self.cell.service.summary_period_s
                        summary = self._summary()
                        self._log("summary", **summary)
                        if self.exporter is not None:
                            self.exporter.update()
                        for ch in self.core.channels.values():
                            ch.monitor.end_period()  # latency figures are per summary period
                        self.notifier.status(f"{summary['state']}, task t={summary['task_t_s']} s")
                except Exception as exc:
                    self._contain("periodic checks", exc)
                if self._finished():
                    break
                if max_duration_s is not None and now > max_duration_s:
                    self._log("max_duration_reached", seconds=max_duration_s)
                    self.request_stop("max duration")
                    max_duration_s = None
        finally:
            if self._window_timer is not None:
                self._window_timer.cancel()
                self._window_timer = None
            for sock in [*self.socks.values(), self.camera_sock]:
                if sock is not None:
                    with contextlib.suppress(ValueError, OSError):
                        loop.remove_reader(sock.fileno())
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                    loop.remove_signal_handler(sig)
        final = self._summary()
        self._log("stopped", **final)
        if self.exporter is not None:
            self.exporter.update()
        return final


def open_recording(path: Path, cell: CellConfig) -> Recorder:
    """A new recording at ``path``, or at the first free ``stem-N`` name beside it, logged.

    An earlier recording is evidence of what the cell did; a new run never overwrites it.
    """
    candidate = path
    for n in range(1, 10_000):
        try:
            recorder = Recorder(
                candidate,
                chunk_rows=cell.service.record_max_cycles,
                meta={"cell": str(cell.source)},
                part_s=cell.service.record_part_s,
            )
        except FileExistsError:
            candidate = free_name(path, n)
            continue
        if candidate != path:
            get_logger(service="rsi-controller").warning(
                "recording_renamed",
                requested=str(path),
                recording=str(candidate),
                reason="a recording with the requested name exists and is kept",
            )
        return recorder
    raise FileExistsError(f"{path}: 10000 recordings of that name exist; choose another --record")


def run_service(
    cell: CellConfig,
    record: Path | None = None,
    max_duration_s: float | None = None,
    on_ready: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Blocking entry point of ``rsi-controller run``."""
    # A stop asked for during start-up (the preview plan takes seconds, then sockets and the
    # realtime set-up) is kept and honoured once the loop runs, instead of killing the process
    # without its ramp and Stop=1.
    early: list[str] = []
    previous = _catch_stop_signals(early)
    recorder = None
    try:
        recorder = open_recording(record, cell) if record else None
        service = Service(cell, recorder=recorder)
        service.early_signals = early
        if service.notifier.watchdog_s is not None:
            # The watchdog ends a hung process with SIGABRT: leave every thread's stack in the
            # journal, so the hang can be found.
            faulthandler.enable()
        if recorder is not None:
            service._log("recording", path=str(recorder.path))
        service.open()
        setup = RealtimeSetup(cell)
        service.poll_window_allowed = bool(setup.apply(service._log)["poll_window"].get("granted"))
        loop_factory, _ = event_loop_choice(cell.service.realtime.event_loop)
        try:
            with asyncio.Runner(loop_factory=loop_factory) as runner:
                return runner.run(service.run(max_duration_s=max_duration_s, on_ready=on_ready))
        finally:
            setup.close()
            service.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if recorder is not None:
            recorder.close()


def _catch_stop_signals(into: list[str]) -> dict[signal.Signals, Any]:
    """Note SIGINT/SIGTERM in ``into`` until the loop takes them; the handlers they replaced."""
    if threading.current_thread() is not threading.main_thread():
        return {}  # only the main thread may set handlers; its caller keeps its own
    return {
        sig: signal.signal(sig, lambda s, _f: into.append(signal.Signals(s).name))
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
