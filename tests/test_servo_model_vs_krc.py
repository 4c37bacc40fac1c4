"""The service's servo model against the emulated KRC's drives, cycle by cycle.

The following-error check compares every AIPos with the model's prediction and allows the lag
the model explains plus 0.25 deg. A model one cycle off in time is 0.2 deg wrong at 16 deg/s,
which the allowance hides while an arm is far behind its command, but not once the model has
the arm catching up after a few lost cycles: a one-hour real-time soak faulted there (A2 0.274
deg from the model, allowed 0.258) with the KRC doing exactly what it had been sent.
"""

from __future__ import annotations

import math
import re

import numpy as np

from rsi_controller.control.servo import SUBSTEPS, ServoModel, ServoTracker
from rsi_emulator.krc import KrcCore, KrcSettings, ServoSettings
from rsi_emulator.krc_files import ContextLimits, Element, EthernetConfig, KrcFiles

CYCLE_S = 0.012
VMAX, AMAX = (2.0,) * 6, (6.0,) * 6
START = np.radians([0.0, -90.0, 90.0, 0.0, 45.0, 0.0])


def _krc(delay_cycles: int) -> KrcCore:
    send = tuple(Element(t) for t in ("DEF_RIst", "DEF_AIPos", "DEF_Delay"))
    receive = tuple(Element(f"AK.A{i}", "DOUBLE", str(i), 0) for i in range(1, 7))
    files = KrcFiles(
        EthernetConfig("127.0.0.1", 49152, "ImFree", False, send, receive),
        ContextLimits(1000, (-math.inf,) * 6, (math.inf,) * 6, (math.inf,) * 6),
    )
    servo = ServoSettings(
        delay_cycles=delay_cycles, lag_s=0.012, velocity_limit=VMAX, acceleration_limit=AMAX
    )
    settings = KrcSettings(name="m", ipoc_start=0, servo=servo)
    return KrcCore(settings, files, START, lambda q: (0.0,) * 6)


def _reply(ipoc: int, ak_deg: np.ndarray) -> bytes:
    attrs = " ".join(f'A{i + 1}="{v:.9f}"' for i, v in enumerate(ak_deg))
    return f'<Sen Type="ImFree"><AK {attrs}/><IPOC>{ipoc}</IPOC></Sen>'.encode()


def _run(delay_cycles: int) -> float:
    """A stroke at up to 16 deg/s with runs of 1-5 unanswered cycles; the model's worst miss."""
    krc = _krc(delay_cycles)
    model = ServoModel(CYCLE_S, delay_cycles, 0.012, velocity_limit=VMAX, acceleration_limit=AMAX)
    tracker = ServoTracker(model, START)
    setpoint = START.copy()  # what the service believes the KRC holds
    unanswered = {40, 41, 80, 81, 82, 83, 84, 130, 131, 132, 170, 171, 172, 173}
    worst = 0.0
    for k in range(220):
        packet = krc.begin_cycle(k * CYCLE_S)
        assert packet is not None
        if k > 0:
            # The service at this packet: the last cycle ended with the setpoint it answered
            # in force (an unanswered cycle of relative mode changes nothing).
            tracker.advance(setpoint)
            worst = max(worst, float(np.max(np.abs(tracker.q - krc.q_actual))))
        if k not in unanswered:
            ipoc = int(re.search(rb"<IPOC>(\d+)</IPOC>", packet).group(1))  # type: ignore[union-attr]
            speed = math.radians(16.0) * math.sin(math.pi * min(k, 200) / 200.0)
            step = np.array([speed, -speed, 0.5 * speed, 0.0, speed, -speed]) * CYCLE_S
            krc.on_datagram(_reply(ipoc, np.degrees(step)), k * CYCLE_S + 0.001)
            setpoint = setpoint + step
        for _ in range(SUBSTEPS):
            krc.servo_step(CYCLE_S / SUBSTEPS)
        assert krc.end_cycle().reply == ("late" if k in unanswered else "ok")
    return math.degrees(worst)


def test_the_servo_model_predicts_the_krc_drives_through_lost_cycles():
    for delay in (0, 1, 2):
        assert _run(delay) < 1e-6, f"servo_delay_cycles {delay}"
