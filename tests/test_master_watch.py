"""The master's braking after a link loss, as the slave compensates it (service/master_watch.py)."""

from __future__ import annotations

import numpy as np

from rsi_controller.control.servo import ServoModel, ServoTracker
from rsi_controller.service.master_watch import MasterWatch

CYCLE_S = 0.012


def _watch_and_tracker() -> tuple[MasterWatch, ServoTracker, np.ndarray]:
    model = ServoModel(CYCLE_S, 1, 0.012, velocity_limit=(3.0,) * 6, acceleration_limit=(10.0,) * 6)
    tracker = ServoTracker(model, np.zeros(6))
    setpoint = np.zeros(6)
    for k in range(20):  # the master moving at 0.5 rad/s on A1 until its packets stop
        setpoint = np.array([0.5 * CYCLE_S * (k + 1), 0, 0, 0, 0, 0])
        tracker.advance(setpoint)
    watch = MasterWatch()
    watch.on_packet("master")
    return watch, tracker, setpoint


def _state(watch: MasterWatch, tracker: ServoTracker, setpoint: np.ndarray):
    return watch.state(setpoint, np.zeros(6), setpoint, tracker, CYCLE_S, 0.0, np.full(6, 10.0))


def test_the_braking_model_advances_once_per_slave_cycle_however_often_it_is_asked():
    once, tracker, setpoint = _watch_and_tracker()
    thrice, _, _ = _watch_and_tracker()
    for _ in range(8):  # slave cycles without a master packet
        once.on_packet("slave")
        thrice.on_packet("slave")
        q1, qd1 = _state(once, tracker, setpoint)
        for _ in range(3):  # the slave's step asks up to three times in one cycle
            q3, qd3 = _state(thrice, tracker, setpoint)
        np.testing.assert_array_equal(q1, q3)
        np.testing.assert_array_equal(qd1, qd3)
    # And the braking is still under way (the comparison is not between two arms at rest).
    assert np.abs(qd1).max() > 1e-3


STEP_MS = 12
MASTER0, SLAVE0 = 7_000_004, 3_000_000  # the two KRCs' IPOC clocks, unrelated


def _streaming_watch(master_first: list[bool]) -> tuple[MasterWatch, int]:
    """A watch that has seen the two streams for 40 cycles, the master's packet before the
    slave's in the cycles ``master_first`` says (repeated); returns it and the next cycle."""
    watch = MasterWatch()
    for k in range(40):
        order = ["master", "slave"] if master_first[k % len(master_first)] else ["slave", "master"]
        for role in order:
            watch.on_packet(role, (MASTER0 if role == "master" else SLAVE0) + k * STEP_MS)
        assert watch.master_streaming
    return watch, 40


def test_a_lost_master_packet_is_noticed_at_the_first_slave_packet_after_it_was_due():
    # The master's packet always comes first (the two KRCs' cycles apart by more than jitter):
    # the first slave packet without it finds it overdue. Counting slave packets took three.
    watch, k = _streaming_watch([True])
    watch.on_packet("slave", SLAVE0 + k * STEP_MS)
    assert not watch.master_streaming
    assert watch._missed == 1, "the braking starts at the last measured cycle"


def test_in_phase_streams_jitter_is_no_loss_and_a_wait_in_vain_is():
    # In phase, the master's packet comes just before or just after the slave's: that is
    # no missing packet ...
    watch, k = _streaming_watch([True, False, False, True])
    for j in range(k, k + 8):
        for role in ["slave", "master"] if j % 2 else ["master", "slave"]:
            watch.on_packet(role, (MASTER0 if role == "master" else SLAVE0) + j * STEP_MS)
            assert watch.master_streaming
    k += 8
    # ... but the shell, told the master's packet is due, waits for it; in vain, it is missing
    # at this very slave packet.
    assert watch.master_due()
    watch.waited_for_master = True
    watch.on_packet("slave", SLAVE0 + k * STEP_MS)
    assert not watch.master_streaming and watch._missed == 1
    # Without the wait the next slave packet finds it overdue, and two master cycles missed.
    watch, k = _streaming_watch([True, False])
    watch.on_packet("slave", SLAVE0 + k * STEP_MS)
    assert watch.master_streaming
    watch.on_packet("slave", SLAVE0 + (k + 1) * STEP_MS)
    assert not watch.master_streaming and watch._missed == 2


def test_a_late_master_packet_is_learnt_as_jitter():
    watch, k = _streaming_watch([True])
    watch.on_packet("slave", SLAVE0 + k * STEP_MS)
    assert not watch.master_streaming  # a cycle late: taken as missing for that cycle ...
    watch.on_packet("master", MASTER0 + k * STEP_MS)  # ... it came after all
    assert not watch._missing
    for j in range(k + 1, k + 4):  # the same lateness again is jitter now
        watch.on_packet("slave", SLAVE0 + j * STEP_MS)
        assert not watch._missing
        watch.on_packet("master", MASTER0 + j * STEP_MS)


def test_what_the_slave_compensated_before_the_loss_was_noticed_is_paid_back():
    model = ServoModel(CYCLE_S, 1, 0.012, velocity_limit=(3.0,) * 6, acceleration_limit=(10.0,) * 6)
    speed = 0.5
    watch, tracker, setpoint = MasterWatch(), ServoTracker(model, np.zeros(6)), np.zeros(6)
    moving = np.array([speed, 0, 0, 0, 0, 0])

    def state():
        return watch.state(setpoint, moving, setpoint, tracker, CYCLE_S, 0.0, np.full(6, 10.0))

    for k in range(40):  # in phase, the master's packet second every other cycle
        order = ["master", "slave"] if k % 2 else ["slave", "master"]
        for role in order:
            if role == "master":
                tracker.advance(setpoint)
                setpoint = np.array([speed * CYCLE_S * (k + 1), 0, 0, 0, 0, 0])
            watch.on_packet(role, (MASTER0 if role == "master" else SLAVE0) + k * STEP_MS)
            if role == "slave":
                state()
    # What the slave's compensation added up to: the master's packet of cycle 39 came before
    # the slave's, so through cycle 39 it is the master's commanded position.
    compensated = setpoint.copy()
    # The master's packets stop after cycle 39. Slave packet 40 does
    # not know yet (in phase, the master's may still come) and compensates a moving master.
    watch.on_packet("slave", SLAVE0 + 40 * STEP_MS)
    _, qd = state()
    assert watch.master_streaming and qd[0] == speed
    compensated += qd * CYCLE_S
    for k in range(41, 200):
        watch.on_packet("slave", SLAVE0 + k * STEP_MS)
        _, qd = state()
        compensated += qd * CYCLE_S
    assert not np.any(qd), "the braking came to rest and the debt is settled"
    # The compensation added up to the held setpoint plus the braking model's own travel:
    # the cycle compensated as motion was paid back (it had been a cycle's travel too far).
    np.testing.assert_allclose(compensated, setpoint + watch._braked_travel, atol=1e-6)
    assert 0 < watch._braked_travel[0] < speed * CYCLE_S * 3
