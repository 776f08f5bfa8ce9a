"""The paper's Figures 3–11 (§4, SPEC §5) drawn from a run's traces table as PNG files."""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from common.errors import TelerehabError

Array = npt.NDArray[np.float64]

logger = logging.getLogger(__name__)

# [in] figure size and [dpi] resolution: 960 x 720 px
FIGSIZE_IN = (8.0, 6.0)
DPI = 120
# the most processes that draw a run's figures (make_figures): on two CPUs, two took 7.0-7.6 s
# where one took 11.3-12.7 s (a 10 s run's traces, a slow VM; the helper's start-up, ~1 s,
# overlaps the drawing here)
MAX_PROCESSES = 4
# how long a helper may take to draw its share before it is killed (and the share drawn
# here) [s]
HELPER_TIMEOUT_S = 600.0
# the key of the helpers' Arrow file metadata that carries H and the title suffix
HELPER_META_KEY = "telerehab.figures"
# points per plotted line; longer runs are reduced to a min/max envelope so spikes survive
MAX_POINTS = 20_000
# [s] the initial transient: zoom panels show it, clipped axes leave it off scale
ZOOM_S = 0.5
STEADY_FROM_S = 0.2
# [s] metrics windows of SPEC §5 / §7 quoted in the error figure
MAX_ERROR_AFTER_S = 5.0
# relative band around the true H drawn in Fig. 8 (SPEC §5: within 5 % by t = 10 s)
H_BAND = 0.05

JOINTS = (1, 2)
JOINT_NAMES = {1: "upper arm (joint 1)", 2: "forearm (joint 2)"}
AXES_XY = ("x", "y")

# The paper's convention: red solid = ideal / reference, black dotted = actual / estimate.
IDEAL: dict[str, Any] = {"color": "red", "linestyle": "-", "linewidth": 1.2}
ACTUAL: dict[str, Any] = {"color": "black", "linestyle": ":", "linewidth": 1.6}
# a lone measured signal with nothing to compare against
SIGNAL: dict[str, Any] = {"color": "black", "linestyle": "-", "linewidth": 0.9}
# a secondary signal (the disturbance d alone in Fig. 11)
OTHER: dict[str, Any] = {"color": "tab:blue", "linestyle": "-", "linewidth": 0.8, "alpha": 0.7}
ZERO: dict[str, Any] = {"color": "red", "linestyle": "-", "linewidth": 0.8}
# an error signal: dense spikes read better solid than dotted
ERROR: dict[str, Any] = {"color": "black", "linestyle": "-", "linewidth": 0.7}

FIGURE_FILES = (
    "fig03_tracking_overview.png",
    "fig04_position_tracking.png",
    "fig05_speed_tracking.png",
    "fig06_tracking_errors.png",
    "fig07_control_torques.png",
    "fig08_H_estimate.png",
    "fig09_contact_force.png",
    "fig10_model_uncertainty.png",
    "fig11_disturbance_estimate.png",
)


def _per_joint(*patterns: str) -> tuple[str, ...]:
    return tuple(p.format(j=j) for p in patterns for j in JOINTS)


def _per_axis(*patterns: str) -> tuple[str, ...]:
    return tuple(p.format(a=a) for p in patterns for a in AXES_XY)


REQUIRED_COLUMNS: tuple[str, ...] = (
    "t_s",
    *_per_joint(
        "master.q{j}_rad",
        "master.qd{j}_rad",
        "master.dq{j}_radps",
        "master.dqd{j}_radps",
        "master.tau{j}_Nm",
        "master.What_sigma{j}_Nm",
        "master.Delta{j}_Nm",
        "master.d{j}_Nm",
    ),
    *_per_axis("slave.Hhat_{a}_kg", "slave.fe_{a}_N"),
)


class TraceColumnError(TelerehabError, KeyError):
    """The traces table lacks columns the figures need; the message names them."""

    def __str__(self) -> str:
        # KeyError would repr() the message, quotes and all
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True, slots=True)
class _Traces:
    """The required columns as float arrays, time first."""

    t: Array
    columns: dict[str, Array]

    def __getitem__(self, name: str) -> Array:
        return self.columns[name]

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])


def _load(table: pa.Table) -> _Traces:
    """Check the table has every required column and turn them into float64 arrays."""
    missing = [name for name in REQUIRED_COLUMNS if name not in table.column_names]
    if missing:
        raise TraceColumnError(
            f"traces table lacks column(s) {', '.join(missing)} needed for Figs. 3–11"
        )
    if table.num_rows < 2:
        raise ValueError(f"traces table has {table.num_rows} row(s); figures need at least 2")
    columns: dict[str, Array] = {}
    for name in REQUIRED_COLUMNS:
        try:
            # nulls become NaN, which matplotlib leaves as gaps
            values = table.column(name).cast(pa.float64()).to_numpy()
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
            raise ValueError(f"traces column {name!r} is not numeric: {exc}") from exc
        columns[name] = np.asarray(values, dtype=np.float64)
    t = columns["t_s"]
    if not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
        raise ValueError("traces column 't_s' must be finite and strictly increasing")
    return _Traces(t=t, columns=columns)


def _check_H_true(H_true: Sequence[float]) -> tuple[float, float]:
    values = tuple(float(h) for h in H_true)
    if len(values) != 2 or not all(math.isfinite(h) and h > 0 for h in values):
        raise ValueError(f"H_true must be two finite positive masses in kg, got {H_true!r}")
    return values[0], values[1]


# --------------------------------------------------------------------------- helpers


def _decimate(t: Array, y: Array, max_points: int = MAX_POINTS) -> tuple[Array, Array]:
    """At most about `max_points` samples: the min and max of each bucket, in time order."""
    n = t.size
    if n <= max_points:
        return t, y
    k = math.ceil(n / (max_points // 2))
    m = n // k * k
    buckets = y[:m].reshape(-1, k)
    base = np.arange(buckets.shape[0]) * k
    i_min = base + np.argmin(np.where(np.isnan(buckets), np.inf, buckets), axis=1)
    i_max = base + np.argmax(np.where(np.isnan(buckets), -np.inf, buckets), axis=1)
    idx = np.unique(np.concatenate([i_min, i_max, np.arange(m, n)]))
    return t[idx], y[idx]


def _window(t: Array, t0: float, t1: float) -> slice:
    return slice(int(np.searchsorted(t, t0, "left")), int(np.searchsorted(t, t1, "right")))


def _plot(ax: Axes, t: Array, y: Array, style: dict[str, Any], label: str | None = None) -> None:
    td, yd = _decimate(t, y)
    ax.plot(td, yd, label=label, **style)


def _new_figure(title: str, suffix: str) -> Figure:
    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(f"{title}{suffix}", fontsize=12)
    return fig


def _legend(fig: Figure, handles: Sequence[Line2D]) -> None:
    """One legend for the whole figure, below the panels, so it never hides a curve."""
    fig.legend(
        handles=list(handles),
        loc="outside lower center",
        ncols=len(handles),
        fontsize=9,
        frameon=False,
    )


def _handle(style: dict[str, Any], label: str) -> Line2D:
    return Line2D([], [], label=label, **style)


def _finish_time_axis(ax: Axes, t: Array, *, label: bool = True) -> None:
    ax.set_xlim(float(t[0]), float(t[-1]))
    if label:
        ax.set_xlabel("time t [s]")
    ax.grid(True, linewidth=0.4, alpha=0.5)


# room for the off-scale peak's note beyond the steady range, as a fraction of that range
NOTE_BAND = 0.16


def _clip_to_steady(
    ax: Axes, t: Array, series: Sequence[Array], unit: str, steady_from_s: float = STEADY_FROM_S
) -> None:
    """Limit the y axis to the post-transient range and annotate the clipped initial peak.

    Does nothing unless the transient peak would squash the rest of the curve (it is more
    than half the steady range beyond it).
    """
    steady = t >= t[0] + steady_from_s
    if np.count_nonzero(steady) < 2:
        return
    tail = np.concatenate([y[steady] for y in series])
    tail = tail[np.isfinite(tail)]
    whole = np.concatenate(series)
    finite = np.isfinite(whole)
    if tail.size == 0 or not np.any(finite):
        return
    lo, hi = float(tail.min()), float(tail.max())
    span = max(hi - lo, 1e-9 * max(abs(lo), abs(hi), 1.0))
    full_lo, full_hi = float(whole[finite].min()), float(whole[finite].max())
    if full_hi <= hi + 0.5 * span and full_lo >= lo - 0.5 * span:
        return
    pad = 0.08 * span
    best_excess, best_t, best_y = -np.inf, 0.0, 0.0
    for y in series:
        excess = np.maximum(y - hi, lo - y)
        excess = np.where(np.isfinite(excess), excess, -np.inf)
        i = int(np.argmax(excess))
        if excess[i] > best_excess:
            best_excess, best_t, best_y = float(excess[i]), float(t[i]), float(y[i])
    above = best_y > hi
    # a band beyond the steady range on the peak's side holds the note: it covers no curve
    band = NOTE_BAND * span
    ax.set_ylim(lo - pad - (0 if above else band), hi + pad + (band if above else 0))
    edge = hi + pad + band if above else lo - pad - band
    ax.annotate(
        f"peak {best_y:.3g} {unit} at t = {best_t:.3f} s (off scale)",
        xy=(best_t, edge),
        xycoords="data",
        xytext=(0.06, 0.975 if above else 0.025),
        textcoords="axes fraction",
        va="top" if above else "bottom",
        fontsize=8,
        arrowprops={"arrowstyle": "->", "color": "0.3", "linewidth": 0.8},
        annotation_clip=False,
        bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "edgecolor": "0.7", "alpha": 0.9},
    )


def _zoom_panel(
    ax: Axes,
    t: Array,
    curves: Sequence[tuple[Array, dict[str, Any]]],
    window: tuple[float, float],
    title: str,
    ylabel: str,
) -> None:
    """A detail panel: the same curves, at full scale, on a short time window."""
    t0, t1 = window
    w = _window(t, t0, t1)
    for y, style in curves:
        ax.plot(t[w], y[w], **style)
    ax.set_xlim(t0, t1)
    ax.set_title(title, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=8, labelpad=1)
    ax.grid(True, linewidth=0.4, alpha=0.5)


def _first_reversal(t: Array, d: Array, after_s: float) -> float | None:
    """Time of the first sign change of d after `after_s` (a velocity reversal), if any."""
    w = _window(t, t[0] + after_s, float(t[-1]))
    s = np.sign(d[w])
    flips = np.nonzero((s[1:] != s[:-1]) & (s[1:] != 0) & (s[:-1] != 0))[0]
    if flips.size == 0:
        return None
    return float(t[w][flips[0] + 1])


def _start_window(t: Array, span_s: float = ZOOM_S) -> tuple[float, float]:
    """The first `span_s` of the run (at most half of it)."""
    return float(t[0]), float(t[0]) + min(span_s, 0.5 * (float(t[-1]) - float(t[0])))


def _text_box(ax: Axes, text: str, loc: str = "lower right") -> None:
    x, ha = (0.98, "right") if "right" in loc else (0.02, "left")
    y, va = (0.04, "bottom") if "lower" in loc else (0.96, "top")
    ax.text(
        x,
        y,
        text,
        transform=ax.transAxes,
        ha=ha,
        va=va,
        fontsize=7.5,
        bbox={"boxstyle": "round,pad=0.25", "facecolor": "white", "edgecolor": "0.7", "alpha": 0.9},
    )


# --------------------------------------------------------------------------- figures


def _fig03_overview(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    fig = _new_figure("Fig. 3 — Position and speed tracking overview", suffix)
    grid = fig.add_gridspec(2, 3)
    ax_q = fig.add_subplot(grid[0, :2])
    ax_dq = fig.add_subplot(grid[1, :2], sharex=ax_q)
    # joint 2 drawn dashed / dash-dot so the joints stay apart where they differ
    second = {"linestyle": "--"}, {"linestyle": "-."}
    for ax, actual, ideal, name, unit in (
        (ax_q, "master.q{j}_rad", "master.qd{j}_rad", "q", "rad"),
        (ax_dq, "master.dq{j}_radps", "master.dqd{j}_radps", r"\dot q", "rad/s"),
    ):
        for j in JOINTS:
            ideal_style = IDEAL | (second[0] if j == 2 else {})
            actual_style = ACTUAL | (second[1] if j == 2 else {})
            _plot(ax, tr.t, tr[ideal.format(j=j)], ideal_style)
            _plot(ax, tr.t, tr[actual.format(j=j)], actual_style)
        ax.set_ylabel(rf"${name}_1$, ${name}_2$ [{unit}]")
        _finish_time_axis(ax, tr.t, label=ax is ax_dq)
    ax_q.set_title("position", fontsize=9)
    ax_dq.set_title("speed", fontsize=9)
    ax_q.tick_params(labelbottom=False)
    # phase portraits: the ideal is a closed orbit, the actual state is pulled onto it
    for row, j in enumerate(JOINTS):
        ax = fig.add_subplot(grid[row, 2])
        # in the joint's own styles, as the legend shows them
        ideal_style = IDEAL | (second[0] if j == 2 else {})
        actual_style = ACTUAL | (second[1] if j == 2 else {})
        ax.plot(*_phase(tr, f"master.qd{j}_rad", f"master.dqd{j}_radps"), **ideal_style)
        ax.plot(*_phase(tr, f"master.q{j}_rad", f"master.dq{j}_radps"), **actual_style)
        ax.plot(tr[f"master.q{j}_rad"][0], tr[f"master.dq{j}_radps"][0], "ko", markersize=3)
        ax.set_xlabel(rf"$q_{j}$ [rad]")
        ax.set_ylabel(rf"$\dot q_{j}$ [rad/s]")
        ax.set_title(f"phase plane, joint {j}", fontsize=9)
        ax.grid(True, linewidth=0.4, alpha=0.5)
    _legend(
        fig,
        [
            _handle(IDEAL, "ideal, joint 1"),
            _handle(IDEAL | second[0], "ideal, joint 2"),
            _handle(ACTUAL, "actual, joint 1"),
            _handle(ACTUAL | second[1], "actual, joint 2"),
        ],
    )
    return fig


def _phase(tr: _Traces, q: str, dq: str) -> tuple[Array, Array]:
    step = max(1, tr.t.size // MAX_POINTS)
    return tr[q][::step], tr[dq][::step]


def _tracking_figure(
    tr: _Traces,
    title: str,
    suffix: str,
    signals: tuple[str, str],
    symbol: str,
    unit: str,
    zoom_s: float,
) -> Figure:
    """Per joint: the whole run on the left, the initial transient at full scale on the right."""
    fig = _new_figure(title, suffix)
    axes = fig.subplots(2, 2, width_ratios=[3, 1], squeeze=False)
    actual, ideal = signals
    window = _start_window(tr.t, zoom_s)
    for row, j in enumerate(JOINTS):
        ax, ax_zoom = axes[row]
        y_ideal, y_actual = tr[ideal.format(j=j)], tr[actual.format(j=j)]
        _plot(ax, tr.t, y_ideal, IDEAL)
        _plot(ax, tr.t, y_actual, ACTUAL)
        ylabel = rf"${symbol}_{j}$ [{unit}]"
        ax.set_ylabel(ylabel)
        ax.set_title(JOINT_NAMES[j], fontsize=9)
        _finish_time_axis(ax, tr.t, label=row == 1)
        _zoom_panel(
            ax_zoom,
            tr.t,
            [(y_ideal, IDEAL), (y_actual, ACTUAL)],
            window,
            f"start, first {window[1] - window[0]:.2g} s",
            ylabel,
        )
        if row == 1:
            ax_zoom.set_xlabel("time t [s]")
    _legend(fig, [_handle(IDEAL, f"ideal ${symbol}_d$"), _handle(ACTUAL, f"actual ${symbol}$")])
    return fig


def _fig04_position(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    # the position transient is ~1e-2 rad and over in ~0.1 s: a short window shows it
    return _tracking_figure(
        tr,
        "Fig. 4 — Position tracking",
        suffix,
        ("master.q{j}_rad", "master.qd{j}_rad"),
        "q",
        "rad",
        zoom_s=0.2,
    )


def _fig05_speed(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    return _tracking_figure(
        tr,
        "Fig. 5 — Speed tracking",
        suffix,
        ("master.dq{j}_radps", "master.dqd{j}_radps"),
        r"\dot q",
        "rad/s",
        zoom_s=ZOOM_S,
    )


def _fig06_errors(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    fig = _new_figure("Fig. 6 — Tracking errors", suffix)
    axes = fig.subplots(3, 2, sharex=True, squeeze=False)
    t = tr.t
    tail = t >= t[0] + 0.5 * tr.duration_s
    late = t >= t[0] + MAX_ERROR_AFTER_S
    steady = t >= t[0] + STEADY_FROM_S
    for col, j in enumerate(JOINTS):
        e = tr[f"master.q{j}_rad"] - tr[f"master.qd{j}_rad"]
        de = tr[f"master.dq{j}_radps"] - tr[f"master.dqd{j}_radps"]
        ax_e, ax_de, ax_log = axes[:, col]
        for ax, y, name, unit in ((ax_e, e, "e", "rad"), (ax_de, de, r"\dot e", "rad/s")):
            ax.axhline(0.0, **ZERO)
            _plot(ax, t, y, ERROR)
            _clip_to_steady(ax, t, [y], unit)
            ax.set_ylabel(rf"${name}_{j}$ [{unit}]")
            _finish_time_axis(ax, t, label=False)
            stats = f"RMS(t ≥ T/2) {_rms(y[tail]):.2g}"
            if np.any(late):
                stats += f", max|·|(t ≥ {MAX_ERROR_AFTER_S:g} s) {np.nanmax(np.abs(y[late])):.2g}"
            ax.set_title(f"{stats} {unit}", fontsize=8)
        # log scale shows the steady error next to the transient it is 10-1000x below
        _plot(ax_log, t, np.abs(e), ERROR, label=rf"$|e_{j}|$ [rad]")
        # grey below black: the |e| spikes stay visible where the two overlap
        _plot(
            ax_log, t, np.abs(de), ERROR | {"color": "0.6", "zorder": 1},
            label=rf"$|\dot e_{j}|$ [rad/s]",
        )  # fmt: skip
        ax_log.set_yscale("log")
        _log_limits(ax_log, np.abs(np.concatenate([e, de])), np.concatenate([steady, steady]))
        ax_log.set_ylabel("|error| (log)")
        ax_log.legend(loc="upper right", fontsize=7.5, ncols=2, framealpha=0.9)
        _finish_time_axis(ax_log, t)
    for col, j in enumerate(JOINTS):
        axes[0, col].annotate(
            JOINT_NAMES[j],
            xy=(0.5, 1.0),
            xycoords="axes fraction",
            xytext=(0, 16),
            textcoords="offset points",
            ha="center",
            va="bottom",
            fontsize=10,
        )
    _legend(fig, [_handle(ZERO, "ideal (zero error)"), _handle(ERROR, "actual error")])
    return fig


def _log_limits(ax: Axes, magnitude: Array, steady: npt.NDArray[np.bool_]) -> None:
    """Log y range from the peak down to the typical steady-state floor (not the zero dips)."""
    finite = np.isfinite(magnitude) & (magnitude > 0)
    if not np.any(finite):
        return
    top = float(magnitude[finite].max())
    floor_values = magnitude[finite & steady]
    floor = float(np.percentile(floor_values, 5)) if floor_values.size else top * 1e-4
    bottom = 10.0 ** math.floor(math.log10(max(floor, top * 1e-8)))
    ax.set_ylim(bottom, top * 2.0)


def _rms(y: Array) -> float:
    y = y[np.isfinite(y)]
    return float(np.sqrt(np.mean(y**2))) if y.size else math.nan


def _fig07_torques(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    fig = _new_figure("Fig. 7 — Control torques", suffix)
    axes = fig.subplots(2, 2, width_ratios=[3, 1], squeeze=False)
    window = _start_window(tr.t)
    for row, j in enumerate(JOINTS):
        ax, ax_zoom = axes[row]
        tau = tr[f"master.tau{j}_Nm"]
        _plot(ax, tr.t, tau, SIGNAL)
        _clip_to_steady(ax, tr.t, [tau], "N·m")
        ylabel = rf"$\tau_{j}$ [N·m]"
        ax.set_ylabel(ylabel)
        ax.set_title(JOINT_NAMES[j], fontsize=9)
        _finish_time_axis(ax, tr.t, label=row == 1)
        _zoom_panel(
            ax_zoom,
            tr.t,
            [(tau, SIGNAL)],
            window,
            f"start, full scale, first {window[1] - window[0]:.2g} s",
            ylabel,
        )
        if row == 1:
            ax_zoom.set_xlabel("time t [s]")
    _legend(fig, [_handle(SIGNAL, r"control torque $\tau = u + M\ddot q_d + C\dot q_d + G$")])
    return fig


def _fig08_H(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    fig = _new_figure("Fig. 8 — Impedance inertia estimate $\\hat H$", suffix)
    axes = fig.subplots(2, 1, sharex=True, squeeze=False)[:, 0]
    t = tr.t
    for ax, axis, h in zip(axes, AXES_XY, H_true, strict=True):
        H_hat = tr[f"slave.Hhat_{axis}_kg"]
        if not np.any(np.isfinite(H_hat)):
            ax.axhline(h, **IDEAL)
            ax.set_ylabel(rf"$\hat H_{axis}$ [kg]")
            _finish_time_axis(ax, t, label=axis == "y")
            _text_box(ax, "no estimate: Ĥ is not adapted by the joint-space slave", "center")
            continue
        ax.axhspan(h * (1 - H_BAND), h * (1 + H_BAND), color="red", alpha=0.08, linewidth=0)
        ax.axhline(h, **IDEAL)
        _plot(ax, t, H_hat, ACTUAL)
        ax.set_ylabel(rf"$\hat H_{axis}$ [kg]")
        ax.set_title(f"{axis} axis", fontsize=9)
        _finish_time_axis(ax, t, label=axis == "y")
        outside = np.nonzero(~(np.abs(H_hat - h) <= H_BAND * h))[0]
        if outside.size == 0:
            note = f"within ±{H_BAND:.0%} throughout"
        elif outside[-1] + 1 < t.size:
            t_in = float(t[outside[-1] + 1])
            note = f"within ±{H_BAND:.0%} of H from t = {t_in:.2f} s"
            ax.axvline(t_in, color="0.5", linestyle="--", linewidth=0.7)
        else:
            note = f"not within ±{H_BAND:.0%} of H by the end"
        _text_box(ax, f"{note}\nfinal $\\hat H$ = {H_hat[-1]:.3f} kg (H = {h:g} kg)")
    _legend(
        fig,
        [
            _handle(IDEAL, "true H"),
            _handle(ACTUAL, r"estimate $\hat H$"),
            Line2D([], [], color="red", alpha=0.15, linewidth=6, label=f"±{H_BAND:.0%} band"),
        ],
    )
    return fig


def _fig09_contact(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    fig = _new_figure("Fig. 9 — Contact force between slave arm and patient", suffix)
    axes = fig.subplots(3, 1, sharex=True, squeeze=False)[:, 0]
    t = tr.t
    fx, fy = tr["slave.fe_x_N"], tr["slave.fe_y_N"]
    magnitude = np.hypot(fx, fy)
    for ax, y, label, title in (
        (axes[0], fx, r"$f_{e,x}$ [N]", "x axis"),
        (axes[1], fy, r"$f_{e,y}$ [N]", "y axis"),
        (axes[2], magnitude, r"$\|f_e\|$ [N]", "magnitude"),
    ):
        ax.axhline(0.0, color="0.6", linewidth=0.6)
        _plot(ax, t, y, SIGNAL)
        ax.set_ylabel(label)
        ax.set_title(title, fontsize=9)
        _finish_time_axis(ax, t, label=ax is axes[2])
    if np.any(np.isfinite(magnitude)):
        i = int(np.nanargmax(magnitude))
        axes[2].plot(t[i], magnitude[i], "o", color="red", markersize=4)
        axes[2].set_ylim(0.0, max(float(magnitude[i]) * 1.3, 1e-9))
        _text_box(
            axes[2], f"peak {magnitude[i]:.1f} N at t = {t[i]:.2f} s (red dot)", loc="upper right"
        )
    _legend(fig, [_handle(SIGNAL, r"contact force $f_e$ of the patient on the slave end-effector")])
    return fig


def _fig10_uncertainty(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    fig = _new_figure(r"Fig. 10 — Model uncertainty $\Delta$", suffix)
    axes = fig.subplots(2, 1, sharex=True, squeeze=False)[:, 0]
    for ax, j in zip(axes, JOINTS, strict=True):
        ax.axhline(0.0, color="0.6", linewidth=0.6)
        _plot(ax, tr.t, tr[f"master.Delta{j}_Nm"], SIGNAL)
        ax.set_ylabel(rf"$\Delta_{j}$ [N·m]")
        ax.set_title(JOINT_NAMES[j], fontsize=9)
        _finish_time_axis(ax, tr.t, label=j == 2)
    _legend(fig, [_handle(SIGNAL, r"model uncertainty $\Delta(q, \dot q)$")])
    return fig


def _fig11_disturbance(tr: _Traces, H_true: tuple[float, float], suffix: str) -> Figure:
    fig = _new_figure(
        r"Fig. 11 — Disturbance $d$ and RBF estimate $\hat W\sigma$ of "
        r"$D = \Delta + d$",
        suffix,
    )
    axes = fig.subplots(2, 2, width_ratios=[3, 1], squeeze=False)
    t = tr.t
    for row, j in enumerate(JOINTS):
        ax, ax_zoom = axes[row]
        d = tr[f"master.d{j}_Nm"]
        D = tr[f"master.Delta{j}_Nm"] + d
        W_sigma = tr[f"master.What_sigma{j}_Nm"]
        curves = [(d, OTHER), (D, IDEAL), (W_sigma, ACTUAL)]
        for y, style in curves:
            _plot(ax, t, y, style)
        _clip_to_steady(ax, t, [D, W_sigma], "N·m")
        ylabel = rf"$d_{j}$, $D_{j}$, $(\hat W\sigma)_{j}$ [N·m]"
        ax.set_ylabel(ylabel)
        rms = _rms((D - W_sigma)[t >= t[0] + 0.5 * tr.duration_s])
        ax.set_title(
            f"{JOINT_NAMES[j]} — RMS(D − $\\hat W\\sigma$), t ≥ T/2: {rms:.1f} N·m", fontsize=9
        )
        _finish_time_axis(ax, t, label=row == 1)
        # at a velocity reversal sgn(q̇) steps by 2·30 N·m: the network can only follow smoothly
        t_rev = _first_reversal(t, d, after_s=max(STEADY_FROM_S, 0.05 * tr.duration_s))
        if t_rev is None:
            window, label = _start_window(t), "start"
        else:
            half = min(0.15, 0.1 * tr.duration_s)
            window = (max(float(t[0]), t_rev - half), min(float(t[-1]), t_rev + half))
            label = f"reversal at t ≈ {t_rev:.2f} s"
        _zoom_panel(ax_zoom, t, curves, window, label, ylabel)
        if row == 1:
            ax_zoom.set_xlabel("time t [s]")
    _legend(
        fig,
        [
            _handle(OTHER, r"disturbance $d$"),
            _handle(IDEAL, r"lumped $D = \Delta + d$"),
            _handle(ACTUAL, r"RBF estimate $\hat W\sigma$"),
        ],
    )
    return fig


_Builder = Callable[[_Traces, tuple[float, float], str], Figure]

_BUILDERS: tuple[tuple[str, _Builder], ...] = tuple(
    zip(
        FIGURE_FILES,
        (
            _fig03_overview,
            _fig04_position,
            _fig05_speed,
            _fig06_errors,
            _fig07_torques,
            _fig08_H,
            _fig09_contact,
            _fig10_uncertainty,
            _fig11_disturbance,
        ),
        strict=True,
    )
)


JOINT_FIGURE = "fig12_joint_slave_tracking.png"
JOINT_COLUMNS = tuple(
    f"slave.{c}{j}_{u}"
    for c, u in (("qs", "rad"), ("qr", "rad"), ("dqs", "radps"), ("dqr", "radps"), ("taus", "Nm"))
    for j in JOINTS
)


def _joint_traces(table: pa.Table) -> dict[str, Array] | None:
    """The joint-space slave's columns, or None for a task-space slave (NaN there)."""
    if any(name not in table.column_names for name in JOINT_COLUMNS):
        return None
    cols = {
        name: np.asarray(table.column(name).cast(pa.float64()).to_numpy(), dtype=np.float64)
        for name in (*JOINT_COLUMNS, "t_s")
    }
    return cols if np.isfinite(cols["slave.qr1_rad"][0]) else None


def _fig12_joint(cols: dict[str, Array], suffix: str) -> Figure:
    """The joint-space slave: q_s against q_r = IK(x_m), q̇_s against q̇_r, |q_s - q_r| and
    the torques, per joint."""
    fig = _new_figure("Fig. 12 — Joint-space slave tracking IK($x_m$)", suffix)
    axes = fig.subplots(4, 2, sharex=True, squeeze=False)
    t = cols["t_s"]
    for col, j in enumerate(JOINTS):
        qs, qr = cols[f"slave.qs{j}_rad"], cols[f"slave.qr{j}_rad"]
        ax = axes[0][col]
        _plot(ax, t, qr, IDEAL)
        _plot(ax, t, qs, ACTUAL)
        ax.set_ylabel(rf"$q_{{s{j}}}$ [rad]")
        ax.set_title(JOINT_NAMES[j], fontsize=9)
        ax = axes[1][col]
        _plot(ax, t, cols[f"slave.dqr{j}_radps"], IDEAL)
        _plot(ax, t, cols[f"slave.dqs{j}_radps"], ACTUAL)
        ax.set_ylabel(rf"$\dot q_{{s{j}}}$ [rad/s]")
        ax = axes[2][col]
        err = np.abs(qs - qr)
        _plot(ax, t, np.maximum(err, 1e-9), ERROR)
        ax.set_yscale("log")
        ax.set_ylabel(rf"$|q_{{s{j}}} - q_{{r{j}}}|$ [rad]")
        tail = t >= t[-1] / 2.0
        _text_box(ax, f"RMS over t >= T/2: {_rms(err[tail]):.2e} rad", "upper right")
        ax = axes[3][col]
        _plot(ax, t, cols[f"slave.taus{j}_Nm"], SIGNAL)
        ax.set_ylabel(rf"$\tau_{{s{j}}}$ [N·m]")
        _finish_time_axis(ax, t)
    if float(np.min(cols["slave.qr2_rad"])) * float(np.max(cols["slave.qr2_rad"])) >= 0.0:
        _text_box(
            axes[0][1],
            f"elbow reference stays on one branch: |q_r2| >= "
            f"{float(np.min(np.abs(cols['slave.qr2_rad']))):.3f} rad",
            "lower right",
        )
    _legend(fig, [_handle(IDEAL, "reference IK($x_m$)"), _handle(ACTUAL, "slave arm")])
    return fig


def make_figures(
    table: pa.Table,
    out_dir: Path,
    *,
    H_true: tuple[float, float],
    title_suffix: str = "",
    processes: int | None = None,
) -> list[Path]:
    """Write the paper's Figs. 3–11 as PNGs into `out_dir` (created) and return their paths.

    `table` is a run's traces (`t_s`, `master.*`, `slave.*`; see REQUIRED_COLUMNS), `H_true`
    the slave's true inertia per task axis [kg], `title_suffix` is appended to every title
    (e.g. " — delay 50 ms"). Raises TraceColumnError (a KeyError) naming any missing column,
    ValueError for an unusable table or H_true. Uses the Agg canvas only, no pyplot state.

    The figures are drawn by up to `processes` processes, this one included (None: one per
    usable CPU, up to MAX_PROCESSES, or only this one if it changed matplotlib's rcParams;
    1: all here): each takes ~1 s of CPU, most of it matplotlib's text layout, and the PNGs
    are the same whoever draws them.
    """
    out_dir = Path(out_dir)
    drawing = _Drawing.of(table, H_true, title_suffix, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [name for name, _ in _BUILDERS] + ([JOINT_FIGURE] if drawing.joint is not None else [])
    if drawing.joint is None:  # not an earlier joint-space run's figure beside these
        (out_dir / JOINT_FIGURE).unlink(missing_ok=True)
    n = _processes(processes, len(names))
    # figure i is drawn by process i mod n: this one draws share 0 while the others start
    shares = [names[i::n] for i in range(n)]
    if n == 1:
        drawing.draw(shares[0])
    else:
        _draw_with_helpers(shares, drawing)
    paths = [out_dir / name for name in names]
    logger.info("wrote %d figures to %s", len(paths), out_dir)
    return paths


def _processes(asked: int | None, figures: int) -> int:
    """How many processes draw `figures` figures (see make_figures)."""
    if asked is not None:
        if asked < 1:
            raise ValueError(f"processes must be at least 1, got {asked}")
        return min(asked, figures)
    if _rc_changed():
        return 1  # helpers would draw with the matplotlibrc settings, not this process's
    return max(1, min(len(os.sched_getaffinity(0)), MAX_PROCESSES, figures))


def _rc_changed() -> bool:
    """Whether this process changed matplotlib's rcParams from what its matplotlibrc gives."""
    import matplotlib as mpl

    # (the backend is left out: pyplot resolves it on import, and the figures use Agg anyway)
    now, given = dict(mpl.rcParams), dict(mpl.rc_params())
    return any(now[k] != given.get(k) for k in now if k != "backend")


def _draw_with_helpers(shares: Sequence[Sequence[str]], drawing: _Drawing) -> None:
    """Share 0 drawn here, each other share by a `python -m telerehab.figures` of its own;
    the share of a helper that fails is drawn here after all (with a warning).

    Plain child processes, not multiprocessing's: those re-import the caller's main module
    (a script without a main guard, or one read from stdin, would break them), and forked
    ones would inherit the caller's threads' locks. They get the loaded columns (float64)
    as an Arrow file, H and the suffix in its metadata.
    """
    import json
    import subprocess
    import sys
    import tempfile

    out_dir, joint = drawing.out_dir, drawing.joint
    columns = {**(joint or {}), **drawing.traces.columns}
    # (the joint columns go only with a joint slave: the helpers find them, or not, as here)
    meta = {HELPER_META_KEY: json.dumps({"H": list(drawing.H), "suffix": drawing.suffix})}
    table = pa.table(columns).replace_schema_metadata(meta)
    # the helpers import this package from where this process found it
    root = str(Path(__file__).resolve().parent.parent)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
    }
    path: str | None = None
    helpers: list[tuple[Sequence[str], subprocess.Popen[str] | None]] = []
    try:
        with tempfile.NamedTemporaryFile(
            dir=out_dir, prefix=".traces-", suffix=".arrow", delete=False
        ) as file:
            path = file.name
            with pa.ipc.new_file(file, table.schema) as writer:
                writer.write_table(table)
        for share in shares[1:]:
            cmd = [sys.executable, "-m", "telerehab.figures", path, str(out_dir), *share]
            try:
                helper = subprocess.Popen(
                    cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env
                )
            except OSError as exc:
                logger.warning("could not start a helper to draw figures (%s); drawn here", exc)
                helper = None
            helpers.append((share, helper))
        drawing.draw(shares[0])
        for share, helper in helpers:
            if helper is not None:
                try:
                    _, err = helper.communicate(timeout=HELPER_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    helper.kill()
                    _, err = helper.communicate()
                if helper.returncode == 0:
                    continue
                logger.warning(
                    "a helper drawing %s failed (exit %s); drawn here:\n%s",
                    ", ".join(share), helper.returncode, err.strip()[-2000:],
                )  # fmt: skip
            drawing.draw(share)
    finally:
        for _, helper in helpers:
            if helper is not None and helper.poll() is None:
                helper.kill()
                helper.wait()
        if path is not None:
            os.unlink(path)


@dataclass(frozen=True)
class _Drawing:
    """What every figure of one make_figures call is drawn from, and where it goes."""

    traces: _Traces
    H: tuple[float, float]
    suffix: str
    joint: dict[str, Array] | None
    out_dir: Path

    @classmethod
    def of(cls, table: pa.Table, H_true: Sequence[float], suffix: str, out_dir: Path) -> _Drawing:
        """From a run's traces (checked: see make_figures); the joint slave's columns when
        the table has them."""
        traces = _load(table)
        return cls(traces, _check_H_true(H_true), suffix, _joint_traces(table), out_dir)

    def draw(self, names: Sequence[str]) -> None:
        """Draw and save the named figures, one after the other."""
        builders = dict(_BUILDERS)
        for name in names:
            if name == JOINT_FIGURE:
                assert self.joint is not None
                fig = _fig12_joint(self.joint, self.suffix)
            else:
                fig = builders[name](self.traces, self.H, self.suffix)
            path = self.out_dir / name
            try:
                fig.savefig(path, dpi=DPI, format="png")
            finally:
                fig.clear()
            logger.debug("wrote %s", path)


def _helper_main(argv: Sequence[str]) -> None:
    """A helper of `_draw_with_helpers`: TRACES.arrow OUT_DIR NAME..."""
    import json

    path, out_dir, *names = argv
    with pa.memory_map(path) as source:
        table = pa.ipc.open_file(source).read_all()
    meta = json.loads((table.schema.metadata or {})[HELPER_META_KEY.encode()])
    _Drawing.of(table, meta["H"], meta["suffix"], Path(out_dir)).draw(names)


if __name__ == "__main__":
    import sys

    _helper_main(sys.argv[1:])
