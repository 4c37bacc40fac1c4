"""The identifier's per-frame update runs after the reply, never on the reply path.

Two real service cores with identification on, driven alike (both KRCs, the tracker with a
frame every 7 cycles, sometimes just before a packet): one as the runtime drives it
(``after_reply`` once the replies are out), one without. Every regressor evaluation (the
identifier's per-frame work) is counted by where it ran.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from test_service_compute_ahead import drive

from rsi_controller.config import CellConfig, default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator
from rsi_controller.service.core import ServiceCore


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    base = load_cell(default_cell_path())
    ident = dataclasses.replace(base.controller.identification, enabled=True)
    return dataclasses.replace(
        base,
        controller=dataclasses.replace(base.controller, identification=ident),
        task=dataclasses.replace(base.task, rest_s=0.5),
    )


class Where:
    """Counts the identifier's regressor evaluations on and off the reply path."""

    def __init__(self, core: ServiceCore) -> None:
        ident = core.compensator.identifier
        assert ident is not None
        self.on_reply_path = 0
        self.off_reply_path = 0
        self._replying = False
        evaluate, reply = ident.regressor.evaluate, core.on_krc_datagram

        def counted_evaluate(*args: Any) -> Any:
            if self._replying:
                self.on_reply_path += 1
            else:
                self.off_reply_path += 1
            return evaluate(*args)

        def replying(*args: Any) -> Any:
            self._replying = True
            try:
                return reply(*args)
            finally:
                self._replying = False

        ident.regressor.evaluate = counted_evaluate  # type: ignore[method-assign]
        core.on_krc_datagram = replying  # type: ignore[method-assign]


def test_the_reply_path_does_no_identification_work(cell):
    cycles = 700  # 8.4 s: rest, then the strokes; 100 frames
    full_core, core = ServiceCore(cell), ServiceCore(cell)
    full_where, where = Where(full_core), Where(core)
    full = drive(full_core, cell, cycles, ahead=False, order="mixed")
    ahead = drive(core, cell, cycles, ahead=True, order="mixed")
    assert ahead == full  # byte for byte: where the update runs changes no command
    assert where.on_reply_path == 0
    assert where.off_reply_path >= 90  # every frame was taken, after its cycle's reply
    # Without after_reply the next step takes the frame first: the same work, on its reply path.
    assert full_where.on_reply_path == where.off_reply_path
    ident, full_ident = core.compensator.identifier, full_core.compensator.identifier
    assert ident is not None and full_ident is not None
    assert ident.used > 0 and ident.used == full_ident.used
    np.testing.assert_array_equal(ident.theta, full_ident.theta)
    assert core.channels["slave"].ahead_counts.used > 0.3 * cycles


class IdentifyFails(Compensator):
    """The real compensator whose deferred identification update raises (a bug, injected)."""

    def identify_deferred(self) -> bool:
        if self.identifier is not None and self.identifier.deferred:
            raise FloatingPointError("injected")
        return super().identify_deferred()


def test_a_failing_update_after_the_reply_faults_the_session(cell):
    """The update is committed state, not a guess: its failure is the compensator's, as it
    would be on the reply path (the session faults, the arms ramp down)."""
    core = ServiceCore(cell, compensator=IdentifyFails(cell))
    drive(core, cell, 60, ahead=True, order="master_first")
    assert core.safety.state.value == "fault"
    assert "identification: FloatingPointError: injected" in (core.safety.first_cause or "")
    assert core._compensator_failed
