"""A short, bounded busy-poll of the sockets around the instant the next KRC packet is due.

Between two packets the service has nothing to do for most of a cycle; waiting in the kernel
lets the CPU idle (and a vCPU be descheduled by its host), so the packet's wake-up, not the
reply's work, sets a good part of the reply's latency. Each KRC sends on its interpolation
clock, so the next packet's arrival is known to within the link's jitter: the last packet's
kernel arrival stamp plus whole cycles. From ``lead_s`` before that instant the service polls
its sockets without blocking, so the packet is read the moment it lands, until every streaming
link was answered or ``tail_s`` after the due instant (a late or silent KRC cannot make it spin
longer); then it waits in the kernel as before.

When the window opens, and no packet has come yet, the codec of each link due parses that
link's last datagram and fills its reply template once, results thrown away
(:func:`warm_codec`): after a cycle of other work (the next commands computed ahead, the
recorder) the parser's and the template's code and data are out of the caches, and the first
parse after the wait cost 130 us more CPU than a warm one (``bench_reply_path.py --gap-ms 12``).
``RsiCodec.parse`` and ``build`` are pure (the codec keeps only a reused parser and a template),
so the warm-up changes no state and sends nothing; it runs before the packet is due, and the
sockets are polled between the links' warm-ups.

What the window changes is only *when* a socket is read, never what is done with a datagram:
a readable socket goes to the same reader as in the event loop (``on_krc`` / ``on_camera``),
with every check of the reply path, and a packet that comes before the window is answered by
the event loop as before. The camera socket is served in the window too.

The loop's timer that starts a window has a resolution of about a millisecond, so it is asked
for ``TIMER_SLACK_S`` early, and the rest of the time to the window is a blocking ``select`` on
the same sockets: a packet that comes then is still answered at once, and no CPU is spent. A
datagram that ends that wait early is served and the wait goes on (the polling never starts
before the opening); a window the loop reaches only after its end does nothing.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from rsi_controller.protocol.rsi import RsiCodec, RsiError, SensorReply

#: A link whose last packet is older than this many cycles is not streaming: no window for it
#: (a window for a KRC that stopped would be CPU spent every cycle for nothing).
STREAMING_CYCLES = 3
#: The loop's timer that starts a window is asked for this long before the window opens: loop
#: timers are late or early by up to a millisecond or so (uvloop: 1 ms resolution); the rest is
#: a blocking wait on the sockets with microsecond resolution.
TIMER_SLACK_S = 0.0015
#: A timer that fired this much earlier than asked is re-armed instead of blocking the loop
#: until the window opens.
EARLY_LIMIT_S = 0.004
_SELECT_FD_LIMIT = 1024  # FD_SETSIZE
#: A packet later than its due instant (within the window) moves the phase by this fraction
#: of its lateness: the clocks' drift is followed, one late packet hardly counts.
PHASE_FOLLOW = 1 / 16


@dataclass
class WindowCounters:
    """What the windows cost and gave, for the summary (``poll_window``)."""

    windows: int = 0
    answered: int = 0  # windows in which every streaming link was answered
    expired: int = 0  # windows that reached their end first (late or lost packet)
    cpu_s: float = 0.0  # CPU time of the windows (warm-up and polling, not answering), total
    blocked_s: float = 0.0  # time blocked in select before a window opened (no CPU)
    longest_s: float = (
        0.0  # wall time of the longest window, from its opening (answers not counted)
    )

    def as_dict(self, elapsed_s: float) -> dict[str, Any]:
        return {
            "windows": self.windows,
            "answered": self.answered,
            "expired": self.expired,
            "cpu_ms_per_window": round(1e3 * self.cpu_s / self.windows, 3)
            if self.windows
            else None,
            "longest_ms": round(1e3 * self.longest_s, 3),
            # The CPU the windows took, as a share of one core over the time measured.
            "cpu_share": round(self.cpu_s / elapsed_s, 4) if elapsed_s > 0 else None,
        }


@dataclass
class PollWindow:
    """When the next window opens, and the window itself. ``fds``: name -> file descriptor of
    each KRC socket; ``camera_fd`` the tracking socket; ``cycles``: name -> cycle (s)."""

    lead_s: float
    tail_s: float
    fds: Mapping[str, int]
    camera_fd: int
    cycles: Mapping[str, float]
    clock: Callable[[], float]
    warm: Callable[[str, bytes], None] | None = None  # see warm_codec; None: no warm-up
    last_arrival: dict[str, float] = field(default_factory=dict)
    phase: dict[str, float] = field(default_factory=dict)  # an early arrival: due = + k cycles
    last_datagram: dict[str, bytes] = field(default_factory=dict)
    counters: WindowCounters = field(default_factory=WindowCounters)
    _since: float | None = None

    @property
    def enabled(self) -> bool:
        return self.lead_s > 0

    def note_arrival(self, name: str, t_rx: float, data: bytes) -> None:
        """A packet of ``name`` (``data``) that arrived at ``t_rx`` (service clock) was answered."""
        self.last_arrival[name] = t_rx
        self.last_datagram[name] = data
        # The earliest arrivals mark the KRC's clock: one that came late (a wake-up of the KRC,
        # the network) must not move the next window after its packet. Later arrivals move
        # the phase slowly (clock drift), one beyond the window at once (RSI restarted).
        c = self.cycles[name]
        phase = self.phase.get(name)
        if phase is None:
            self.phase[name] = t_rx
            return
        expected = phase + c * round((t_rx - phase) / c)
        late = t_rx - expected
        if late <= 0 or late > self.lead_s + self.tail_s:
            self.phase[name] = t_rx
        else:
            self.phase[name] = expected + late * PHASE_FOLLOW
        if self._since is None:
            self._since = t_rx

    def streaming(self, now: float) -> list[str]:
        return [
            n for n, t in self.last_arrival.items() if now - t < STREAMING_CYCLES * self.cycles[n]
        ]

    def due(self, name: str, now: float) -> float:
        """When the next packet of ``name`` is due after ``now``: whole cycles after its phase,
        the first such instant after the last arrival."""
        t, c = self.phase[name], self.cycles[name]
        after = max(now, self.last_arrival[name] + self.lead_s + self.tail_s)
        return t + c * max(1, math.ceil((after - t) / c))

    def next_due(self, now: float) -> float | None:
        """The earliest instant a streaming link's next packet is due after ``now``."""
        return min((self.due(n, now) for n in self.streaming(now)), default=None)

    def run(
        self,
        opens_at: float,
        on_krc: Callable[[str], Sequence[str]],
        on_camera: Callable[[], object],
    ) -> bool:
        """The window that opens at ``opens_at``: poll until every link streaming then was
        answered, or ``lead_s + tail_s`` after it opened. False: called too early, nothing done
        (re-arm the timer)."""
        now = self.clock()
        if opens_at - now > EARLY_LIMIT_S:
            return False
        closes_at = opens_at + self.lead_s + self.tail_s
        # The links due in this window (two links out of phase get a window each).
        waiting = {n for n in self.streaming(now) if self.due(n, opens_at) <= closes_at}
        by_fd = {fd: n for n, fd in self.fds.items()}
        poller = select.poll()
        for fd in (*by_fd, self.camera_fd):
            poller.register(fd, select.POLLIN)
        c = self.counters
        c.windows += 1
        # Not yet: wait in the kernel (a packet that comes now is taken at once). A datagram
        # that ends the wait early (a tracking frame, a packet of a link out of phase, junk)
        # is served and the wait goes on: the busy polling starts at the opening, never
        # earlier, so the window's spin stays within lead + tail.
        fds = [*by_fd, self.camera_fd]
        while waiting and now < opens_at:
            if max(fds) < _SELECT_FD_LIMIT:  # select takes microseconds
                readable = select.select(fds, [], [], opens_at - now)[0]
                ready = [(fd, select.POLLIN) for fd in readable]
            else:  # poll whole milliseconds, rounded down (spun the rest)
                ready = poller.poll(math.floor(1e3 * (opens_at - now)))
            later = self.clock()
            c.blocked_s += later - now
            if not ready:
                now = later
                break
            self._serve(ready, by_fd, on_krc, on_camera, waiting)
            now = self.clock()
        if waiting and now >= closes_at:
            # The loop came to this window after its end (a stall elsewhere): its packets are
            # the event loop's; no warm-up or polling for a window that is over.
            c.expired += 1
            return True
        start, cpu_start = now, time.thread_time()
        serving = serving_cpu = 0.0

        def serve(ready: list[tuple[int, int]]) -> None:
            nonlocal serving, serving_cpu
            t, t_cpu = self.clock(), time.thread_time()
            self._serve(ready, by_fd, on_krc, on_camera, waiting)
            serving += self.clock() - t
            serving_cpu += time.thread_time() - t_cpu

        if self.warm is not None:
            for n in sorted(waiting):
                ready = poller.poll(0)
                if ready:  # a packet came: no more warming, it is answered now
                    serve(ready)
                    break
                self.warm(n, self.last_datagram[n])
            now = self.clock()
        while waiting and now < closes_at:
            ready = poller.poll(0)
            if ready:
                serve(ready)
            now = self.clock()
        c.cpu_s += time.thread_time() - cpu_start - serving_cpu
        c.longest_s = max(c.longest_s, now - start - serving)
        if waiting:
            c.expired += 1
        else:
            c.answered += 1
        return True

    def _serve(
        self,
        ready: list[tuple[int, int]],
        by_fd: Mapping[int, str],
        on_krc: Callable[[str], Sequence[str]],
        on_camera: Callable[[], object],
        waiting: set[str],
    ) -> None:
        names = [by_fd[fd] for fd, _ in ready if fd in by_fd]
        if any(fd == self.camera_fd for fd, _ in ready) and not names:
            on_camera()  # a KRC reader takes the queued frames itself, first
        if names:
            waiting.difference_update(on_krc(names[0]))  # answers the other links' too

    def summary(self, now: float) -> dict[str, Any]:
        return self.counters.as_dict(now - self._since if self._since is not None else 0.0)


def warm_codec(codec: RsiCodec, data: bytes) -> None:
    """Parse ``data`` and build a reply with ``codec``, keeping nothing: the code and data of the
    reply path's parse and encode are in the caches when the link's next packet comes."""
    try:
        packet = codec.parse(data)
    except RsiError:
        return  # the last datagram answered always parses; nothing to warm otherwise
    codec.build(SensorReply(ipoc=packet.ipoc, axis_correction=_ZERO6, stop=False))


_ZERO6 = (0.0,) * 6

__all__ = ["PollWindow", "WindowCounters", "warm_codec"]
