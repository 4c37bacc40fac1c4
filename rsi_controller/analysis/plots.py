"""PNG figures of runs: platform motion, slave joints, latency. Labelled axes, units, legends."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on the sensor PC or in CI
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from numpy.typing import NDArray

from rsi_controller.analysis.metrics import Truth
from rsi_controller.config import JointLimits

FloatArray = NDArray[np.float64]
STYLES = ("-", "--", "-.", ":")
COLOURS = ("#7f7f7f", "#1f77b4", "#d62728", "#2ca02c", "#9467bd")
JOINT_COLOURS = ("#1f77b4", "#7f7f7f", "#2ca02c", "#9467bd")  # no red: red marks the limits


def platform_figure(
    runs: Sequence[tuple[str, Truth]], path: Path, title: str, mark_t: float | None = None
) -> Path:
    """Platform x, y (mm) and yaw (mrad) over time, one line per run."""
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for i, (label, truth) in enumerate(runs):
        kw = {
            "color": COLOURS[i % len(COLOURS)],
            "linestyle": STYLES[i % len(STYLES)],
            "linewidth": 1.2,
            "label": label,
        }
        axes[0].plot(truth.t, truth.xyz[:, 0] * 1e3, **kw)
        axes[1].plot(truth.t, truth.xyz[:, 1] * 1e3, **kw)
        axes[2].plot(truth.t, truth.yaw * 1e3, **kw)
    for ax, name in zip(
        axes, ("platform x [mm]", "platform y [mm]", "platform yaw [mrad]"), strict=True
    ):
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
        if mark_t is not None:
            ax.axvline(mark_t, color="k", linewidth=0.8, alpha=0.4)
    axes[0].legend(loc="upper left", fontsize=9)
    axes[-1].set_xlabel("time [s]")
    if mark_t is not None:
        axes[0].annotate(
            "master starts",
            (mark_t, 0),
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=8,
            alpha=0.7,
        )
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def joints_figure(
    runs: Sequence[tuple[str, FloatArray, FloatArray]],
    path: Path,
    title: str,
    limits: JointLimits | None = None,
    arm: str = "slave",
) -> Path:
    """Six joint angles (deg) over time, one line per run; dashed soft limits when given."""
    fig, axes = plt.subplots(3, 2, figsize=(11, 7.5), sharex=True)
    for j, ax in enumerate(axes.T.flat):
        for i, (label, t, q) in enumerate(runs):
            ax.plot(
                t,
                np.degrees(q[:, j]),
                color=JOINT_COLOURS[i % len(JOINT_COLOURS)],
                linestyle=STYLES[i % len(STYLES)],
                linewidth=1.1,
                label=label,
            )
        if limits is not None:
            lo, hi = math.degrees(limits.lower[j]), math.degrees(limits.upper[j])
            ymin, ymax = ax.get_ylim()
            for lim in (lo, hi):
                if ymin - 0.2 * (ymax - ymin) <= lim <= ymax + 0.2 * (ymax - ymin):
                    ax.axhline(lim, color="r", linestyle="--", linewidth=0.8, alpha=0.6)
        ax.set_ylabel(f"{arm} A{j + 1} [deg]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(title + ("  (red dashed: soft limits)" if limits is not None else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def series_figure(
    series: Sequence[tuple[str, FloatArray, FloatArray]],
    path: Path,
    title: str,
    ylabel: str,
    log_y: bool = False,
    xlabel: str = "time [s]",
) -> Path:
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for i, (label, x, y) in enumerate(series):
        ax.plot(
            x,
            y,
            color=COLOURS[i % len(COLOURS)],
            linestyle=STYLES[i % len(STYLES)],
            linewidth=1.2,
            label=label,
        )
    if log_y:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(loc="best", fontsize=9)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def latency_figure(
    latency_us: dict[str, FloatArray],
    t: dict[str, FloatArray],
    path: Path,
    title: str,
    late_us: float,
) -> Path:
    """Histogram of reply latency per link and latency over time, with the late threshold."""
    fig, (ax_h, ax_t) = plt.subplots(2, 1, figsize=(10, 7))
    for i, (name, lat) in enumerate(latency_us.items()):
        if lat.size == 0:
            continue
        bins = np.logspace(np.log10(max(lat.min(), 1.0)), np.log10(max(lat.max(), 10.0)), 60)
        ax_h.hist(lat, bins=bins, histtype="step", color=COLOURS[i + 1], label=name)
        ax_t.plot(t[name], lat, ".", markersize=1.5, color=COLOURS[i + 1], label=name)
    for ax in (ax_h, ax_t):
        ax.grid(True, alpha=0.3, which="both")
    ax_h.set_xscale("log")
    ax_h.set_yscale("log")
    ax_h.axvline(late_us, color="r", linestyle="--", linewidth=0.8, label="late threshold")
    ax_h.set_xlabel("receive -> send latency [us]")
    ax_h.set_ylabel("packets")
    ax_h.legend(fontsize=9)
    ax_t.set_yscale("log")
    ax_t.axhline(late_us, color="r", linestyle="--", linewidth=0.8)
    ax_t.set_xlabel("time [s]")
    ax_t.set_ylabel("latency [us]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------- experiment figures (issue 6)


def _finish(fig: Figure, path: Path, title: str) -> Path:
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _mark(axes: Sequence[Axes], t: float | None, label: str) -> None:
    if t is None:
        return
    for ax in axes:
        ax.axvline(t, color="k", linewidth=0.8, alpha=0.45, linestyle=":")
    axes[0].annotate(
        label,
        (t, 1.0),
        xycoords=("data", "axes fraction"),
        xytext=(3, -12),
        textcoords="offset points",
        fontsize=8,
        alpha=0.8,
    )


def compensation_figure(
    t_master: FloatArray,
    master_q: FloatArray,
    runs: Sequence[tuple[str, FloatArray, FloatArray, FloatArray]],
    unmet: Sequence[tuple[str, FloatArray, FloatArray]],
    path: Path,
    title: str,
    limits: JointLimits,
    limit_hit: tuple[float, str] | None = None,
    mark_t: float | None = None,
) -> Path:
    """The Fig. 5 comparison: master joints, the slave's A1-A3 and A6 per variant, A6 velocity
    with its limit, and the momentum each variant left uncancelled.

    Joint angles are drawn as the change from the start pose (a small motion stays readable),
    with each joint's soft limits in its own colour where they are in view. ``runs``: (label,
    t, slave_q, slave_qd), first drawn solid, next dashed. ``unmet``: (label, t, |unmet|) from
    the controller recordings.
    """
    fig, axes = plt.subplots(5, 1, figsize=(10, 12.5), sharex=True)
    master_colours = ("k", "#555555", "#999999")
    q0m = master_q[0]
    for j, c in zip((0, 1, 2), master_colours, strict=True):
        axes[0].plot(
            t_master,
            np.degrees(master_q[:, j] - q0m[j]),
            color=c,
            linestyle="-.",
            linewidth=1.2,
            label=f"master A{j + 1}",
        )
    axes[0].set_ylabel("master joint\nchange [deg]")
    joint_colours = ("#1f77b4", "#d62728", "#2ca02c")
    q0 = runs[0][2][0]
    for i, (label, t, q, qd) in enumerate(runs):
        for j, c in zip((0, 1, 2), joint_colours, strict=True):
            axes[1].plot(
                t,
                np.degrees(q[:, j] - q0[j]),
                color=c,
                linestyle=STYLES[i % len(STYLES)],
                linewidth=1.2,
                label=f"{label} A{j + 1}",
            )
        style = {
            "color": COLOURS[(i + 1) % len(COLOURS)],
            "linestyle": STYLES[i % len(STYLES)],
            "linewidth": 1.2,
            "label": f"{label} A6",
        }
        axes[2].plot(t, np.degrees(q[:, 5] - q0[5]), **style)
        axes[3].plot(t, np.degrees(qd[:, 5]), **style)
    lo, hi = axes[1].get_ylim()
    span = hi - lo
    for j, c in zip((0, 1, 2), joint_colours, strict=True):
        for lim in (limits.lower[j], limits.upper[j]):
            d = math.degrees(lim - q0[j])
            if lo - span <= d <= hi + span:
                axes[1].axhline(d, color=c, linestyle=":", linewidth=1.0, alpha=0.8)
                axes[1].annotate(
                    f"A{j + 1} soft limit",
                    (0.995, d),
                    xycoords=("axes fraction", "data"),
                    ha="right",
                    va="bottom",
                    fontsize=7,
                    color=c,
                )
    axes[1].set_ylabel("slave A1-A3\nchange [deg]")
    axes[1].legend(loc="upper left", fontsize=7, ncol=2)
    axes[2].set_ylabel("slave A6\nchange [deg]")
    vlim = math.degrees(limits.velocity[5])
    peak = max((float(np.max(np.abs(np.degrees(r[3][:, 5])))) for r in runs), default=0.0)
    if vlim <= 3.0 * max(peak, 1e-9):
        axes[3].axhline(vlim, color="r", linestyle="--", linewidth=0.8, label="A6 velocity limit")
        axes[3].axhline(-vlim, color="r", linestyle="--", linewidth=0.8)
    else:
        axes[3].annotate(
            f"A6 velocity limit +-{vlim:.0f} deg/s (off scale), peak {peak:.1f} deg/s",
            (0.995, 0.96),
            xycoords="axes fraction",
            ha="right",
            va="top",
            fontsize=8,
            color="r",
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"},
        )
    axes[3].set_ylabel("slave A6\nvelocity [deg/s]")
    for i, (label, t, u) in enumerate(unmet):
        axes[4].plot(
            t,
            np.maximum(u, 1e-6),
            color=COLOURS[(i + 1) % len(COLOURS)],
            linestyle=STYLES[i % len(STYLES)],
            linewidth=1.2,
            label=label,
        )
    axes[4].set_yscale("log")
    axes[4].set_ylim(1e-6, None)
    axes[4].set_ylabel("uncancelled momentum\n|(px, py, Lz)| [N s, N m s]")
    for ax in axes:
        ax.grid(True, alpha=0.3, which="both")
    for ax in (axes[0], axes[2], axes[3], axes[4]):
        ax.legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("time [s] (KRC clock)")
    _mark(axes, mark_t, "master starts")
    if limit_hit is not None:
        for ax in axes:
            ax.axvline(limit_hit[0], color="r", linewidth=1.0, alpha=0.6)
        axes[4].annotate(
            limit_hit[1],
            (limit_hit[0], 0.5),
            xycoords=("data", "axes fraction"),
            xytext=(6, 0),
            textcoords="offset points",
            fontsize=8,
            color="r",
            bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "none"},
        )
    return _finish(fig, path, title)


def sway_log_figure(
    runs: Sequence[tuple[str, Truth]], path: Path, title: str, mark_t: float | None = None
) -> Path:
    """Horizontal offset |xy| (mm) and |yaw| (mrad) on log scales: small residuals next to
    large uncompensated swings stay readable."""
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for i, (label, truth) in enumerate(runs):
        kw = {
            "color": COLOURS[i % len(COLOURS)],
            "linestyle": STYLES[i % len(STYLES)],
            "linewidth": 1.0,
            "label": label,
        }
        axes[0].plot(truth.t, np.maximum(truth.xy_mm, 1e-4), **kw)
        axes[1].plot(truth.t, np.maximum(np.abs(truth.yaw) * 1e3, 1e-5), **kw)
    axes[0].set_ylabel("platform |(x, y)| [mm]")
    axes[1].set_ylabel("platform |yaw| [mrad]")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3, which="both")
    axes[0].legend(loc="lower right", fontsize=9)
    axes[-1].set_xlabel("time [s]")
    _mark(axes, mark_t, "master starts")
    return _finish(fig, path, title)


def energy_figure(
    panels: Sequence[
        tuple[str, Sequence[tuple[str, FloatArray, FloatArray, float | None, float, float]]]
    ],
    path: Path,
    title: str,
) -> Path:
    """Oscillation energy (J, log scale), one panel per part (e.g. total, sway, yaw), one line
    per run, with the fitted exponential decay drawn over the span it was fitted on.

    ``panels``: (part name, [(label, t, energy, time constant or None, fit start, fit end)]).
    """
    fig, axes = plt.subplots(
        len(panels), 1, figsize=(10, 3.6 * len(panels)), sharex=True, squeeze=False
    )
    for ax, (part, runs) in zip(axes[:, 0], panels, strict=True):
        for i, (label, t, e, tau, since, until) in enumerate(runs):
            c = COLOURS[i % len(COLOURS)]
            text = label + ("  (no decay)" if tau is None else f"  (tau_E = {tau:.1f} s)")
            ax.plot(
                t,
                np.maximum(e, 1e-9),
                color=c,
                linestyle=STYLES[i % len(STYLES)],
                linewidth=1.2,
                label=text,
            )
            span = (t >= since) & (t <= until) & (e > 0)
            if tau is not None and np.count_nonzero(span) > 1:
                # The line through the span's log-mean energy at its mean time, slope -1/tau.
                ts = t[span]
                log_mid, t_mid = float(np.mean(np.log(e[span]))), float(np.mean(ts))
                ax.plot(
                    ts,
                    np.exp(log_mid - (ts - t_mid) / tau),
                    color=c,
                    linestyle=":",
                    linewidth=1.3,
                    alpha=0.9,
                )
        ax.set_yscale("log")
        ax.set_ylabel(f"{part} energy [J]")
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(loc="upper right", fontsize=8, title="dotted: exponential fit", title_fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    return _finish(fig, path, title)


def sweep_figure(
    panels: Sequence[
        tuple[
            str,
            str,
            Sequence[tuple[str, Sequence[float], Sequence[float | None], int, int]],
            float | None,
        ]
    ],
    path: Path,
    title: str,
    ylabel: str = "residual vs no control [%]",
) -> Path:
    """One panel per swept parameter: x the parameter, y what is left of the uncontrolled
    motion (100 % - reduction) on a log scale, so 99 % and 99.9 % reductions stay apart.

    ``panels``: (panel title, x label, [(curve label, xs, reductions (0..1), colour index,
    style index)], nominal x or None). Colour names the controller mode, style the quantity.
    """
    n = len(panels)
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.4 * cols, 4.0 * rows), squeeze=False)
    markers = ("o", "s", "^", "D")
    for k, (name, xlabel, curves, nominal) in enumerate(panels):
        ax = axes.flat[k]
        for label, xs, ys, colour, style in curves:
            pts = [(x, y) for x, y in zip(xs, ys, strict=True) if y is not None]
            if not pts:
                continue
            px, py = zip(*pts, strict=True)
            ax.plot(
                px,
                [max(100.0 * (1.0 - y), 1e-3) for y in py],
                color=COLOURS[(colour + 1) % len(COLOURS)],
                marker=markers[style % 4],
                linestyle=STYLES[style % len(STYLES)],
                linewidth=1.1,
                label=label,
            )
        if nominal is not None:
            ax.axvline(nominal, color="k", linewidth=0.8, alpha=0.4, linestyle=":")
            ax.annotate(
                "nominal",
                (nominal, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -12),
                textcoords="offset points",
                fontsize=7,
                alpha=0.7,
            )
        ax.axhline(100.0, color="k", linewidth=0.8, alpha=0.5)
        ax.set_yscale("log")
        ax.set_ylim(0.05, 200.0)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(loc="lower left", fontsize=8)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    return _finish(fig, path, title)


def link_figure(
    links: dict[str, tuple[FloatArray, FloatArray, FloatArray]],
    path: Path,
    title: str,
    late_us: float,
    cycle_ms: float,
) -> Path:
    """Link health from a recording: latency histogram, late replies over time, IPOC steps.

    ``links``: name -> (t [s], receive->send latency [us], IPOC [ms]) per packet.
    """
    fig, (ax_h, ax_l, ax_g) = plt.subplots(3, 1, figsize=(10, 10))
    for i, (name, (t, lat, ipoc)) in enumerate(links.items()):
        c = COLOURS[(i + 1) % len(COLOURS)]
        if lat.size == 0:
            continue
        pos = lat[lat > 0]
        if pos.size:
            bins = np.logspace(np.log10(max(pos.min(), 1.0)), np.log10(max(pos.max(), 10.0)), 60)
            ax_h.hist(
                pos,
                bins=bins,
                histtype="step",
                color=c,
                label=f"{name}: p50 {np.median(lat):.0f} us, "
                f"p99 {np.percentile(lat, 99):.0f} us, max {lat.max():.0f} us",
            )
        late = np.cumsum(lat > late_us)
        ax_l.step(t, late, where="post", color=c, label=f"{name}: {int(late[-1])} late")
        if ipoc.size > 1:
            steps = np.diff(ipoc.astype(np.int64))
            ax_g.plot(
                t[1:],
                steps,
                ".",
                markersize=2,
                color=c,
                label=f"{name}: {int(np.count_nonzero(steps > np.median(steps)))} gaps",
            )
    ax_h.axvline(
        late_us,
        color="r",
        linestyle="--",
        linewidth=0.8,
        label=f"late threshold {late_us / 1e3:.0f} ms",
    )
    ax_h.set_xscale("log")
    ax_h.set_yscale("log")
    ax_h.set_xlabel("receive -> send latency [us]")
    ax_h.set_ylabel("packets")
    ax_l.set_xlabel("time [s] (KRC clock)")
    ax_l.set_ylabel("late replies (cumulative)")
    # A count: with no late reply the axis would otherwise centre on zero with fractions.
    ax_l.set_ylim(0, max(ax_l.get_ylim()[1], 1.0))
    ax_l.yaxis.get_major_locator().set_params(integer=True)
    ax_g.axhline(cycle_ms, color="k", linestyle=":", linewidth=0.8, label=f"cycle {cycle_ms:g} ms")
    top = max(
        (float(np.diff(v[2].astype(np.int64)).max()) for v in links.values() if v[2].size > 1),
        default=cycle_ms,
    )
    ax_g.set_ylim(0.0, max(3.0 * cycle_ms, 1.1 * top))
    ax_l.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax_g.set_xlabel("time [s] (KRC clock)")
    ax_g.set_ylabel("IPOC step [ms]")
    for ax in (ax_h, ax_l, ax_g):
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize=8, loc="best")
    return _finish(fig, path, title)


def summary_figure(
    sway: dict[str, dict[str, float]], taus: dict[str, float | None], path: Path, title: str
) -> Path:
    """Bars: sway and yaw RMS per car-dusting variant (log), energy time constant per gain set."""
    fig, (ax_xy, ax_yaw, ax_tau) = plt.subplots(
        1, 3, figsize=(15, 5.2), gridspec_kw={"width_ratios": [2, 2, 1.3]}
    )
    names = list(sway)
    y = np.arange(len(names))
    colours = [COLOURS[i % len(COLOURS)] for i in range(len(names))]
    for ax, key, label in (
        (ax_xy, "rms_xy_mm", "platform sway (x, y) RMS [mm]"),
        (ax_yaw, "rms_yaw_mrad", "platform yaw RMS [mrad]"),
    ):
        # Dots, not bars: on a log axis a bar's length depends on where the axis starts.
        vals = [max(sway[n][key], 1e-5) for n in names]
        ax.scatter(vals, y, color=colours, s=60, zorder=3)
        for yi, v in zip(y, vals, strict=True):
            ax.annotate(f"{v:.3g}", (v, yi), xytext=(6, -3), textcoords="offset points", fontsize=8)
        ax.set_xscale("log")
        ax.set_xlim(
            10 ** math.floor(math.log10(min(vals))), 10 ** math.ceil(math.log10(max(vals)) + 0.3)
        )
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(label)
        ax.set_yticks(y, names if ax is ax_xy else [""] * len(names), fontsize=8)
        ax.invert_yaxis()
        ax.grid(True, axis="x", alpha=0.3, which="both")
    ax_xy.set_title("car dusting", fontsize=10)
    tnames = list(taus)
    ty = np.arange(len(tnames))
    tvals = [np.nan if taus[n] is None else float(taus[n]) for n in tnames]  # type: ignore[arg-type]
    ax_tau.barh(
        ty,
        np.nan_to_num(tvals, nan=0.0),
        color=[COLOURS[i % len(COLOURS)] for i in range(len(tnames))],
    )
    for yi, v in zip(ty, tvals, strict=True):
        ax_tau.annotate(
            "no decay" if not np.isfinite(v) else f"{v:.1f} s",
            (0 if not np.isfinite(v) else v, yi),
            xytext=(3, -3),
            textcoords="offset points",
            fontsize=8,
        )
    ax_tau.set_yticks(ty, tnames, fontsize=8)
    ax_tau.invert_yaxis()
    finite = [v for v in tvals if np.isfinite(v)]
    ax_tau.set_xlim(0.0, 1.25 * max(finite, default=1.0))
    ax_tau.set_xlabel("energy decay time constant [s]")
    ax_tau.set_title("initial swing, master at rest", fontsize=10)
    ax_tau.grid(True, axis="x", alpha=0.3)
    return _finish(fig, path, title)


def scatter_figure(
    xs: dict[str, Sequence[float]],
    ys: Sequence[float],
    bad: Sequence[bool],
    path: Path,
    title: str,
    ylabel: str,
) -> Path:
    """One panel per drawn parameter: each run's outcome against that parameter's value (log
    y); runs marked ``bad`` (faulted, broke off, limit hit) in red, so their cause stands out."""
    n = len(xs)
    cols = min(3, n) or 1
    rows = max(1, math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    y = np.maximum(np.asarray(ys, dtype=float), 1e-6)
    red = np.asarray(bad, dtype=bool)
    for ax, (name, x) in zip(axes.flat, xs.items(), strict=False):
        xv = np.asarray(x, dtype=float)
        ax.scatter(xv[~red], y[~red], s=18, color=COLOURS[1], label="clean run")
        if red.any():
            ax.scatter(xv[red], y[red], s=28, color=COLOURS[2], marker="x", label="problem")
        ax.set_yscale("log")
        ax.set_xlabel(name)
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=8)
    return _finish(fig, path, title)
