"""The convex program behind ``benchmarks/swing_bound.py`` (its docstring gives the model, the
input's outer bound and what they leave out): the plant's platform linearised about rest, the
slave's momentum box, and the least integral of the sway's square from an initial swing."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from pathlib import Path
from typing import Any

import clarabel
import numpy as np
import pinocchio as pin
import scipy.linalg
import scipy.optimize
import scipy.sparse as sp
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parent.parent

FloatArray = NDArray[np.float64]

#: The slave's columns of the cell's velocity vector (platform 0:6, master 6:12).
SLAVE_V = slice(12, 18)
SLAVE_Q = slice(13, 19)
#: Components of the platform's momentum: x, y, z, roll, pitch, yaw (platform axes).
COMPONENTS = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclasses.dataclass(frozen=True)
class LinearPlatform:
    """The platform's rows linearised about rest (SI units, platform axes)."""

    mass: FloatArray  # (6, 6) platform block of the mass matrix
    stiffness: FloatArray  # (6, 6) -dF/d(pose)
    damping: FloatArray  # (6, 6) -dF/d(twist)

    def system(self) -> tuple[FloatArray, FloatArray]:
        """(A, B) of z = (d, h, u), input r = u'."""
        m_inv = np.linalg.inv(self.mass)
        a = np.zeros((18, 18))
        a[0:6, 6:12] = m_inv
        a[0:6, 12:18] = -m_inv
        a[6:12, 0:6] = -self.stiffness
        a[6:12, 6:12] = -self.damping @ m_inv
        a[6:12, 12:18] = self.damping @ m_inv
        b = np.zeros((18, 6))
        b[12:18] = np.eye(6)
        return a, b

    def modes(self) -> list[dict[str, float]]:
        """The free platform's oscillation modes (period, damping ratio), slowest first."""
        m_inv = np.linalg.inv(self.mass)
        a = np.block(
            [[np.zeros((6, 6)), np.eye(6)], [-m_inv @ self.stiffness, -m_inv @ self.damping]]
        )
        eig = np.linalg.eigvals(a)
        eig = eig[np.imag(eig) > 0]
        out = [{"period_s": 2 * math.pi / abs(e), "damping_ratio": -e.real / abs(e)} for e in eig]
        return sorted(out, key=lambda m: -m["period_s"])


@dataclasses.dataclass(frozen=True)
class MomentumBox:
    """The outer bound of the slave's momentum (N s) and its rate (N): per component
    (``COMPONENTS``) and the xy pair's norm. ``momentum`` may grow with time: rows per
    ``times_s`` (each row's bound holds from the row before's time up to its own)."""

    times_s: FloatArray  # (T,) increasing, first 0
    momentum: FloatArray  # (T, 6)
    momentum_xy: FloatArray  # (T,)
    rate: FloatArray  # (6,)
    rate_xy: float

    def at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The momentum bounds in force at each time of ``t``: ((N, 6), (N,))."""
        # Between two rows the later one's (larger) bound: an outer bound at any time.
        row = np.clip(np.searchsorted(self.times_s, t, side="left"), 0, self.times_s.size - 1)
        return self.momentum[row], self.momentum_xy[row]

    def scaled(self, factor: float) -> MomentumBox:
        return dataclasses.replace(
            self,
            momentum=self.momentum * factor,
            momentum_xy=self.momentum_xy * factor,
            rate=self.rate * factor,
            rate_xy=self.rate_xy * factor,
        )


# ---------------------------------------------------------------------- the plant's model


def tight_case_plant(scale_cables: float = 0.8) -> Any:
    """The emulator's plant for the preview experiment's case (the ``model_error`` scenario's
    parameters), both arms at the cell's start poses."""
    from rsi_controller.config import default_cell_path, load_cell
    from rsi_emulator.plant import ModelError, Plant, true_model
    from rsi_emulator.scenario import load_scenario

    cell = load_cell(default_cell_path())
    sc = load_scenario(ROOT / "tools/emulator/scenarios/model_error.yaml")
    error = ModelError(
        payload_mass_scale_master=sc.master_payload_mass_scale,
        payload_mass_scale_slave=sc.slave_payload_mass_scale,
        platform_mass_scale=sc.platform_mass_scale,
        platform_com_offset=sc.platform_com_offset,
        cable_stiffness_scale=sc.cable_stiffness_scale * scale_cables / 0.8,
    )
    plant = Plant(
        true_model(cell.model, error),
        np.array(cell.master.start_pose),
        np.array(cell.slave.start_pose),
    )
    return cell, sc, plant


def _full(m: FloatArray) -> FloatArray:
    return np.triu(m) + np.triu(m, 1).T


def mass_matrix(plant: Any, q: FloatArray) -> FloatArray:
    return _full(np.asarray(pin.crba(plant.cell.model, plant.cell.data, q)))


def linearise(plant: Any, eps: float = 1e-6) -> LinearPlatform:
    """The plant's platform rows about its rest pose (arms at rest), by central differences of
    the plant's own platform acceleration."""
    q0 = plant.q.copy()
    zero_v = np.zeros(plant.cell.nv)
    still = np.zeros(12)

    def accel(q: FloatArray, v: FloatArray) -> FloatArray:
        return np.asarray(plant._platform_accel(q, v, still, None))

    d_pose = np.zeros((6, 6))
    d_twist = np.zeros((6, 6))
    for i in range(6):
        step = np.zeros(plant.cell.nv)
        step[i] = eps
        plus = pin.integrate(plant.cell.model, q0, step)
        minus = pin.integrate(plant.cell.model, q0, -step)
        d_pose[:, i] = (accel(plus, zero_v) - accel(minus, zero_v)) / (2 * eps)
        d_twist[:, i] = (accel(q0, step) - accel(q0, -step)) / (2 * eps)
    mass = mass_matrix(plant, q0)[:6, :6]
    return LinearPlatform(mass=mass, stiffness=-mass @ d_pose, damping=-mass @ d_twist)


def slave_coupling(plant: Any, q_slave: FloatArray) -> FloatArray:
    """M_ps: the platform rows' momentum per unit slave joint rate (6, 6)."""
    q = plant.q.copy()
    q[SLAVE_Q] = q_slave
    return mass_matrix(plant, q)[:6, SLAVE_V]


# ---------------------------------------------------------------------- the input's bounds


_VERTICES = np.array(list(itertools.product((-1.0, 1.0), repeat=6)))


def _box_peak(coupling: FloatArray, box: FloatArray) -> tuple[FloatArray, float]:
    """The largest |component| and |xy| of coupling @ w over the vertices of |w_i| <= box_i."""
    w = _VERTICES * box
    out = w @ coupling.T
    return np.abs(out).max(axis=0), float(np.hypot(out[:, 0], out[:, 1]).max())


def _product_term(plant: Any, q_slave: FloatArray, velocity: FloatArray) -> FloatArray:
    """Per component, sum_ij |dM_ps[k, j] / dq_i| V_i V_j: a bound of (d M_ps / dt) qd."""
    eps = 1e-6
    total = np.zeros(6)
    for i in range(6):
        step = np.zeros(6)
        step[i] = eps
        d = (slave_coupling(plant, q_slave + step) - slave_coupling(plant, q_slave - step)) / (
            2 * eps
        )
        total += velocity[i] * (np.abs(d) @ velocity)
    return total


def momentum_box(
    plant: Any,
    q_slave0: FloatArray,
    velocity: FloatArray,
    acceleration: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    *,
    samples: int = 2000,
    refine: int = 8,
    seed: int = 0,
    times_s: FloatArray | None = None,
) -> tuple[MomentumBox, dict[str, Any]]:
    """The outer bound of the slave's momentum and rate (see the module docstring), with the
    maximising poses the search found. With ``times_s`` the momentum's bound grows from zero
    (the slave at rest at t = 0) as the joints' rates may: min(V, A t) per joint."""
    rng = np.random.default_rng(seed)
    poses = np.vstack([q_slave0, lower + (upper - lower) * rng.random((samples, 6))])
    couplings = np.array([slave_coupling(plant, q) for q in poses])
    bounds = list(zip(lower, upper, strict=True))

    def search(score: Any) -> tuple[float, FloatArray]:
        """The largest score over the sampled poses, then a bounded local search from the best
        few (maximising)."""
        values = np.array([score(c) for c in couplings])
        best = (float(values.max()), poses[int(values.argmax())])
        for i in np.argsort(values)[::-1][:refine]:
            res = scipy.optimize.minimize(
                lambda q: -score(slave_coupling(plant, q)),
                poses[i],
                method="L-BFGS-B",
                bounds=bounds,
                options={"maxiter": 60},
            )
            if -res.fun > best[0]:
                best = (float(-res.fun), np.asarray(res.x))
        return best

    found: dict[str, Any] = {}
    extra = []
    scores = [(COMPONENTS[k], lambda c, k=k, b=velocity: _box_peak(c, b)[0][k]) for k in range(6)]
    scores.append(("xy", lambda c: _box_peak(c, velocity)[1]))
    for name, score in scores:
        value, q = search(score)
        found[f"momentum_{name}"] = {
            "N_s": round(value, 2),
            "pose_deg": np.degrees(q).round(1).tolist(),
        }
        extra.append(q)
    # The rate: the acceleration box's part and the rate-product part, each at its own worst
    # pose (their sum bounds the sum at any one pose).
    accel_part = np.array(
        [search(lambda c, k=k: _box_peak(c, acceleration)[0][k])[0] for k in range(6)]
    )
    accel_xy = search(lambda c: _box_peak(c, acceleration)[1])[0]
    product_poses = np.vstack([poses[: max(samples // 10, 1)], extra])
    product_part = np.array([_product_term(plant, q, velocity) for q in product_poses]).max(axis=0)
    # The growing box on the sampled poses and the refined worst ones.
    all_couplings = np.vstack([couplings, [slave_coupling(plant, q) for q in extra]])
    times = np.array([0.0]) if times_s is None else np.asarray(times_s, float)
    momentum = np.zeros((len(times), 6))
    momentum_xy = np.zeros(len(times))
    for row, t in enumerate(times):
        box = velocity if times_s is None else np.minimum(velocity, acceleration * t)
        out = np.einsum("pkj,vj->pvk", all_couplings, _VERTICES * box)
        momentum[row] = np.abs(out).max(axis=(0, 1))
        momentum_xy[row] = np.hypot(out[..., 0], out[..., 1]).max()
    found["rate_acceleration_part_N"] = accel_part.round(1).tolist()
    found["rate_acceleration_part_xy_N"] = round(accel_xy, 1)
    found["rate_product_part_N"] = product_part.round(1).tolist()
    box_ = MomentumBox(
        times_s=times,
        momentum=momentum,
        momentum_xy=momentum_xy,
        rate=accel_part + product_part,
        rate_xy=accel_xy + float(np.hypot(product_part[0], product_part[1])),
    )
    return box_, found


# ---------------------------------------------------------------------- the program


def discretise(
    a: FloatArray, b: FloatArray, q: FloatArray, dt: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Zero-order hold on the input: (Ad, Bd) and W with the integral of z' Q z over one step
    = [z; r]' W [z; r] (Van Loan's block exponential)."""
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a
    aug[:n, n:] = b
    big = np.zeros((2 * (n + m), 2 * (n + m)))
    big[: n + m, : n + m] = -aug.T
    big[: n + m, n + m :] = scipy.linalg.block_diag(q, np.zeros((m, m)))
    big[n + m :, n + m :] = aug
    e = scipy.linalg.expm(big * dt)
    phi = e[n + m :, n + m :]
    w = phi.T @ e[: n + m, n + m :]
    return phi[:n, :n], phi[:n, n:], 0.5 * (w + w.T)


@dataclasses.dataclass(frozen=True)
class Optimum:
    integral: float  # of the weighted output squared over the window (mm^2 s or mrad^2 s)
    t: FloatArray  # (N + 1,)
    z: FloatArray  # (N + 1, 18): pose (mm, mrad), h (N s), u (N s)
    r: FloatArray  # (N, 6): u' (N)
    status: str
    solve_s: float


#: Scaling of the state for the solver: pose in mm and mrad, momenta in N s (joints in rad).
_SCALE = np.concatenate([np.full(6, 1e-3), np.ones(12)])
#: The output's entries of the pose: the xy pair, the yaw, or both (mm^2 weighing as mrad^2).
OUTPUTS = {"xy": (0, 1), "yaw": (5,), "xy+yaw": (0, 1, 5)}


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The program's constraints: on the state at each step (``state``: index, lower (N + 1),
    upper (N + 1); ``state_norms``: two indices and the bound of their norm (N + 1)) and on the
    input (``input``: index, lower, upper; ``input_norms``: two indices, bound)."""

    state: list[tuple[int, FloatArray, FloatArray]]
    state_norms: list[tuple[int, int, FloatArray]]
    input: list[tuple[int, float, float]]
    input_norms: list[tuple[int, int, float]]


def momentum_bounds(box: MomentumBox, t: FloatArray) -> Bounds:
    """The momentum program's constraints at the step times ``t`` (u = z[12:18], r = u')."""
    momentum, momentum_xy = box.at(t)
    return Bounds(
        state=[(12 + k, -momentum[:, k], momentum[:, k]) for k in range(2, 6)],
        state_norms=[(12, 13, momentum_xy)],
        input=[(k, -box.rate[k], box.rate[k]) for k in range(2, 6)],
        input_norms=[(0, 1, box.rate_xy)],
    )


def steps(duration_s: float, dt: float) -> tuple[int, float]:
    """The window in whole steps of at most ``dt``: (steps, step length)."""
    n = max(1, math.ceil(duration_s / dt - 1e-9))
    return n, duration_s / n


def minimum_integral(
    lin: LinearPlatform,
    z0: FloatArray,
    box: MomentumBox,
    duration_s: float,
    dt: float,
    output: str,
) -> Optimum:
    """The least integral over [0, duration_s] of |x, y|^2 (``output`` "xy", mm^2 s) or yaw^2
    ("yaw", mrad^2 s) from the state ``z0`` (SI), the slave's momentum inside ``box``."""
    a, b = lin.system()
    n, dt = steps(duration_s, dt)
    t = np.arange(n + 1) * dt
    return solve_program(a, b, _SCALE, z0, momentum_bounds(box, t), duration_s, dt, output)


def solve_program(
    a: FloatArray,
    b: FloatArray,
    scale: FloatArray,
    z0: FloatArray,
    bounds: Bounds,
    duration_s: float,
    dt: float,
    output: str,
) -> Optimum:
    """Minimise the integral of the output squared for z' = a z + b r, z(0) = z0 (SI; the
    solver sees z / ``scale``), r held over each step, under ``bounds`` (in SI)."""
    s_inv = 1.0 / scale
    a = s_inv[:, None] * a * scale[None, :]
    b = s_inv[:, None] * b
    nz, nr = b.shape
    weight = np.zeros((nz, nz))
    for i in OUTPUTS[output]:
        weight[i, i] = 1.0
    n_steps, dt = steps(duration_s, dt)
    ad, bd, w = discretise(a, b, weight, dt)
    stride = nz + nr
    nx = n_steps * stride + nz

    def zi(k: int) -> int:
        return k * stride

    # Cost: sum over steps of [z_k; r_k]' W [z_k; r_k]; Clarabel minimises x'Px / 2.
    p = sp.block_diag([sp.csc_matrix(2 * w)] * n_steps + [sp.csc_matrix((nz, nz))], format="csc")
    # The initial state and the dynamics (zero cone).
    dyn = sp.hstack([sp.csc_matrix(ad), sp.csc_matrix(bd), -sp.identity(nz)])
    rows = [sp.hstack([sp.identity(nz), sp.csc_matrix((nz, nx - nz))])]
    for k in range(n_steps):
        rows.append(
            sp.hstack(
                [sp.csc_matrix((nz, zi(k))), dyn, sp.csc_matrix((nz, nx - zi(k) - stride - nz))]
            )
        )
    a_eq = sp.vstack(rows, format="csc")
    b_eq = np.concatenate([s_inv * z0, np.zeros(n_steps * nz)])
    # Boxes (nonnegative cone: upper - x >= 0, x - lower >= 0) and norms (second-order cones).
    box_rows: list[tuple[int, int, float]] = []
    box_b: list[float] = []
    soc_rows: list[tuple[int, int, float]] = []
    soc_b: list[float] = []

    def box(col: int, lower: float, upper: float, sc: float) -> None:
        box_rows.append((len(box_b), col, 1.0))
        box_b.append(upper / sc)
        box_rows.append((len(box_b), col, -1.0))
        box_b.append(-lower / sc)

    def norm(c1: int, c2: int, bound: float, sc: float) -> None:
        base = len(soc_b)
        soc_b.extend([bound / sc, 0.0, 0.0])
        soc_rows.extend([(base + 1, c1, -1.0), (base + 2, c2, -1.0)])

    for k in range(n_steps + 1):
        for i, lower, upper in bounds.state:
            box(zi(k) + i, lower[k], upper[k], scale[i])
        for i, j, bound in bounds.state_norms:
            norm(zi(k) + i, zi(k) + j, bound[k], scale[i])
        if k == n_steps:
            break
        for i, lower_r, upper_r in bounds.input:
            box(zi(k) + nz + i, lower_r, upper_r, 1.0)
        for i, j, bound_r in bounds.input_norms:
            norm(zi(k) + nz + i, zi(k) + nz + j, bound_r, 1.0)

    def matrix(entries: list[tuple[int, int, float]], n_rows: int) -> sp.csc_matrix:
        if not entries:
            return sp.csc_matrix((0, nx))
        r, c, v = zip(*entries, strict=True)
        return sp.csc_matrix((v, (r, c)), shape=(n_rows, nx))

    a_all = sp.vstack(
        [a_eq, matrix(box_rows, len(box_b)), matrix(soc_rows, len(soc_b))], format="csc"
    )
    b_all = np.concatenate([b_eq, box_b, soc_b])
    cones = [clarabel.ZeroConeT(a_eq.shape[0]), clarabel.NonnegativeConeT(len(box_b))]
    cones += [clarabel.SecondOrderConeT(3)] * (len(soc_b) // 3)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    start = time.perf_counter()
    solution = clarabel.DefaultSolver(
        sp.triu(p, format="csc"), np.zeros(nx), a_all, b_all, cones, settings
    ).solve()
    solve_s = time.perf_counter() - start
    x = np.asarray(solution.x)
    z = np.array([x[zi(k) : zi(k) + nz] for k in range(n_steps + 1)])
    r = np.array([x[zi(k) + nz : zi(k) + stride] for k in range(n_steps)])
    return Optimum(
        integral=float(solution.obj_val),
        t=np.arange(n_steps + 1) * dt,
        z=z,
        r=r,
        status=str(solution.status),
        solve_s=solve_s,
    )


def joint_space_optimum(
    plant: Any,
    lin: LinearPlatform,
    z0: FloatArray,
    q_slave0: FloatArray,
    velocity: FloatArray,
    acceleration: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    duration_s: float,
    dt: float,
    output: str,
) -> Optimum:
    """Not a bound, an estimate of what the slave's own boxes allow: the slave's joints as the
    input (their accelerations, rates and positions in the boxes, exactly), its momentum
    M_ps qd and its gravity moment linearised at the start pose. z = (pose, h, q - q0, qd)."""
    a_m, _ = lin.system()
    coupling = slave_coupling(plant, q_slave0)
    q0 = plant.q.copy()
    zero = np.zeros(plant.cell.nv)
    eps = 1e-6
    gravity = np.zeros((6, 6))  # d(platform rows' generalised force)/d(q_slave)
    for i in range(6):
        qp, qm = q0.copy(), q0.copy()
        qp[13 + i] += eps
        qm[13 + i] -= eps
        gp = np.asarray(pin.rnea(plant.cell.model, plant.cell.data, qp, zero, zero))[:6]
        gm = np.asarray(pin.rnea(plant.cell.model, plant.cell.data, qm, zero, zero))[:6]
        gravity[:, i] = -(gp - gm) / (2 * eps)
    a = np.zeros((24, 24))
    a[:12, :12] = a_m[:12, :12]
    # u = M_ps qd enters where the momentum program's u does.
    a[:12, 18:24] = a_m[:12, 12:18] @ coupling
    a[6:12, 12:18] = gravity
    a[12:18, 18:24] = np.eye(6)
    b = np.zeros((24, 6))
    b[18:24] = np.eye(6)
    ones = np.ones(steps(duration_s, dt)[0] + 1)
    bounds = Bounds(
        state=[
            (12 + i, (lower[i] - q_slave0[i]) * ones, (upper[i] - q_slave0[i]) * ones)
            for i in range(6)
        ]
        + [(18 + i, -velocity[i] * ones, velocity[i] * ones) for i in range(6)],
        state_norms=[],
        input=[(i, -acceleration[i], acceleration[i]) for i in range(6)],
        input_norms=[],
    )
    scale = np.concatenate([np.full(6, 1e-3), np.ones(18)])
    return solve_program(
        a, b, scale, np.concatenate([z0[:12], np.zeros(12)]), bounds, duration_s, dt, output
    )


def free_integral(lin: LinearPlatform, z0: FloatArray, duration_s: float, output: str) -> float:
    """The integral of the free response's output squared (no slave motion), from the
    finite-horizon Gramian: z0' (W - e^{A'T} W e^{AT}) z0 with A'W + WA = -Q (mm^2 s / mrad^2 s)."""
    a, _ = lin.system()
    a = a[:12, :12]  # u = 0: pose and momentum only
    s = _SCALE[:12]
    a = (1.0 / s)[:, None] * a * s[None, :]
    q = np.zeros((12, 12))
    for i in OUTPUTS[output]:
        q[i, i] = 1.0
    w = scipy.linalg.solve_continuous_lyapunov(a.T, -q)
    e = scipy.linalg.expm(a * duration_s)
    z = z0[:12] / s
    return float(z @ (w - e.T @ w @ e) @ z)


def initial_state(lin: LinearPlatform, xyz_m: FloatArray, rate_rad_s: FloatArray) -> FloatArray:
    """z(0) (SI): the platform displaced and turning, the slave at rest (u = 0)."""
    twist = np.concatenate([np.zeros(3), rate_rad_s])
    z0 = np.zeros(18)
    z0[0:3] = xyz_m
    z0[6:12] = lin.mass @ twist
    return z0


def gravity_shift_mm(plant: Any, lin: LinearPlatform, poses: FloatArray) -> float:
    """The largest horizontal shift of the platform's static rest (mm) that moving the slave's
    centre of mass to one of ``poses`` gives: the gravity moment the linear model leaves out."""
    q0 = plant.q.copy()
    zero = np.zeros(plant.cell.nv)
    model, data = plant.cell.model, plant.cell.data
    g0 = np.asarray(pin.rnea(model, data, q0, zero, zero))[:6].copy()
    worst = 0.0
    for qs in poses:
        q = q0.copy()
        q[SLAVE_Q] = qs
        dg = np.asarray(pin.rnea(model, data, q, zero, zero))[:6] - g0
        shift = np.linalg.solve(lin.stiffness, -dg)
        worst = max(worst, float(np.hypot(shift[0], shift[1])) * 1e3)
    return worst
