"""The emulated KRC against hand-written packets (docs/design.md section 3), sans-IO.

Nothing here is produced by the controller's codec: the expected datagrams and the replies
are written out by hand, so a misreading shared by both sides cannot pass.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from rsi_emulator.krc import (
    BROKE_OFF,
    LIMIT,
    RUNNING,
    STOPPED,
    KrcCore,
    KrcSettings,
    ServoSettings,
    kuka_abc,
)
from rsi_emulator.krc_files import (
    ContextLimits,
    Element,
    EthernetConfig,
    KrcFileError,
    KrcFiles,
    read_context,
    read_ethernet_config,
)
from rsi_emulator.wire import ReplyError, RobState, RobWriter, SenReader, dtrack_frame

REPO = Path(__file__).resolve().parent.parent
SEND = (
    Element("DEF_RIst"),
    Element("DEF_RSol"),
    Element("DEF_AIPos"),
    Element("DEF_ASPos"),
    Element("DEF_Delay"),
)
RECEIVE = (
    *tuple(Element(f"AK.A{i}", "DOUBLE", str(i), 0) for i in range(1, 7)),
    Element("Stop", "BOOL", "7", 0),
)
START = np.radians([0.0, -90.0, 90.0, 0.0, 45.0, 0.0])


def reply(
    ipoc: int, ak: tuple[float, ...] = (0.0,) * 6, stop: int = 0, sentype: str = "ImFree"
) -> bytes:
    attrs = " ".join(f'A{i + 1}="{v:.6f}"' for i, v in enumerate(ak))
    return (
        f'<Sen Type="{sentype}"><AK {attrs}/><Stop>{stop}</Stop><IPOC>{ipoc}</IPOC></Sen>'.encode()
    )


def files(
    timeout: int = 5,
    holdon: int = 0,
    lower: float = -math.inf,
    upper: float = math.inf,
    mon: float = math.inf,
) -> KrcFiles:
    receive = tuple(
        Element(e.tag, e.type, e.indx, holdon if e.tag.startswith("AK") else 0) for e in RECEIVE
    )
    eth = EthernetConfig("127.0.0.1", 49152, "ImFree", False, SEND, receive)
    ctx = ContextLimits(
        timeout_cycles=timeout,
        axiscorr_lower_deg=(lower,) * 6,
        axiscorr_upper_deg=(upper,) * 6,
        axiscorrmon_max_deg=(mon,) * 6,
    )
    return KrcFiles(eth, ctx)


def make_krc(mode: str = "relative", **kw: object) -> KrcCore:
    limits = kw.pop("limits", None)
    settings = KrcSettings(
        name="test",
        ipoc_start=4_000_000_000,
        correction_mode=mode,
        lower_limit=(-3.0,) * 6 if limits is None else limits[0],  # type: ignore[index]
        upper_limit=(3.0,) * 6 if limits is None else limits[1],
    )  # type: ignore[index]
    return KrcCore(settings, files(**kw), START, lambda q: (1.0, 0.0, 2.0, 0.0, 0.0, 0.0))  # type: ignore[arg-type]


def cycle(krc: KrcCore, answer: bytes | str | None = "ok", ak: tuple[float, ...] = (0.0,) * 6):
    packet = krc.begin_cycle(krc.cycle * krc.cycle_s)
    if packet is not None and answer is not None:
        ipoc = int(re.search(rb"<IPOC>(\d+)</IPOC>", packet).group(1))  # type: ignore[union-attr]
        data = reply(ipoc, ak) if answer == "ok" else answer
        krc.on_datagram(data, krc.time_s + 0.001)  # type: ignore[arg-type]
    return packet, krc.end_cycle()


# ---------------------------------------------------------------------------- the packet


def test_rob_packet_matches_hand_written_example() -> None:
    writer = RobWriter(SEND, decimals=4)
    state = RobState(
        ipoc=123456789012,
        cart_actual=(1.2, -0.5, 0.25, math.radians(90), 0.0, math.radians(-45)),
        cart_setpoint=(1.0, 0.0, 2.0, 0.0, 0.0, 0.0),
        axis_actual=np.radians([10, -90, 90, 0, 45, -180]),
        axis_setpoint=np.radians([0, -90, 90, 0, 45, 0]),
        delay=3,
    )
    expected = (
        '<Rob Type="KUKA">'
        '<RIst X="1200.0000" Y="-500.0000" Z="250.0000" A="90.0000" B="0.0000" C="-45.0000"/>'
        '<RSol X="1000.0000" Y="0.0000" Z="2000.0000" A="0.0000" B="0.0000" C="0.0000"/>'
        '<AIPos A1="10.0000" A2="-90.0000" A3="90.0000" A4="0.0000" A5="45.0000" A6="-180.0000"/>'
        '<ASPos A1="0.0000" A2="-90.0000" A3="90.0000" A4="0.0000" A5="45.0000" A6="0.0000"/>'
        '<Delay D="3"/>'
        "<IPOC>123456789012</IPOC></Rob>"
    )
    assert writer.build(state).decode() == expected


def test_packet_has_exactly_the_configured_elements_in_order_ipoc_last() -> None:
    send = (
        Element("DEF_AIPos"),
        Element("Digout.o1", "BOOL", "1"),
        Element("DEF_Delay"),
        Element("Digout.o2", "BOOL", "2"),
        Element("Tech"),
    )
    text = RobWriter(send).build(RobState(ipoc=7)).decode()
    names = re.findall(r"<([A-Za-z]+)[ >/]", text)
    assert names == ["Rob", "AIPos", "Digout", "Delay", "Tech", "IPOC"]
    assert '<Digout o1="0.0000" o2="0.0000"/>' in text
    assert text.endswith("<IPOC>7</IPOC></Rob>")


def test_negative_zero_is_written_as_zero() -> None:
    text = (
        RobWriter((Element("DEF_AIPos"),))
        .build(RobState(ipoc=1, axis_actual=(-1e-9,) * 6))
        .decode()
    )
    assert "-0.0000" not in text


def test_kuka_abc_is_zyx_euler() -> None:
    a, b, c = 0.3, -0.2, 0.1
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rx = np.array([[1, 0, 0], [0, math.cos(c), -math.sin(c)], [0, math.sin(c), math.cos(c)]])
    assert np.allclose(kuka_abc(rz @ ry @ rx), (a, b, c))


# ---------------------------------------------------------------------------- the reply


@pytest.mark.parametrize(
    "data, why",
    [
        (
            b'<Sen Type="ImFree"><AK A1="0.1" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            None,
        ),
        (
            b'<Sen TYPE="ImFree"><Stop>0</Stop><AK A6="0" A5="0" A4="0" A3="0" A2="0" A1="-.5"/>\n <Extra x="1"/><IPOC> 5 </IPOC></Sen>',
            None,
        ),
        (
            b'<Rob Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Rob>',
            "root",
        ),
        (
            b'<Sen Type="Other"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "SENTYPE",
        ),
        (
            b'<Sen><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "SENTYPE",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "AK.A6",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>5</IPOC></Sen>',
            "Stop",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="1e-3" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "plain decimal",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="nan" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "plain decimal",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="inf" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "plain decimal",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="0x1" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "plain decimal",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "plain decimal",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>2</Stop><IPOC>5</IPOC></Sen>',
            "BOOL",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop></Sen>',
            "IPOC missing",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5.0</IPOC></Sen>',
            "integer",
        ),
        (
            b'<Sen Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><Stop>0</Stop><IPOC>5</IPOC>',
            "well-formed",
        ),
        (b'<!DOCTYPE x [<!ENTITY a "1">]><Sen Type="ImFree"><IPOC>5</IPOC></Sen>', "DOCTYPE"),
        (
            b'<Sen Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><AK A1="1"/><Stop>0</Stop><IPOC>5</IPOC></Sen>',
            "twice",
        ),
        (b"\xff\xfe garbage", "well-formed"),
    ],
)
def test_reply_checks(data: bytes, why: str | None) -> None:
    reader = SenReader(RECEIVE, "ImFree")
    if why is None:
        r = reader.parse(data)
        assert r.ipoc == 5 and set(r.values) == {e.tag for e in RECEIVE}
        return
    with pytest.raises(ReplyError) as exc:
        reader.parse(data)
    assert why in exc.value.reason


# ---------------------------------------------------------------------------- the session


def test_ipoc_steps_by_the_cycle_and_delay_reports_late_cycles() -> None:
    krc = make_krc()
    first, _ = cycle(krc)
    second, _ = cycle(krc, answer=None)
    third, _ = cycle(krc)
    ipocs = [int(re.search(rb"<IPOC>(\d+)", p).group(1)) for p in (first, second, third)]  # type: ignore[union-attr]
    assert ipocs == [4_000_000_000, 4_000_000_012, 4_000_000_024]
    assert b'<Delay D="0"/>' in second and b'<Delay D="1"/>' in third


@pytest.mark.parametrize("fault", [None, b"<Sen/>", "wrong_ipoc"])
def test_break_off_after_exactly_timeout_late_or_invalid_cycles(fault: object) -> None:
    krc = make_krc(timeout=5)
    cycle(krc)
    for i in range(5):
        assert krc.state == RUNNING, f"broke off early, after {i}"
        packet = krc.begin_cycle(krc.cycle * 0.012)
        assert packet is not None
        ipoc = int(re.search(rb"<IPOC>(\d+)", packet).group(1))  # type: ignore[union-attr]
        if fault == "wrong_ipoc":
            krc.on_datagram(reply(ipoc + 1), krc.time_s)
        elif fault is not None:
            krc.on_datagram(fault, krc.time_s)  # type: ignore[arg-type]
        rec = krc.end_cycle()
        assert rec.reply == ("late" if fault is None else "invalid")
    assert krc.state == BROKE_OFF
    assert "KSS29002" in krc.end_reason
    assert ("RSITimeout" if fault is None else "RSIBad") in krc.end_reason
    assert krc.begin_cycle(1.0) is None, "a broken-off KRC must stop sending"
    assert krc.summary()["broke_off"] is True


def test_a_good_reply_resets_the_consecutive_count() -> None:
    krc = make_krc(timeout=3)
    krc.settings = dataclasses.replace(krc.settings, timeout_counting="consecutive")
    for _ in range(10):
        cycle(krc, answer=None)
        cycle(krc, answer=None)
        cycle(krc)
    assert krc.state == RUNNING and krc.delay_count == 20


def test_by_default_late_cycles_count_in_total_and_trip_on_reaching_timeout() -> None:
    # The worse reading of Timeout: good replies in between do not reset the count.
    krc = make_krc(timeout=3)
    for _ in range(2):
        cycle(krc, answer=None)
        cycle(krc)
    assert krc.state == RUNNING and krc.delay_count == 2
    cycle(krc, answer=None)
    assert krc.state == BROKE_OFF and "3 late/invalid cycles reached Timeout 3" in krc.end_reason


def test_stale_reply_to_an_older_packet_is_late_not_applied() -> None:
    krc = make_krc()
    p1 = krc.begin_cycle(0.0)
    krc.end_cycle()  # no reply in time
    krc.begin_cycle(0.012)
    old = int(re.search(rb"<IPOC>(\d+)", p1).group(1))  # type: ignore[arg-type, union-attr]
    assert krc.on_datagram(reply(old, (1.0,) * 6), 0.013) == "stale"
    rec = krc.end_cycle()
    assert rec.reply == "late" and np.allclose(krc.total_correction, 0.0)


def test_second_reply_to_the_same_packet_is_counted_and_ignored() -> None:
    krc = make_krc()
    packet = krc.begin_cycle(0.0)
    ipoc = int(re.search(rb"<IPOC>(\d+)", packet).group(1))  # type: ignore[arg-type, union-attr]
    assert krc.on_datagram(reply(ipoc, (0.5,) * 6), 0.001) == "ok"
    assert krc.on_datagram(reply(ipoc, (9.0,) * 6), 0.002) == "duplicate"
    krc.end_cycle()
    assert np.allclose(np.degrees(krc.total_correction), 0.5)


def test_holdon_relative_late_cycle_adds_no_increment() -> None:
    krc = make_krc("relative", holdon=0)
    cycle(krc, ak=(0.1,) * 6)
    cycle(krc, answer=None)
    cycle(krc, ak=(0.1,) * 6)
    assert np.allclose(np.degrees(krc.total_correction), 0.2)


def test_holdon_absolute_late_cycle_keeps_the_offset() -> None:
    krc = make_krc("absolute", holdon=1)
    cycle(krc, ak=(0.0,) * 6)
    cycle(krc, ak=(0.7,) * 6)
    _, rec = cycle(krc, answer=None)
    assert np.allclose(rec.correction_received_deg, 0.7)
    assert np.allclose(np.degrees(krc.total_correction), 0.7)
    _, rec = cycle(krc, ak=(0.2,) * 6)
    assert np.allclose(np.degrees(krc.total_correction), 0.2)


def test_holdon_zero_in_absolute_mode_drops_the_offset_on_a_late_cycle() -> None:
    # Why the cell insists on HOLDON=1 for absolute mode: with 0 a late cycle jumps back.
    krc = make_krc("absolute", holdon=0)
    cycle(krc, ak=(0.7,) * 6)
    cycle(krc, answer=None)
    assert np.allclose(krc.total_correction, 0.0)


def test_axiscorr_caps_the_total_relative_correction() -> None:
    krc = make_krc("relative", lower=-1.0, upper=2.0)
    for _ in range(30):
        cycle(krc, ak=(0.1,) * 6)
    assert np.allclose(np.degrees(krc.total_correction), 2.0)
    for _ in range(50):
        cycle(krc, ak=(-0.1,) * 6)
    assert np.allclose(np.degrees(krc.total_correction), -1.0)
    assert krc.state == RUNNING


def test_axiscorr_caps_the_absolute_correction() -> None:
    krc = make_krc("absolute", holdon=1, lower=-1.0, upper=2.0)
    cycle(krc, ak=(5.0, -5.0, 1.5, 0.0, 0.0, 0.0))
    assert np.allclose(np.degrees(krc.total_correction), (2.0, -1.0, 1.5, 0.0, 0.0, 0.0))


def test_axiscorrmon_breaks_off_past_max() -> None:
    krc = make_krc("absolute", holdon=1, mon=3.0)
    cycle(krc, ak=(2.9,) * 6)
    assert krc.state == RUNNING
    cycle(krc, ak=(0.0, 0.0, 3.1, 0.0, 0.0, 0.0))
    assert krc.state == BROKE_OFF and "AXISCORRMON" in krc.end_reason and "A3" in krc.end_reason


def test_software_limit_switch_stops_the_robot() -> None:
    lower = tuple(START - 0.05)
    upper = tuple(START + 0.05)
    krc = make_krc("relative", limits=(lower, upper))
    for _ in range(40):
        cycle(krc, ak=(0.0, 0.0, 0.0, 0.0, 0.0, 0.2))
        if krc.state != RUNNING:
            break
    assert krc.state == LIMIT and "+A6" in krc.end_reason
    assert krc.total_correction[5] <= 0.05
    for _ in range(200):
        krc.servo_step(0.001)
    assert np.allclose(krc.qd_actual, 0.0), "the robot must come to rest"


def test_stop_ends_the_session_cleanly() -> None:
    krc = make_krc()
    packet = krc.begin_cycle(0.0)
    ipoc = int(re.search(rb"<IPOC>(\d+)", packet).group(1))  # type: ignore[arg-type, union-attr]
    krc.on_datagram(reply(ipoc, stop=1), 0.001)
    krc.end_cycle()
    assert krc.state == STOPPED and not krc.summary()["broke_off"]
    assert krc.begin_cycle(0.012) is None


def test_servo_follows_with_delay_lag_and_limits() -> None:
    settings = KrcSettings(
        name="s",
        ipoc_start=0,
        servo=ServoSettings(
            delay_cycles=2, lag_s=0.012, velocity_limit=(1.0,) * 6, acceleration_limit=(5.0,) * 6
        ),
    )
    krc = KrcCore(settings, files(timeout=1000), START, lambda q: (0.0,) * 6)
    moved_at = None
    peak_v = peak_a = 0.0
    for k in range(300):
        cycle(krc, ak=(0.5, 0, 0, 0, 0, 0))  # 0.5 deg per 12 ms = 0.73 rad/s
        for _ in range(12):
            _, qd, qdd = krc.servo_step(0.001)
            peak_v, peak_a = max(peak_v, abs(qd[0])), max(peak_a, abs(qdd[0]))
        if moved_at is None and abs(krc.q_actual[0] - START[0]) > 1e-9:
            moved_at = k
    assert moved_at == 2, "two whole cycles of delay before the drives move"
    assert peak_v <= 1.0 + 1e-9 and peak_a <= 5.0 + 1e-9
    lag = np.degrees(krc.setpoint()[0] - krc.q_actual[0])
    # On a ramp, at a cycle's end: the delay (2 cycles; the fine interpolation reaches the
    # delayed setpoint exactly then) plus the first-order lag (12 ms) of the ramp's rate.
    expected = 0.5 * 2 + 0.5 / 0.012 * 0.012
    assert lag == pytest.approx(expected, rel=0.05)


def _array_drive_step(krc: KrcCore, dt: float, q0, qd0, elapsed: float):  # type: ignore[no-untyped-def]
    """The drives' step written with arrays: the definition the plain-float loop reproduces."""
    servo = krc.settings.servo
    vmax, amax = np.array(servo.velocity_limit), np.array(servo.acceleration_limit)
    if krc._halted:
        qdd = np.minimum(np.maximum(-qd0 / dt, -amax), amax)
    else:
        elapsed += dt
        frac = min(1.0, elapsed / krc.cycle_s)
        older = krc._setpoints[-2 - servo.delay_cycles]
        newer = krc._setpoints[-1 - servo.delay_cycles]
        target = older + (newer - older) * frac
        v_target = np.minimum(np.maximum((target - q0) * (1.0 / (servo.lag_s + dt)), -vmax), vmax)
        qdd = np.minimum(np.maximum((v_target - qd0) * (1.0 / dt), -amax), amax)
    qd1 = np.minimum(np.maximum(qd0 + qdd * dt, -vmax), vmax)
    qdd = (qd1 - qd0) * (1.0 / dt)
    return q0 + qd0 * dt + (0.5 * dt * dt) * qdd, qd1, qdd, elapsed


@pytest.mark.parametrize("steps", [1, 2, 6])
def test_the_drives_step_as_their_array_form_bit_for_bit(steps: int) -> None:
    settings = KrcSettings(
        name="s",
        ipoc_start=0,
        servo=ServoSettings(
            delay_cycles=1, lag_s=0.012, velocity_limit=(1.0,) * 6, acceleration_limit=(5.0,) * 6
        ),
    )
    krc = KrcCore(settings, files(timeout=1000), START, lambda q: (0.0,) * 6)
    rng = np.random.default_rng(steps)
    dt = krc.cycle_s / (2 * steps)
    for k in range(120):
        big = k % 30 == 10  # now and then a step the limits cut
        cycle(krc, ak=tuple(rng.normal(0, 2.0 if big else 0.05, 6)))
        if k == 100:
            krc._halted = True  # the ramp stop of a break-off
        for _ in range(2):
            q, qd, elapsed = krc.q_actual.copy(), krc.qd_actual.copy(), krc._cycle_elapsed
            for _ in range(steps):
                q, qd, qdd, elapsed = _array_drive_step(krc, dt, q, qd, elapsed)
            q_start, qd_start = krc.q_actual.copy(), krc.qd_actual.copy()
            q0, qd0, mean_qdd = krc.servo_advance(dt, steps)
            assert np.array_equal(q0, q_start) and np.array_equal(qd0, qd_start)
            assert np.array_equal(krc.q_actual, q) and np.array_equal(krc.qd_actual, qd)
            want = qdd if steps == 1 else (qd - qd_start) * (1.0 / (steps * dt))
            assert np.array_equal(mean_qdd, want)
            assert krc._cycle_elapsed == elapsed


# ---------------------------------------------------------------------------- deployed files


def test_reads_the_deployed_files() -> None:
    eth = read_ethernet_config(REPO / "krc_config/master/rsi_master_ethernet.xml")
    assert eth.sentype == "ImFree" and eth.port == 49152 and not eth.only_send
    assert [e.tag for e in eth.send][:5] == [
        "DEF_RIst",
        "DEF_RSol",
        "DEF_AIPos",
        "DEF_ASPos",
        "DEF_Delay",
    ]
    assert [e.tag for e in eth.receive][-1] == "Stop"
    ctx = read_context(REPO / "krc_config/master/rsi_master.rsi.xml", 1, 1)
    assert ctx.timeout_cycles == 100 and ctx.has_stop
    assert all(
        lo < 0 < hi for lo, hi in zip(ctx.axiscorr_lower_deg, ctx.axiscorr_upper_deg, strict=True)
    )
    assert all(
        m > hi for m, hi in zip(ctx.axiscorrmon_max_deg, ctx.axiscorr_upper_deg, strict=True)
    )


def test_bad_ethernet_config_is_a_typed_error(tmp_path: Path) -> None:
    bad = tmp_path / "x.xml"
    bad.write_text("<ROOT><CONFIG><IP_NUMBER>1.2.3.4</IPNUMBER></CONFIG></ROOT>")
    with pytest.raises(KrcFileError, match="well-formed"):
        read_ethernet_config(bad)
    bad.write_text(
        "<ROOT><CONFIG><IP_NUMBER>1.2.3.4</IP_NUMBER><PORT>x</PORT>"
        "<SENTYPE>A</SENTYPE></CONFIG></ROOT>"
    )
    with pytest.raises(KrcFileError, match="PORT"):
        read_ethernet_config(bad)


def test_dtrack_frame_layout() -> None:
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    text = dtrack_frame(42, 3600.5, 1, 1.0, (0.1, -0.2, 0.003), rot).decode()
    lines = text.split("\r\n")
    assert lines[0] == "fr 42" and lines[1] == "ts 3600.500000" and text.endswith("\r\n")
    m = re.fullmatch(r"6d 1 \[1 1\.000\]\[([^\]]+)\]\[([^\]]+)\]", lines[2])
    assert m is not None
    assert [float(x) for x in m.group(1).split()] == [100.0, -200.0, 3.0]
    b = [float(x) for x in m.group(2).split()]
    assert all(rot[i][j] == b[i + 3 * j] for i in range(3) for j in range(3))  # column-major


def test_rsi2_first_packet_holds_only_the_ipoc() -> None:
    settings = KrcSettings(name="t", ipoc_start=96, first_packet_ipoc_only=True)
    krc = KrcCore(settings, files(), START, lambda q: (0.0,) * 6)
    assert krc.begin_cycle(0.0) == b'<Rob Type="KUKA"><IPOC>96</IPOC></Rob>'
    krc.on_datagram(reply(96), 0.001)
    assert krc.end_cycle().reply == "ok"
    assert b"<AIPos" in krc.begin_cycle(0.012)  # type: ignore[operator]


def test_onlysend_expects_no_replies() -> None:
    base = files(timeout=2)
    only = KrcFiles(dataclasses.replace(base.ethernet, only_send=True), base.context)
    krc = KrcCore(KrcSettings(name="t", ipoc_start=0), only, START, lambda q: (0.0,) * 6)
    for _ in range(10):
        krc.begin_cycle(krc.cycle * 0.012)
        assert krc.end_cycle().reply == "none"
    assert krc.state == RUNNING and krc.delay_count == 0 and krc.packets == 10
