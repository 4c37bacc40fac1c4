"""The Prometheus/OpenMetrics endpoint: the service's state for Grafana and alerting.

Nothing here runs on the reply path. ``update`` is called by the event loop with the periodic
summary (between packets, like the log line) and only copies the core's numbers into a fresh
dict, swapped in whole (tens of microseconds). The HTTP server (prometheus_client's, in its own
thread) builds the metric families from the last such capture and never touches the live core,
so a scrape cannot see a half-updated cycle nor take a lock the reply path needs. Reply
latencies go into the histogram from the link monitor's latency window (the samples up to the
captured count), bucketed with numpy at scrape time; the window holds 4096 replies (16 s at
4 ms), so a summary period longer than that leaves the overwritten ones out of the histogram.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
from prometheus_client import start_http_server
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector, CollectorRegistry

from rsi_controller.service.ahead import OUTCOMES as AHEAD_OUTCOMES
from rsi_controller.service.safety import State

if TYPE_CHECKING:
    from wsgiref.simple_server import WSGIServer

    from rsi_controller.service.core import ServiceCore
    from rsi_controller.service.link import LatencyWindow
    from rsi_controller.service.recorder import Recorder

#: Reply latency buckets (s): dense below 1 ms where a healthy service lives, then up to the
#: 12 ms cycle, where a reply is too late for the KRC.
LATENCY_BUCKETS_S = (
    50e-6,
    100e-6,
    200e-6,
    300e-6,
    500e-6,
    750e-6,
    1e-3,
    2e-3,
    4e-3,
    6e-3,
    8e-3,
    12e-3,
)

#: Link counters exported as ``rsi_link_<name>_total``: (attribute of LinkMonitor, help).
LINK_COUNTERS = (
    ("packets", "KRC datagrams taken as a new cycle"),
    ("replies", "replies sent to the KRC"),
    ("late", "replies later than the late threshold (half a cycle)"),
    ("invalid", "KRC datagrams that did not parse"),
    ("foreign", "datagrams from an address other than the KRC's"),
    ("skipped_stale", "older queued packets not answered after a stall"),
    ("duplicates", "datagrams repeating the IPOC just answered"),
    ("reordered", "datagrams older than one already answered"),
    ("gaps", "IPOC steps other than one cycle"),
    ("restarts", "RSI restarts seen (IPOC jumps)"),
)


class _Histogram:
    """Cumulative bucket counts of one link's reply latencies, fed from its sample ring."""

    def __init__(self, ring: LatencyWindow) -> None:
        self.ring = ring
        self.seen = ring.count  # this consumer's cursor (the summary has its own period start)
        self.counts = np.zeros(len(LATENCY_BUCKETS_S) + 1, dtype=np.int64)  # last: +Inf
        self.sum_s = 0.0
        self._edges_us = np.asarray(LATENCY_BUCKETS_S) * 1e6

    def catch_up(self, n: int) -> None:
        """Count the samples up to ``n`` (the ring's count when the loop captured it)."""
        samples = self.ring.since(self.seen, n)  # older ones were overwritten unseen
        if samples.size:
            # "le" buckets: a sample equal to an edge belongs to that bucket.
            self.counts += np.bincount(
                np.searchsorted(self._edges_us, samples, side="left"), minlength=self.counts.size
            )
            self.sum_s += float(samples.sum()) * 1e-6
        self.seen = max(self.seen, n)

    def buckets(self) -> list[tuple[str, float]]:
        cum = np.cumsum(self.counts)
        les = [f"{b:g}" for b in LATENCY_BUCKETS_S] + ["+Inf"]
        return [(le, float(c)) for le, c in zip(les, cum, strict=True)]


class MetricsExporter(Collector):
    """Serves the latest capture of a ``ServiceCore`` at ``http://host:port/metrics``."""

    def __init__(self, core: ServiceCore, recorder: Recorder | None = None) -> None:
        self.core = core
        self.recorder = recorder
        self.registry = CollectorRegistry(auto_describe=False)
        self._histograms = {
            name: _Histogram(ch.monitor.window) for name, ch in core.channels.items()
        }
        self._values: dict[str, Any] = {}
        self._collect_lock = threading.Lock()  # scrapes may run in parallel threads
        self.update_s = 0.0  # cost of the last capture, exported too
        self.updates = 0
        self._server: WSGIServer | None = None
        self._thread: threading.Thread | None = None
        self.registry.register(self)
        self.update()

    # --------------------------------------------------------------- serving

    def start(self, host: str, port: int) -> int:
        """Listen (port 0: any free one) and return the port."""
        self._server, self._thread = start_http_server(port, host, registry=self.registry)
        return int(self._server.server_port)

    @property
    def port(self) -> int | None:
        return None if self._server is None else int(self._server.server_port)

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._server = self._thread = None

    # --------------------------------------------------------------- capture (loop)

    def update(self) -> None:
        """Copy the numbers out of the core (from the loop, between packets; tens of us)."""
        t0 = time.perf_counter()
        core = self.core
        est = core.estimator
        view = est.estimate(core.krc_clock.now_s)
        diag = core.last_diag
        links = {
            name: (
                tuple(getattr(ch.monitor, attr) for attr, _ in LINK_COUNTERS),
                ch.monitor.up,
                ch.monitor.last_delay,
                ch.monitor.window.count,
                tuple(getattr(ch.ahead_counts, o) for o in AHEAD_OUTCOMES),
            )
            for name, ch in core.channels.items()
        }
        self._values = {
            "links": links,
            "state": core.safety.state,
            "camera_ok": core.camera_ok,
            "camera_age_s": view.age_s,
            "feedback_scale": core.feedback_scale,
            "frames": est.frames,
            "camera_invalid": core.camera_invalid,
            "rejected": est.rejected,
            "solver_status": None if diag is None else str(diag.status),
            "solve_s": 0.0 if diag is None else diag.solve_time_s,
            "unmet": 0.0 if diag is None else float(diag.unmet_norm),
            "unmet_rms": math.sqrt(core.unmet_sq_sum / max(core.unmet_n, 1)),
            "saturated": core.saturated_cycles,
            "fallback": core.fallback_cycles,
            "guard": core.guard_problems,
            "platform": (
                (
                    float(view.position[0]),
                    float(view.position[1]),
                    float(view.yaw),
                    float(view.velocity[0]),
                    float(view.velocity[1]),
                )
                if est.frames
                else None
            ),
            "task_t": core.task_t,
            "recorder": None
            if self.recorder is None
            else (self.recorder.rows, self.recorder.dropped),
            "update_s": self.update_s,
        }
        self.updates += 1
        self.update_s = time.perf_counter() - t0

    # --------------------------------------------------------------- families (HTTP thread)

    def collect(self) -> Iterator[Metric]:
        # Called by the HTTP thread: only the last capture, never the live core (the latency
        # ring is read up to the captured count only: those samples are written and final).
        with self._collect_lock:
            return iter(list(self._families(self._values)))

    def _families(self, v: dict[str, Any]) -> Iterator[Metric]:
        yield from self._link_families(v["links"])
        state = GaugeMetricFamily(
            "rsi_safety_state", "1 for the current state of the safety machine", labels=["state"]
        )
        for s in State:
            state.add_metric([s.value], 1.0 if v["state"] == s else 0.0)
        yield state
        yield _gauge("rsi_camera_healthy", "1 when the camera feedback may be used", v["camera_ok"])
        yield _gauge(
            "rsi_camera_age_seconds",
            "age of the newest camera frame on the KRC clock (+Inf before the first)",
            v["camera_age_s"],
        )
        yield _gauge(
            "rsi_camera_feedback_scale",
            "share of the feedback applied (ramps)",
            v["feedback_scale"],
        )
        yield _counter("rsi_camera_frames", "camera frames taken", v["frames"])
        yield _counter(
            "rsi_camera_invalid", "camera datagrams that did not parse", v["camera_invalid"]
        )
        yield _counter(
            "rsi_camera_rejected", "camera frames rejected by the estimator", v["rejected"]
        )
        status = GaugeMetricFamily(
            "rsi_solver_status", "1 for the status of the slave's last solve", labels=["status"]
        )
        if v["solver_status"] is not None:
            status.add_metric([v["solver_status"]], 1.0)
        yield status
        yield _gauge("rsi_solver_solve_seconds", "time of the slave's last solve", v["solve_s"])
        yield _gauge(
            "rsi_solver_unmet_momentum",
            "norm of the momentum the slave could not cancel last cycle (N s, N m s)",
            v["unmet"],
        )
        yield _gauge(
            "rsi_solver_unmet_momentum_rms",
            "RMS of the uncancelled momentum since start",
            v["unmet_rms"],
        )
        yield _counter(
            "rsi_solver_saturated_cycles", "cycles with momentum left unmet", v["saturated"]
        )
        yield _counter(
            "rsi_solver_fallback_cycles", "cycles on the decelerating fallback", v["fallback"]
        )
        yield _counter("rsi_guard_check_failures", "commands the guard had to correct", v["guard"])
        if v["platform"] is not None:
            x, y, yaw, vx, vy = v["platform"]
            yield _gauge(
                "rsi_platform_sway_meters",
                "horizontal distance of the platform from its rest position (camera estimate)",
                math.hypot(x, y),
            )
            yield _gauge("rsi_platform_yaw_radians", "platform yaw (camera estimate)", yaw)
            yield _gauge(
                "rsi_platform_speed_meters_per_second",
                "horizontal platform speed (camera estimate)",
                math.hypot(vx, vy),
            )
        yield _gauge("rsi_task_time_seconds", "time into the master task", v["task_t"])
        if v["recorder"] is not None:
            rows, dropped = v["recorder"]
            yield _counter("rsi_recorder_rows", "rows recorded", rows)
            yield _counter("rsi_recorder_dropped", "rows dropped (disk behind)", dropped)
        yield _gauge(
            "rsi_metrics_update_seconds", "loop time of the previous capture", v["update_s"]
        )

    def _link_families(self, links: dict[str, Any]) -> Iterator[Metric]:
        for i, (attr, text) in enumerate(LINK_COUNTERS):
            fam = CounterMetricFamily(f"rsi_link_{attr}", text, labels=["link"])
            for name, (counters, *_) in links.items():
                fam.add_metric([name], float(counters[i]))
            yield fam
        up = GaugeMetricFamily("rsi_link_up", "1 while the KRC streams", labels=["link"])
        delay = GaugeMetricFamily(
            "rsi_link_delay", "the KRC's Delay counter (late or lost replies)", labels=["link"]
        )
        hist = HistogramMetricFamily(
            "rsi_link_reply_latency_seconds", "receive to send of each reply", labels=["link"]
        )
        ahead = CounterMetricFamily(
            "rsi_compute_ahead",
            "packets answered with the command computed ahead (used), with the full path since "
            "it no longer held (missed) or since none was computed (absent)",
            labels=["link", "outcome"],
        )
        for name, (_, is_up, last_delay, n_latency, counts) in links.items():
            for outcome, n in zip(AHEAD_OUTCOMES, counts, strict=True):
                ahead.add_metric([name, outcome], float(n))
            up.add_metric([name], 1.0 if is_up else 0.0)
            if last_delay is not None:
                delay.add_metric([name], float(last_delay))
            h = self._histograms[name]
            h.catch_up(n_latency)
            hist.add_metric([name], h.buckets(), sum_value=h.sum_s)
        yield up
        yield delay
        yield hist
        yield ahead


def _gauge(name: str, text: str, value: float | bool) -> GaugeMetricFamily:
    return GaugeMetricFamily(name, text, value=float(value))


def _counter(name: str, text: str, value: float) -> CounterMetricFamily:
    return CounterMetricFamily(name, text, value=float(value))
