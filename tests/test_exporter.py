"""The Prometheus endpoint, scraped over HTTP while a lockstep run is going."""

from __future__ import annotations

import socket
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml
from e2e_helpers import write_cell
from prometheus_client.parser import text_string_to_metric_families

from rsi_controller.config import CellConfig, load_cell
from rsi_controller.service.core import ServiceCore
from rsi_controller.service.exporter import LATENCY_BUCKETS_S, MetricsExporter
from rsi_controller.service.runtime import Service
from rsi_controller.service.session import RunResult, RunSpec, run_session


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def with_metrics(cell: CellConfig, port: int, summary_period_s: float = 0.2) -> CellConfig:
    data = yaml.safe_load(cell.source.read_text())
    data["service"]["metrics"] = {"host": "127.0.0.1", "port": port}
    data["service"]["summary_period_s"] = summary_period_s
    cell.source.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_cell(cell.source)


def scrape(port: int) -> dict[str, dict[tuple[tuple[str, str], ...], float]]:
    """{sample name: {labels: value}} of one scrape."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as resp:
        text = resp.read().decode()
    out: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out.setdefault(s.name, {})[tuple(sorted(s.labels.items()))] = s.value
    return out


def link(sample: dict, name: str, **extra: str) -> float:
    return sample[tuple(sorted({"link": name, **extra}.items()))]


def test_metrics_scraped_during_a_lockstep_run(tmp_path: Path):
    port = free_tcp_port()
    cell = with_metrics(write_cell(tmp_path), port)
    result: list[RunResult] = []
    errors: list[BaseException] = []

    def go() -> None:
        try:
            result.append(
                run_session(RunSpec(name="m", cell=cell, out_dir=tmp_path / "out", duration_s=6.0))
            )
        except BaseException as exc:
            errors.append(exc)

    runner = threading.Thread(target=go)
    runner.start()
    scrapes = []
    try:
        while runner.is_alive():
            try:
                s = scrape(port)
            except OSError:  # not listening yet, or already closed
                time.sleep(0.05)
                continue
            scrapes.append(s)
            time.sleep(0.1)
    finally:
        runner.join(timeout=120)
    assert not errors, errors
    running = [s for s in scrapes if s["rsi_safety_state"][(("state", "running"),)] == 1.0]
    assert len(running) >= 2, f"{len(scrapes)} scrapes, {len(running)} while running"
    first, last = running[0], running[-1]
    for name in ("master", "slave"):
        assert link(last["rsi_link_packets_total"], name) > link(
            first["rsi_link_packets_total"], name
        )
        assert link(last["rsi_link_up"], name) == 1.0
        assert link(last["rsi_link_invalid_total"], name) == 0.0
        assert link(last["rsi_link_foreign_total"], name) == 0.0
        # Every reply is in the histogram, and only replies.
        replies = link(last["rsi_link_replies_total"], name)
        assert replies > 0
        assert link(last["rsi_link_reply_latency_seconds_count"], name) == replies
        assert link(last["rsi_link_reply_latency_seconds_bucket"], name, le="+Inf") == replies
        # In seconds: a unit slip (us or ms) would put the mean reply far above a second.
        mean_s = link(last["rsi_link_reply_latency_seconds_sum"], name) / replies
        assert 0 < mean_s < 1.0
        assert link(last["rsi_link_delay"], name) >= 0
        # Through the runtime, the commands computed ahead answer the packets of the run.
        outcomes = {o: link(last["rsi_compute_ahead_total"], name, outcome=o)
                    for o in ("used", "missed", "absent")}  # fmt: skip
        # (How many depends on the machine's load: behind, none is computed.)
        assert outcomes["used"] > 0, outcomes
        assert sum(outcomes.values()) <= replies
    assert last["rsi_camera_healthy"][()] == 1.0
    assert 0 <= last["rsi_camera_age_seconds"][()] < cell.camera.stale_after_s
    assert last["rsi_camera_frames_total"][()] > 0
    assert sum(last["rsi_solver_status"].values()) == 1.0
    assert last["rsi_task_time_seconds"][()] > first["rsi_task_time_seconds"][()]
    assert 0 <= last["rsi_platform_sway_meters"][()] < 0.05
    assert abs(last["rsi_platform_yaw_radians"][()]) < 0.05
    assert last["rsi_recorder_rows_total"][()] > 0
    # After the run the controller's own summary counted at least what the endpoint showed.
    final = result[0].controller["links"]
    for name in ("master", "slave"):
        assert final[name]["packets"] >= link(last["rsi_link_packets_total"], name)


def test_histogram_buckets_follow_the_latencies(tmp_path: Path):
    cell = write_cell(tmp_path)
    core = ServiceCore(cell)
    exporter = MetricsExporter(core)
    latencies_s = [40e-6, 100e-6, 150e-6, 900e-6, 5e-3, 20e-3]
    for lat in latencies_s:
        core.channels["slave"].monitor.on_reply(lat)
    exporter.update()
    fams = {f.name: f for f in exporter.collect()}
    samples = {
        s.labels["le"]: s.value
        for s in fams["rsi_link_reply_latency_seconds"].samples
        if s.name.endswith("_bucket") and s.labels["link"] == "slave"
    }
    expected = np.searchsorted(np.asarray(LATENCY_BUCKETS_S), latencies_s, side="left")
    for i, le in enumerate(LATENCY_BUCKETS_S):
        assert samples[f"{le:g}"] == float(np.sum(expected <= i))
    assert samples["+Inf"] == len(latencies_s)
    # Only new samples are added by the next update.
    core.channels["slave"].monitor.on_reply(60e-6)
    exporter.update()
    fams = {f.name: f for f in exporter.collect()}
    inf = [
        s.value
        for s in fams["rsi_link_reply_latency_seconds"].samples
        if s.name.endswith("_bucket") and s.labels == {"link": "slave", "le": "+Inf"}
    ]
    assert inf == [len(latencies_s) + 1]


def test_metrics_port_in_use_is_a_clear_error(tmp_path: Path):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        cell = with_metrics(write_cell(tmp_path), busy.getsockname()[1])
        svc = Service(cell)
        try:
            with pytest.raises(OSError, match=r"cannot serve metrics on 127\.0\.0\.1"):
                svc.open()
        finally:
            svc.close()


def test_no_metrics_section_no_endpoint(tmp_path: Path):
    cell = write_cell(tmp_path)
    assert cell.service.metrics is None
    assert Service(cell).exporter is None


def test_the_grafana_dashboard_asks_only_for_metrics_the_endpoint_serves(tmp_path: Path):
    import json
    import re

    from e2e_helpers import REPO

    dashboard = json.loads((REPO / "deploy" / "grafana-dashboard.json").read_text())
    exprs = [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]
    assert len(exprs) >= 20
    asked = {m for e in exprs for m in re.findall(r"\brsi_[a-z_]+", e)}
    core = ServiceCore(write_cell(tmp_path))
    core.estimator.frames = 1  # so the platform gauges are served too
    from rsi_controller.service.recorder import Recorder

    rec = Recorder(tmp_path / "r.controller.parquet")
    try:
        exporter = MetricsExporter(core, rec)
        exporter.update()
        families = list(exporter.collect())
        # Sample names (with _total, _bucket ...), and the families that have no sample before
        # the first packet (Delay, solver status).
        served = {s.name for f in families for s in f.samples} | {f.name for f in families}
    finally:
        rec.close()
    assert asked <= served, sorted(asked - served)
    # Every panel queries the job variable, so two services on one Prometheus stay apart.
    assert all('job=~"$job"' in e for e in exprs)
