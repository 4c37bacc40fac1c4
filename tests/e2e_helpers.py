"""Shared set-up for the end-to-end tests: a cell on free loopback ports and a short task."""

from __future__ import annotations

import socket
from pathlib import Path

import yaml

from rsi_controller.config import CellConfig, default_cell_path, load_cell

REPO = default_cell_path().parent.parent


def free_udp_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


#: A 5 s master stroke out and back, relative to the cell's master start pose (deg).
SHORT_STROKE_DEG = (0.0, 8.0, -10.0, 0.0, 8.0, 0.0)


def stroke_task(
    start_deg: list[float], stroke_deg: tuple[float, ...] = SHORT_STROKE_DEG, half_s: float = 2.5
) -> str:
    mid = [a + d for a, d in zip(start_deg, stroke_deg, strict=True)]
    fmt = lambda q: "[" + ", ".join(f"{float(a):.4f}" for a in q) + "]"  # noqa: E731
    return (
        "format: keyframes\nkeyframes:\n"
        f"  - {{t: 0.0, q_deg: {fmt(start_deg)}}}\n"
        f"  - {{t: {half_s}, q_deg: {fmt(mid)}}}\n"
        f"  - {{t: {2 * half_s}, q_deg: {fmt(start_deg)}}}\n"
    )


def write_cell(
    tmp: Path,
    rest_s: float = 1.0,
    task: str = "stroke",
    controller: dict[str, object] | None = None,
    safety: dict[str, object] | None = None,
    task_source: str = "stream",
    correction_mode: str = "relative",
    stroke_half_s: float = 2.5,
    realtime: dict[str, object] | None = None,
) -> CellConfig:
    """A copy of the default cell in ``tmp`` on free ports; ``task`` "stroke" (short) or "default"."""
    data = yaml.load(default_cell_path().read_text(), Loader=yaml.CSafeLoader)
    m, s, c = free_udp_ports(3)
    data["links"]["master"]["listen_port"] = m
    data["links"]["slave"]["listen_port"] = s
    data["camera"]["listen_port"] = c
    data["model"]["arm_file"] = str(REPO / "models" / "kr20_r1820_2_e.yaml")
    start = data["links"]["master"]["start_pose_deg"]
    if task == "stroke":
        task_file = tmp / "task.yaml"
        task_file.write_text(stroke_task(start, half_s=stroke_half_s))
        data["task"]["file"] = str(task_file)
    else:
        data["task"]["file"] = str(REPO / "krc_config" / data["task"]["file"])
    data["task"]["rest_s"] = rest_s
    for link in data["links"].values():
        link["correction_mode"] = correction_mode
        for field in link["receive"]:
            if field["tag"].startswith("AK."):
                field["holdon"] = 1 if correction_mode == "absolute" else 0
    data["task"]["source"] = task_source
    data["controller"].update(controller or {})
    # Link silence is judged on the wall clock; on a shared VM a lockstep emulator can pause for a
    # few hundred ms, so tests that do not test link loss allow ~1 s (link-loss tests pass 25).
    data["safety"].update({"link_silent_cycles": 80, **(safety or {})})
    data["service"]["realtime"].update(realtime or {})
    path = tmp / "cell.yaml"
    path.write_text(yaml.dump(data, Dumper=yaml.CSafeDumper, sort_keys=False))
    return load_cell(path)


def write_scenario(tmp: Path, text: str, name: str = "scenario.yaml") -> Path:
    path = tmp / name
    path.write_text(text)
    return path
