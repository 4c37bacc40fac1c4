"""Online identification (control/identify.py) on synthetic data from the real cell model.

The plant here is the linearised sway of the whole system (x, y, yaw) driven by the arms'
momentum as the *true* model computes it (Pinocchio, the cell's arms with the payloads scaled),
seen through a camera with noise, 80 ms frames and 60 ms latency; the master follows the cell's
car-dusting task and the slave the compensator's feedforward (ff only, so nothing else hides
the model error). The identifier sees the same camera and the arms' commands, nothing more.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import pytest
from scipy.linalg import expm

from rsi_controller.config import CellConfig, Payload, RigidPart, default_cell_path, load_cell
from rsi_controller.control.compensator import Compensator, SlaveInputs
from rsi_controller.control.estimator import PlatformEstimator
from rsi_controller.control.identify import ModelIdentifier
from rsi_controller.control.observer import sway_inertia_stiffness
from rsi_controller.dynamics import CONSTRAINED_ROWS, CellModel
from rsi_controller.task_file import load_task

CELL = load_cell(default_cell_path())
DT = CELL.slave.cycle_s
ROWS = list(CONSTRAINED_ROWS)
LATENCY_S = CELL.camera.latency_s
PERIOD_S = CELL.camera.period_s


def _scaled(payload: Payload, scale: float) -> Payload:
    return dataclasses.replace(
        payload,
        parts=tuple(
            RigidPart(p.mass * scale, p.com_xyz, tuple(i * scale for i in p.inertia_diag))  # type: ignore[arg-type]
            for p in payload.parts
        ),
    )


def _true_cell(master_scale: float, slave_scale: float) -> CellConfig:
    model = dataclasses.replace(
        CELL.model,
        master_payload=_scaled(CELL.model.master_payload, master_scale),
        slave_payload=_scaled(CELL.model.slave_payload, slave_scale),
    )
    return dataclasses.replace(CELL, model=model)


def _cell(**identification: object) -> CellConfig:
    """ff only, no servo delay (the synthetic arms follow their commands exactly)."""
    ident = dataclasses.replace(CELL.controller.identification, enabled=True, **identification)
    controller = dataclasses.replace(CELL.controller, mode="ff", identification=ident)
    safety = dataclasses.replace(CELL.safety, servo_delay_cycles=0, servo_lag_s=0.0)
    return dataclasses.replace(CELL, controller=controller, safety=safety)


def _rotz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass
class Run:
    sway: np.ndarray  # (n, 3) true platform x, y (m), yaw (rad)
    applied: np.ndarray  # (n, n_params) what the feedforward used
    identifier: ModelIdentifier | None


def simulate(
    cell: CellConfig,
    truth: CellConfig,
    seconds: float,
    *,
    master_moves: bool = True,
    master_scale: float = 1.0,
    camera_lost: tuple[float, float] | None = None,
    noise: float = 1.0,
    seed: int = 1,
) -> Run:
    rng = np.random.default_rng(seed)
    true_model = CellModel(truth.model)
    comp = Compensator(cell)
    task = load_task(cell.task.file, 2.0, cell.limits.master)
    q_start_m = np.asarray(cell.master.start_pose)
    q_slave = np.asarray(cell.slave.start_pose, dtype=float)
    comp.reset(q_slave)
    inertia, stiffness = sway_inertia_stiffness(truth, true_model)
    damping = np.asarray(truth.model.structural_damping)[ROWS]
    m_inv = np.linalg.inv(inertia)
    # s = (y, P): y' = M^-1 (P - p_arms), P' = -K y - C y'.
    a = np.block([[np.zeros((3, 3)), m_inv], [-np.diag(stiffness), -np.diag(damping) @ m_inv]])
    b = np.vstack([-m_inv, np.diag(damping) @ m_inv])
    aug = np.zeros((9, 9))
    aug[:6, :6], aug[:6, 6:] = a * DT, b * DT
    e = expm(aug)
    phi, gamma = e[:6, :6], e[:6, 6:]
    s = np.zeros(6)
    qd_slave = np.zeros(6)
    est = PlatformEstimator(cell.camera.velocity_filter_tau_s, 0.3, 6)
    in_flight: deque[tuple[float, int, float, np.ndarray, float]] = deque()
    frame, next_frame = 0, 0.0
    n = int(seconds / DT)
    sway = np.zeros((n, 3))
    applied = np.zeros((n, comp.identifier.n if comp.identifier else 0))
    for k in range(n):
        t = k * DT
        while t >= next_frame:
            lost = camera_lost is not None and camera_lost[0] <= next_frame < camera_lost[1]
            if not lost:
                frame += 1
                yaw = s[2] + rng.normal(0.0, 2e-4 * noise)
                pos = np.array([s[0], s[1], 0.0]) + rng.normal(0.0, 3e-4 * noise, 3)
                in_flight.append((next_frame + LATENCY_S, frame, next_frame, pos, yaw))
            next_frame += PERIOD_S
        while in_flight and in_flight[0][0] <= t:
            _, f, ts, pos, yaw = in_flight.popleft()
            est.update(f, ts, pos, _rotz(yaw), t)
        if master_moves:
            q_m, qd_m, _ = task.sample(t)
            q_m = q_start_m + master_scale * (np.asarray(q_m) - q_start_m)
            qd_m = master_scale * np.asarray(qd_m)
        else:
            q_m, qd_m = q_start_m, np.zeros(6)
        cmd = comp.step(SlaveInputs(q_m, qd_m, q_slave, qd_slave, est.estimate(t), 1.0), DT)
        assert not cmd.diagnostics.violations
        blocks = true_model.momentum_blocks(true_model.neutral_q(q_m, q_slave))
        p_arms = (blocks.M_pr1 @ qd_m + blocks.M_pr2 @ cmd.qd)[ROWS]
        s = phi @ s + gamma @ p_arms
        q_slave = q_slave + cmd.increment
        qd_slave = cmd.qd
        sway[k] = s[:3]
        if comp.identifier is not None:
            applied[k] = comp.identifier.applied
    return Run(sway, applied, comp.identifier)


def _index(ident: ModelIdentifier, name: str) -> int:
    return [d.name for d in ident.directions].index(name)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))


def _today(cell: CellConfig) -> CellConfig:
    ident = dataclasses.replace(cell.controller.identification, enabled=False)
    return dataclasses.replace(
        cell, controller=dataclasses.replace(cell.controller, identification=ident)
    )


SECONDS = 90.0
SETTLE_K = int(30.0 / DT)
TRUTH = _true_cell(1.2, 1.2)


@pytest.fixture(scope="module")
def learned() -> Run:
    return simulate(_cell(), TRUTH, SECONDS)


@pytest.fixture(scope="module")
def today() -> Run:
    return simulate(_today(_cell()), TRUTH, SECONDS)


def test_regressor_is_the_model_with_the_parameters_applied() -> None:
    """p_nominal + H theta equals the momentum of a model whose inertias carry theta (through
    Pinocchio's mass matrix, a separate code path), at random poses and rates."""
    nominal = CellModel(CELL.model)
    ident = ModelIdentifier(_cell(), nominal)
    changed = CellModel(CELL.model)
    rng = np.random.default_rng(4)
    theta = rng.uniform(ident.lower, ident.upper)
    ident.regressor.apply(changed, theta)
    for _ in range(5):
        q_m, q_s = rng.uniform(-1.5, 1.5, 6), rng.uniform(-1.5, 1.5, 6)
        qd_m, qd_s = rng.normal(0.0, 0.5, 6), rng.normal(0.0, 0.5, 6)
        p_nom, h = ident.regressor.evaluate(q_m, qd_m, q_s, qd_s)
        blocks = changed.momentum_blocks(changed.neutral_q(q_m, q_s))
        expected = (blocks.M_pr1 @ qd_m + blocks.M_pr2 @ qd_s)[ROWS]
        np.testing.assert_allclose(p_nom + h @ theta, expected, rtol=1e-9, atol=1e-9)
        blocks0 = nominal.momentum_blocks(nominal.neutral_q(q_m, q_s))
        np.testing.assert_allclose(p_nom, (blocks0.M_pr1 @ qd_m + blocks0.M_pr2 @ qd_s)[ROWS])


def test_recovers_the_slave_payload_and_cuts_the_residual(learned: Run, today: Run) -> None:
    ident = learned.identifier
    assert ident is not None
    slave = ident.applied[_index(ident, "slave_payload")]
    assert abs(slave - 0.2) < 0.04, ident.summary()
    # The payload the data determine best; its standard deviation shrank well below the prior.
    k = _index(ident, "slave_payload")
    assert math.sqrt(ident.covariance[k, k]) < 0.5 * ident.prior_std[k]
    values, _ = ident.seen_directions()
    assert values[0] > 4.0
    after_learned = learned.sway[SETTLE_K:]
    after_today = today.sway[SETTLE_K:]
    assert _rms(after_learned[:, :2]) < 0.5 * _rms(after_today[:, :2])
    assert _rms(after_learned[:, 2:]) < 0.7 * _rms(after_today[:, 2:])


def test_applied_estimate_is_rate_limited_and_bounded(learned: Run) -> None:
    ident = learned.identifier
    assert ident is not None
    step = np.abs(np.diff(learned.applied, axis=0))
    limit = ident.config.rate_limit_per_s * (ident.upper - ident.lower)
    # Per camera frame at most the rate times the frame interval (plus the frame jitter).
    assert np.all(step <= limit * (PERIOD_S + DT) + 1e-12)
    assert np.all(learned.applied >= ident.lower) and np.all(learned.applied <= ident.upper)


def test_bounds_hold_on_an_implausible_plant() -> None:
    """A slave payload three times the cell's (outside the plausible range): the estimate
    stops at the range's edge, it does not follow."""
    run = simulate(_cell(), _true_cell(1.0, 3.0), 60.0)
    ident = run.identifier
    assert ident is not None
    k = _index(ident, "slave_payload")
    assert np.all(ident.theta >= ident.lower) and np.all(ident.theta <= ident.upper)
    assert ident.theta[k] == pytest.approx(ident.upper[k], abs=0.01)
    assert run.applied[:, k].max() <= ident.upper[k]


def test_master_resting_leaves_the_model_alone() -> None:
    """No motion, no excitation: nothing is learned and the slave does exactly what it does
    today (the same camera noise, the same commands)."""
    cell = _cell()
    run = simulate(cell, TRUTH, 40.0, master_moves=False)
    base = simulate(_today(cell), TRUTH, 40.0, master_moves=False)
    ident = run.identifier
    assert ident is not None
    assert ident.used == 0 and ident.low_excitation > 0
    assert not np.any(run.applied)
    np.testing.assert_array_equal(run.sway, base.sway)


def test_a_tiny_task_is_no_worse_than_today() -> None:
    cell = _cell()
    run = simulate(cell, TRUTH, 60.0, master_scale=0.05)
    base = simulate(_today(cell), TRUTH, 60.0, master_scale=0.05)
    assert _rms(run.sway[:, :2]) <= 1.05 * _rms(base.sway[:, :2])
    assert _rms(run.sway[:, 2:]) <= 1.05 * _rms(base.sway[:, 2:])


def test_camera_lost_freezes_the_estimate() -> None:
    lost = (45.0, 60.0)
    run = simulate(_cell(), TRUTH, 70.0, camera_lost=lost)
    ident = run.identifier
    assert ident is not None
    assert ident.restarts >= 1
    # From the estimator's stale timeout (a few frames) to the end of the loss nothing moves.
    window = run.applied[int((lost[0] + 0.5) / DT) : int(lost[1] / DT)]
    assert np.ptp(window, axis=0).max() == 0.0
    assert np.any(run.applied[int(lost[1] / DT) :] != window[-1])  # and it learns on after


def test_an_inconsistent_camera_freezes_the_estimator() -> None:
    """Camera noise a hundred times what the cell says: the residuals do not fit the model,
    the estimator freezes instead of learning from them."""
    run = simulate(_cell(), TRUTH, 40.0, noise=100.0)
    ident = run.identifier
    assert ident is not None
    assert ident.frozen and ident.rejected > ident.used
    assert np.abs(run.applied).max() < 0.02


def test_state_restore_and_reset() -> None:
    cell = _cell()
    comp = Compensator(cell)
    ident = comp.identifier
    assert ident is not None
    ident.x[9:] = 0.1 * ident.upper
    ident.applied = ident.theta.copy()
    saved = ident.state()
    ident.x[9:] = 0.0
    ident.applied[:] = 0.0
    ident.restore(saved)
    np.testing.assert_array_equal(ident.applied, saved.applied)
    np.testing.assert_array_equal(ident.theta, saved.theta)
    ident.apply(comp.model)
    nominal = CellModel(CELL.model)
    q = nominal.neutral_q(CELL.master.start_pose, CELL.slave.start_pose)
    assert not np.allclose(comp.model.momentum_blocks(q).M_pr2, nominal.momentum_blocks(q).M_pr2)
    comp.reset(np.asarray(CELL.slave.start_pose))
    assert not np.any(ident.applied)
    np.testing.assert_allclose(
        comp.model.momentum_blocks(q).M_pr2, nominal.momentum_blocks(q).M_pr2, atol=1e-12
    )


def test_a_shared_model_is_not_rewritten() -> None:
    """The compensator owns the model it rewrites; one passed in stays nominal."""
    shared = CellModel(CELL.model)
    comp = Compensator(_cell(), shared)
    assert comp.model is not shared
    assert comp.identifier is not None and comp.identifier.regressor.model is shared.model


def test_cell_section_defaults_on_and_is_checked() -> None:
    from rsi_controller.config import ConfigError, parse_cell

    on = default_cell_path().read_text(encoding="utf-8")
    assert CELL.controller.identification.enabled
    assert Compensator(CELL).identifier is not None
    off = on.replace(
        "  identification:\n    enabled: true", "  identification:\n    enabled: false"
    )
    assert off != on
    cell = parse_cell(off, source="off.yaml", base=default_cell_path().parent)
    assert not cell.controller.identification.enabled
    assert Compensator(cell).identifier is None
    # Without the key the schema's default holds: on, where there is a feedforward to correct.
    unset = on.replace("  identification:\n    enabled: true\n", "  identification:\n")
    assert unset != on
    assert parse_cell(
        unset, source="unset.yaml", base=default_cell_path().parent
    ).controller.identification.enabled
    fb_unset = parse_cell(
        unset.replace("  mode: ff+fb", "  mode: fb", 1),
        source="fb.yaml",
        base=default_cell_path().parent,
    )
    assert fb_unset.controller.mode == "fb" and not fb_unset.controller.identification.enabled
    bad = on.replace("    gate: 16.3", "    gate: -3").replace(
        "    enabled: true", "    enabled: true\n    bogus: 1"
    )
    with pytest.raises(ConfigError) as info:
        parse_cell(bad, source="bad.yaml", base=default_cell_path().parent)
    text_err = str(info.value)
    assert "identification.gate" in text_err and "identification.bogus" in text_err
    # Asked for in a mode without feedforward (a cell written out from such a run): inactive.
    fb_only = parse_cell(
        on.replace("  mode: ff+fb", "  mode: none", 1),
        source="none.yaml",
        base=default_cell_path().parent,
    )
    assert not fb_only.controller.identification.enabled
    assert Compensator(fb_only).identifier is None


def test_a_step_put_back_puts_the_feedforward_model_back() -> None:
    """Compute ahead: a step that moved the applied estimate (and so the model's inertias),
    restored, leaves the model as it was; the identifier's state comes back whole."""
    from rsi_controller.control import carry

    run = simulate(_cell(), TRUTH, 20.0)
    assert run.identifier is not None and run.identifier.version > 1
    comp = Compensator(_cell())
    ident = comp.identifier
    assert ident is not None
    q = comp.model.neutral_q(CELL.master.start_pose, CELL.slave.start_pose)
    before = comp.model.momentum_blocks(q).M_pr2.copy()
    saved = comp.state()
    ident.x[9:] = run.identifier.theta
    ident.applied = run.identifier.applied.copy()
    ident.version += 1
    comp._sync_model()
    assert not np.allclose(comp.model.momentum_blocks(q).M_pr2, before)
    comp.restore(saved)
    # Written back from the nominal parameters: equal to rounding.
    np.testing.assert_allclose(comp.model.momentum_blocks(q).M_pr2, before, rtol=1e-12, atol=1e-12)
    assert not np.any(ident.applied) and not np.any(ident.theta)
    assert isinstance(saved.saved, carry.Saved)
