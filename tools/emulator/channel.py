"""One KRC's UDP path in the emulator: its socket (kernel receive stamps), the fault schedule
applied to each datagram in both directions, and the timers of held-back datagrams."""

from __future__ import annotations

import heapq
import math
import re
import socket
import struct
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from rsi_emulator.krc import KrcCore
from rsi_emulator.krc_files import KrcFiles
from rsi_emulator.scenario import Fault

_IPOC = re.compile(rb"<IPOC>\s*([0-9]+)\s*</IPOC>")
# Kernel receive timestamps (Linux SO_TIMESTAMPNS = SCM_TIMESTAMPNS = 35): the reply's
# arrival time does not depend on when the loop gets round to reading it (e.g. after the
# plant's integration), so latencies are what a KRC would see.
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None


@dataclass(order=True)
class Timed:
    release: float
    seq: int
    kind: str = field(compare=False)  # "send" (from_krc) or "deliver" (to_krc)
    data: bytes = field(compare=False)
    emitted_at: float = field(compare=False, default=0.0)


class Channel:
    """One KRC's UDP path with the fault schedule applied in both directions."""

    def __init__(
        self,
        name: str,
        core: KrcCore,
        files: KrcFiles,
        faults: tuple[Fault, ...],
        rng: np.random.Generator,
        bind_host: str,
    ) -> None:
        self.name = name
        self.core = core
        self.dest = (files.ethernet.ip_number, files.ethernet.port)
        self.faults = [
            f for f in faults if f.kind in ("loss", "delay", "duplicate", "reorder", "silent")
        ]
        self.rng = rng
        self.bind_host = bind_host
        self.sock: socket.socket | None = None
        self.timers: list[Timed] = []
        self._seq = 0
        self._stash: dict[str, bytes | None] = {"from_krc": None, "to_krc": None}
        self.counts: dict[str, int] = {}
        self.sent_times: dict[int, float] = {}  # IPOC -> emulated send time (lockstep)

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
        try:
            self.sock.bind((self.bind_host, 0))
        except OSError:
            self.sock.bind(("", 0))
        self.sock.setblocking(False)
        self.kernel_stamps = False
        if _SO_TIMESTAMPNS is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
            except OSError:
                pass

    def recv(self, clock_offset_ns: int, t0_ns: int) -> tuple[bytes, float] | None:
        """One datagram and its arrival time (s, on the emulator's perf_counter scale), or None."""
        assert self.sock is not None
        try:
            if self.kernel_stamps:
                data, anc, _flags, _addr = self.sock.recvmsg(65536, 64)
                for level, kind, payload in anc:
                    if (
                        level == socket.SOL_SOCKET
                        and kind == _SO_TIMESTAMPNS
                        and len(payload) >= 16
                    ):
                        sec, nsec = struct.unpack("qq", payload[:16])
                        return data, (sec * 1_000_000_000 + nsec - clock_offset_ns - t0_ns) * 1e-9
                return data, (time.perf_counter_ns() - t0_ns) * 1e-9
            data = self.sock.recv(65536)
            return data, (time.perf_counter_ns() - t0_ns) * 1e-9
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            self._count("recv_error")
            return None

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _active(self, t: float, direction: str) -> list[Fault]:
        return [f for f in self.faults if f.active(t) and f.applies(self.name, direction)]

    def silent(self, t: float) -> bool:
        """The KRC sends nothing at ``t`` (a ``silent`` fault on its packets)."""
        return any(f.kind == "silent" for f in self._active(t, "from_krc"))

    def route(self, direction: str, data: bytes, t: float) -> list[tuple[float, bytes]]:
        """Faults applied to one datagram: (release time, datagram) pairs, possibly none."""
        faults = self._active(t, direction)
        release = t
        copies = 1
        for f in faults:
            if f.kind == "silent":
                self._count(f"silent_{direction}")
                return []
            if f.kind == "loss" and self.rng.random() < f.probability:
                self._count(f"loss_{direction}")
                return []
        for f in faults:
            if f.kind == "delay" and self.rng.random() < f.probability:
                release = max(release, t + f.delay_s)
                self._count(f"delay_{direction}")
            elif f.kind == "duplicate" and self.rng.random() < f.probability:
                copies = 2
                self._count(f"duplicate_{direction}")
        out = [(release, data)] * copies
        reorder = any(f.kind == "reorder" and self.rng.random() < f.probability for f in faults)
        stashed = self._stash[direction]
        if reorder and stashed is None:
            # Held back and released right after the next datagram of this direction.
            self._stash[direction] = data
            self._count(f"reorder_{direction}")
            return out[1:]
        if stashed is not None:
            self._stash[direction] = None
            out.append((release, stashed))
        return out

    def schedule(self, kind: str, items: list[tuple[float, bytes]], emitted_at: float) -> None:
        for release, data in items:
            self._seq += 1
            heapq.heappush(self.timers, Timed(release, self._seq, kind, data, emitted_at))

    def next_timer(self) -> float:
        return self.timers[0].release if self.timers else math.inf


def ipoc_of(data: bytes) -> int | None:
    m = _IPOC.search(data)
    return int(m.group(1)) if m else None
