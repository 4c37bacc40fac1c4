"""Per-KRC link bookkeeping: IPOC step and gaps, Delay, latency, late and invalid counts.

Pure (time is an argument), so it runs the same on a live socket and on a recording.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rsi_controller.protocol.rsi import LATE_FRACTION
from rsi_controller.types import LinkConfig

#: An IPOC forward jump of more than this many cycles means RSI was restarted.
RESTART_CYCLES = 1000
#: An IPOC up to this many cycles behind the last answered one is an old packet of the same
#: stream: reordered on the network, or still queued after a stall (a drain reads a bounded
#: batch, and the socket buffer holds about 0.7 s of packets). Further back is implausible.
REORDER_CYCLES = 100
#: A Delay may rise by the milliseconds elapsed plus this much before it is implausible.
DELAY_MARGIN = 100
#: Warn when the KRC's Delay (late replies since RSI_ON) reaches these fractions of its ETHERNET
#: Timeout: if the KRC counts late replies in total, RSI breaks off when Delay reaches Timeout.
DELAY_WARN_FRACTIONS = (0.5, 0.8, 0.9)
#: The link events an operator must see (logged as warnings; the others as info).
WARNING_EVENTS = frozenset(
    ("ipoc_gap", "ipoc_restart", "delay_rising", "delay_near_timeout", "link_down")
)


@dataclass
class LinkEvent:
    """Something the log should hear about (returned, not logged here: this layer is pure)."""

    # ipoc_step_learned, ipoc_gap, ipoc_restart, delay_rising, delay_near_timeout, link_up,
    # link_down
    name: str
    fields: dict[str, object] = field(default_factory=dict)

    @property
    def level(self) -> str:
        return "warning" if self.name in WARNING_EVENTS else "info"


class KrcClock:
    """Seconds on the KRC's own clock, from the IPOC of its packets.

    The KRC is the cell's clock: deciding camera freshness against it (rather than the sensor
    PC's wall clock) keeps the watchdog right when the KRC's time is not wall time, and a stalled
    sensor PC does not mistake its own stall for a stale camera. A jump (KRC restart) or a step
    back advances by one nominal cycle instead, so the clock never runs backwards.
    """

    def __init__(self, cycle_s: float) -> None:
        self.cycle_s = cycle_s
        self.now_s = 0.0
        self._last_ipoc: int | None = None

    def advance(self, ipoc: int) -> float:
        if self._last_ipoc is not None:
            step_s = (ipoc - self._last_ipoc) / 1000.0
            self.now_s += step_s if 0.0 < step_s <= 1000 * self.cycle_s else self.cycle_s
        self._last_ipoc = ipoc
        return self.now_s


class LatencyWindow:
    """Receive->send latencies in a fixed ring (no growth), read per summary period.

    Receive is the kernel's arrival stamp of the datagram (``runtime.py``), so a latency holds
    the wake-up and any time the packet waited in the socket. ``count`` only ever grows: the
    summary reads the samples since its period began (``end_period`` moves that start, the
    newest ``capacity`` of them if the period had more), and the metrics exporter reads the same
    ring with a cursor of its own, so neither consumer takes samples from the other.
    """

    def __init__(self, capacity: int = 4096) -> None:
        self._buf = np.zeros(capacity)
        self.count = 0  # samples ever written (the write position, modulo the capacity)
        self._period_start = 0

    @property
    def capacity(self) -> int:
        return int(self._buf.size)

    def add(self, latency_us: float) -> None:
        self._buf[self.count % self._buf.size] = latency_us
        self.count += 1

    def since(self, start: int, end: int | None = None) -> NDArray[np.float64]:
        """The samples ``start`` .. ``end`` (a copy; the overwritten older ones left out)."""
        end = self.count if end is None else end
        start = max(start, end - self._buf.size, 0)
        idx = np.arange(start, end) % self._buf.size
        return self._buf[idx]

    def percentiles(self) -> dict[str, float]:
        """Median, tails and maximum of this summary period."""
        samples = self.since(self._period_start)
        if samples.size == 0:
            return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
        p50, p99, p999 = np.percentile(samples, [50.0, 99.0, 99.9])
        return {
            "p50": float(p50),
            "p99": float(p99),
            "p999": float(p999),
            "max": float(samples.max()),
        }

    def end_period(self) -> None:
        """A summary period ended: the next one's figures start from the next sample."""
        self._period_start = self.count


class LinkMonitor:
    """What one KRC link has done: feed it every packet, reply and rejection."""

    def __init__(
        self,
        name: str,
        cycle_ms: int,
        silent_cycles: int,
        timeout_cycles: int | None = None,
        cell_clock: KrcClock | None = None,
    ) -> None:
        self.name = name
        # Silence is judged on the sensor PC's clock and on the cell's (the slave KRC's IPOC
        # clock): while the other KRC goes on sending, its clock tells this link's silence in
        # KRC cycles, whatever the sensor PC's own timing (a stall of its own, or a KRC clock
        # that is not wall time, as in a lockstep emulator).
        self.cell_clock = cell_clock
        self.last_rx_cell_s: float | None = None
        self.timeout_cycles = timeout_cycles  # the KRC's ETHERNET Timeout, for the Delay warning
        self._delay_warned = 0.0  # the highest DELAY_WARN_FRACTIONS reached this RSI session
        self.cycle_ms = cycle_ms
        self.silent_s = silent_cycles * cycle_ms / 1000.0
        self.ipoc_step: int | None = None  # learned from the first two consecutive packets
        self._step_votes: Counter[int] = Counter()
        self.last_ipoc: int | None = None
        self.last_delay: int | None = None
        self.last_rx_s: float | None = None
        self.up = False
        self.packets = 0
        self.replies = 0
        self.invalid = 0
        self.foreign = 0
        self.late = 0
        self.skipped_stale = 0  # older queued packets not answered after a stall
        self.skipped_no_ipoc = 0  # queued datagrams without an IPOC, unparsed (a flood's junk)
        self.duplicates = 0  # datagrams repeating the IPOC just answered: not answered again
        self.reordered = 0  # datagrams older than one already answered: their cycle has passed
        self.implausible = 0  # IPOC/Delay that no regular stream or restart explains: dropped
        # The last implausible packet (IPOC, Delay): a restart if the next packet follows it.
        self._suspect: tuple[int, int | None] | None = None
        self.gaps = 0
        self.restarts = 0
        self.window = LatencyWindow()

    def classify(self, ipoc: int, delay: int | None = None) -> str:
        """``new``, ``duplicate``, ``stale`` (older, reordered) or ``implausible``.

        A duplicated datagram is the same packet: answering it again would answer a packet twice.
        An IPOC up to ``REORDER_CYCLES`` older than the last is a reordered packet whose cycle
        has passed. A step back beyond that window or forward by more than ``RESTART_CYCLES``,
        or a Delay that rose by more than the milliseconds elapsed (plus a margin), is
        implausible: the packet is dropped and counted. It was a restart of RSI only if the next
        packet follows on from it (that one
        is then ``new`` and ``on_packet`` reports the restart); if the next one follows on from
        the regular stream instead, it was a stray or poisoned datagram and the stream goes on.
        """
        if self.last_ipoc is None:
            return "new"
        step = ipoc - self.last_ipoc
        if step == 0:
            return "duplicate"
        if -REORDER_CYCLES * self._cycle() <= step < 0:
            return "stale"
        suspect, self._suspect = self._suspect, None
        if self._follows(self.last_ipoc, self.last_delay, ipoc, delay):
            return "new"
        if suspect is not None and self._follows(*suspect, ipoc, delay):
            return "new"  # two packets agree on the new stream: RSI restarted
        self._suspect = (ipoc, delay)
        self.implausible += 1
        return "implausible"

    def _cycle(self) -> int:
        return self.ipoc_step or self.cycle_ms

    def _follows(self, ref_ipoc: int, ref_delay: int | None, ipoc: int, delay: int | None) -> bool:
        """Whether (ipoc, delay) can be a later packet of the stream that sent the reference."""
        step = ipoc - ref_ipoc
        if not 0 < step <= RESTART_CYCLES * self._cycle():
            return False
        if delay is None or ref_delay is None or delay <= ref_delay:
            return True  # a Delay that falls is a counter reset, not an impossibility
        # Late cycles cannot outnumber the cycles elapsed; the bound is the elapsed milliseconds
        # plus a margin, loose enough for a KRC that counts in finer units than cycles.
        return delay - ref_delay <= step + DELAY_MARGIN

    def on_packet(self, ipoc: int, delay: int | None, now_s: float) -> list[LinkEvent]:
        events: list[LinkEvent] = []
        self.packets += 1
        if not self.up:
            self.up = True
            events.append(LinkEvent("link_up", {"ipoc": ipoc}))
        if self.last_ipoc is not None:
            step = ipoc - self.last_ipoc
            if step <= 0 or step > RESTART_CYCLES * (self.ipoc_step or self.cycle_ms):
                self.restarts += 1
                events.append(LinkEvent("ipoc_restart", {"previous": self.last_ipoc, "ipoc": ipoc}))
            elif self.ipoc_step is None:
                self._step_votes[step] += 1
                best, votes = self._step_votes.most_common(1)[0]
                if votes >= 3:
                    self.ipoc_step = best
                    events.append(
                        LinkEvent(
                            "ipoc_step_learned",
                            {
                                "step_ms": best,
                                "configured_cycle_ms": self.cycle_ms,
                                "matches_config": best == self.cycle_ms,
                            },
                        )
                    )
            elif step != self.ipoc_step:
                missed = step // self.ipoc_step - 1 if step % self.ipoc_step == 0 else None
                self.gaps += 1
                events.append(
                    LinkEvent(
                        "ipoc_gap",
                        {"step": step, "expected": self.ipoc_step, "missed_packets": missed},
                    )
                )
        if delay is not None and self.last_delay is not None and delay > self.last_delay:
            events.append(LinkEvent("delay_rising", {"delay": delay, "previous": self.last_delay}))
        if delay is not None and self.timeout_cycles:
            events += self._delay_against_timeout(delay)
        self.last_ipoc = ipoc
        self.last_delay = delay if delay is not None else self.last_delay
        self.last_rx_s = now_s
        if self.cell_clock is not None:
            self.last_rx_cell_s = self.cell_clock.now_s
        return events

    def _delay_against_timeout(self, delay: int) -> list[LinkEvent]:
        assert self.timeout_cycles
        if self.last_delay is not None and delay < self.last_delay:
            self._delay_warned = 0.0  # Delay counts from RSI_ON: a new session began
        reached = [f for f in DELAY_WARN_FRACTIONS if delay >= f * self.timeout_cycles]
        if not reached or reached[-1] <= self._delay_warned:
            return []
        self._delay_warned = reached[-1]
        return [
            LinkEvent(
                "delay_near_timeout",
                {
                    "delay": delay,
                    "timeout": self.timeout_cycles,
                    "fraction": reached[-1],
                    "hint": "if the KRC counts late replies in total, RSI breaks off "
                    "(KSS29002) when Delay reaches Timeout",
                },
            )
        ]

    def on_reply(self, latency_s: float) -> None:
        self.replies += 1
        us = latency_s * 1e6
        self.window.add(us)
        if latency_s > LATE_FRACTION * self.cycle_ms / 1000.0:
            self.late += 1

    def end_period(self) -> None:
        """A summary period ended: the next summary's latency figures start afresh."""
        self.window.end_period()

    def on_invalid(self) -> None:
        self.invalid += 1

    @classmethod
    def for_link(cls, link: LinkConfig, silent_cycles: int, cell_clock: KrcClock) -> LinkMonitor:
        return cls(link.name, link.cycle_ms, silent_cycles, link.timeout_cycles, cell_clock)

    def check_silent(self, now_s: float) -> LinkEvent | None:
        """Link-down once, when no packet came for ``silent_cycles`` cycles, on the sensor PC's
        clock or on the cell's."""
        if not self.up:
            return None
        wall = now_s - self.last_rx_s if self.last_rx_s is not None else 0.0
        cell = (
            self.cell_clock.now_s - self.last_rx_cell_s
            if self.cell_clock is not None and self.last_rx_cell_s is not None
            else 0.0
        )
        if wall > self.silent_s or cell > self.silent_s:
            self.up = False
            return LinkEvent(
                "link_down",
                {"silent_s": round(wall, 4), "silent_cell_s": round(cell, 4),
                 "last_ipoc": self.last_ipoc},
            )  # fmt: skip
        return None

    def summary(self) -> dict[str, object]:
        return {
            "link": self.name,
            "up": self.up,
            "packets": self.packets,
            "replies": self.replies,
            "late": self.late,
            "invalid": self.invalid,
            "foreign": self.foreign,
            "skipped_stale": self.skipped_stale,
            "skipped_no_ipoc": self.skipped_no_ipoc,
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "implausible": self.implausible,
            "ipoc_gaps": self.gaps,
            "ipoc_restarts": self.restarts,
            "delay": self.last_delay,
            "latency_us": {k: round(v, 1) for k, v in self.window.percentiles().items()},
        }


#: A network reorders camera datagrams by a few frames; a counter further back than this, or a
#: clock that did not go back with it, is a restarted tracker (or a stray datagram).
CAMERA_REORDER_FRAMES = 10
CAMERA_REORDER_S = 1.0


class CameraSequence:
    """Tells a restarted tracker from a reordered or stray datagram, by frame counter and clock.

    DTrack counts frames up from its start. A counter that went back by a few frames with a
    clock that went back with it is a reordered datagram (``stale``). Anything else that goes
    back is ``implausible`` and dropped, unless the frame before it was implausible too and this
    one follows on from it: two frames agree on a new count, so the tracker was restarted
    (``restart``: the estimator must start again from this frame).
    """

    def __init__(self) -> None:
        self.last: tuple[int, float] | None = None  # frame counter, timestamp
        self._suspect: tuple[int, float] | None = None
        self.restarts = 0
        self.implausible = 0

    def classify(self, frame: int, timestamp_s: float) -> str:
        last = self.last
        if last is None or frame > last[0]:
            self.last = (frame, timestamp_s)
            self._suspect = None
            return "new"
        back_frames, back_s = last[0] - frame, last[1] - timestamp_s
        if back_frames <= CAMERA_REORDER_FRAMES and 0.0 <= back_s <= CAMERA_REORDER_S:
            return "stale"
        suspect, self._suspect = self._suspect, None
        if (
            suspect is not None
            and 0 < frame - suspect[0] <= CAMERA_REORDER_FRAMES
            and 0.0 <= timestamp_s - suspect[1] <= CAMERA_REORDER_S
        ):
            self.last = (frame, timestamp_s)
            self.restarts += 1
            return "restart"
        self._suspect = (frame, timestamp_s)
        self.implausible += 1
        return "implausible"
