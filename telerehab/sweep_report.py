"""Plots and a readable summary of a sweep's results (one row per run)."""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclasses.dataclass(frozen=True, slots=True)
class Metric:
    """One results column as the plots and summary.md show it."""

    # the results.csv column (its unit stays the column's)
    key: str
    # axis label, with the shown unit
    label: str
    # summary.md column header, with the shown unit
    header: str
    # y scale of its plot: "linear", "log" (symlog when a value is <= 0), or "symlog"
    scale: str
    # shown value = column value x factor (a fraction shown in %)
    factor: float = 1.0


METRICS = (
    Metric("tracking_rms_tail_rad", "master tracking RMS, t >= T/2 [rad]",
           "tracking RMS [rad]", "log"),
    Metric("master_slave_rms_m", "master-slave RMS distance [m]", "master-slave RMS [m]",
           "linear"),
    Metric("master_age_p50_ms", "age of the master state the slave follows, median [ms]",
           "master age [ms]", "linear"),
    Metric("peak_contact_force_norm_N", "peak contact force [N]", "peak force [N]", "log"),
    # 0 N at RTT 0 with `direct`: on a log axis that point would fall off
    Metric("force_tracking_rms_N", "force reflection error RMS [N]", "force error [N]",
           "symlog"),
    # a few J next to 10^4 J, and 0 J for the passive couplings
    Metric("channel_energy_injected_J", "energy injected by the channel [J]",
           "energy injected [J]", "symlog"),
    Metric("H_hat_rel_error_final", "Ĥ error at the end, |Ĥ - H| / H [%]", "Ĥ error [%]",
           "log", 100.0),
)  # fmt: skip
MODE_STYLE = {
    "off": ("tab:gray", "s"),
    "direct": ("tab:red", "o"),
    "wave": ("tab:blue", "^"),
    "tdpa": ("tab:green", "D"),
}


def _num(value: Any) -> float:
    if value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _median(values: Iterable[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.median(finite)) if finite else math.nan


def _max(values: Iterable[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return max(finite) if finite else math.nan


def _groups(rows: Iterable[dict[str, Any]], *keys: str) -> dict[tuple[Any, ...], list[dict]]:
    out: dict[tuple[Any, ...], list[dict]] = defaultdict(list)
    for row in rows:
        out[tuple(row.get(k) for k in keys)].append(row)
    return out


# swept keys the tables and plots have axes or lines for, and those pooled in their medians
_SHOWN = ("bilateral.mode", "network.delay_ms", "network.loss_percent")
_POOLED_PREFIXES = ("seed", "patient.", "trajectory.")


def other_axes(rows: list[dict[str, Any]]) -> tuple[str, ...]:
    """The other swept settings (config keys and network shorthands whose value differs
    between rows), each kept apart in the summary and the plots rather than pooled."""
    keys: list[str] = []
    for row in rows:
        for key in row:
            pooled = key.startswith(_POOLED_PREFIXES)
            if "." in key and key not in _SHOWN and key not in keys and not pooled:
                keys.append(key)
    return tuple(k for k in keys if len({repr(r.get(k)) for r in rows}) > 1)


def _sort_key(value: Any) -> tuple[int, float, str]:
    """Numbers in numeric order, then anything else by its text."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return 0, float(value), ""
    return 1, 0.0, repr(value)


def _label(keys: tuple[str, ...], values: tuple[Any, ...]) -> str:
    return ", ".join(f"{k.split('.')[-1]} {v}" for k, v in zip(keys, values, strict=True))


def _loss(row: dict[str, Any]) -> float:
    return (
        _num(row.get("network.loss_percent"))
        if row.get("network.loss_percent") is not None
        else 0.0
    )


def _decade(value: float) -> float:
    return 10.0 ** math.floor(math.log10(value))


def _linthresh(values: Iterable[float]) -> float:
    """Symlog's linear range: the decade of the smallest nonzero |value| (1 if none), so that
    it and every larger value sit on the log part and 0 sits on the axis; at most 4 decades
    below the largest, so round-off next to 0 does not stretch the axis."""
    sizes = [abs(v) for v in values if v and math.isfinite(v)]
    if not sizes:
        return 1.0
    return max(_decade(min(sizes)), _decade(max(sizes)) * 1e-4)


def metric_figure(rows: list[dict[str, Any]], metric: Metric) -> Figure | None:
    """One metric against round-trip delay, a line per mode (and loss); None if no values."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with_rtt = [r for r in rows if r.get("rtt_ms") is not None]
    losses = sorted({_loss(r) for r in with_rtt})
    extra = other_axes(with_rtt)
    fig = Figure(figsize=(8, 5), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    shown: list[float] = []
    for (mode, loss, *others), group in sorted(
        _groups(with_rtt, "mode", "network.loss_percent", *extra).items(), key=str
    ):
        by_rtt = _groups(group, "rtt_ms")
        rtts = sorted(k[0] for k in by_rtt)
        ys = [metric.factor * _median(_num(r.get(metric.key)) for r in by_rtt[(x,)]) for x in rtts]
        unstable = [not all(r["stable"] for r in by_rtt[(x,)]) for x in rtts]
        if all(math.isnan(y) for y in ys):
            continue
        color, marker = MODE_STYLE.get(str(mode), ("black", "x"))
        alpha = (
            1.0
            if len(losses) == 1
            else 0.35 + 0.65 * (1 - losses.index(_num(loss or 0)) / max(1, len(losses) - 1))
        )
        name = f"{mode}" + (f", loss {loss:g} %" if loss else "")
        if extra:
            name += ", " + _label(extra, tuple(others))
        ax.plot(rtts, ys, marker=marker, color=color, alpha=alpha, label=name)
        ux = [x for x, u in zip(rtts, unstable, strict=True) if u]
        uy = [y for y, u in zip(ys, unstable, strict=True) if u]
        if ux:
            ax.scatter(ux, uy, s=120, facecolors="none", edgecolors="black", linewidths=1.5)
        shown += [y for y in ys if not math.isnan(y)]
    if not shown:
        return None
    if min(shown) > 0 and max(shown) < 10 * min(shown):
        pass  # within a decade a log axis has no labelled tick: linear reads better
    elif metric.scale == "symlog" or (metric.scale == "log" and min(shown) <= 0):
        ax.set_yscale("symlog", linthresh=_linthresh(shown))
    elif metric.scale == "log":
        ax.set_yscale("log")
    ax.set_xlabel("round-trip delay [ms]")
    ax.set_ylabel(metric.label)
    ax.set_title(f"{metric.label.split(' [')[0]} against round-trip delay (circled: unstable)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def make_plots(rows: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """Each metric against round-trip delay per mode; heatmaps delay x loss per mode."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    with_rtt = [r for r in rows if r.get("rtt_ms") is not None]
    if not with_rtt:
        return paths
    losses = sorted({_loss(r) for r in with_rtt})
    for metric in METRICS:
        fig = metric_figure(with_rtt, metric)
        if fig is None:
            continue
        path = out_dir / f"{metric.key}_vs_rtt.png"
        fig.savefig(path)
        paths.append(path)
    extra = other_axes(with_rtt)
    if len(losses) > 1:
        for (mode, *others), group in sorted(_groups(with_rtt, "mode", *extra).items(), key=str):
            if len({_loss(r) for r in group}) < 2:
                continue  # a heatmap needs loss to vary for this mode
            rtts = sorted({r["rtt_ms"] for r in group})
            grid = np.full((len(losses), len(rtts)), np.nan)
            force = np.full_like(grid, np.nan)
            for r in group:
                i, j = losses.index(_loss(r)), rtts.index(r["rtt_ms"])
                cell = [x for x in group if _loss(x) == losses[i] and x["rtt_ms"] == rtts[j]]
                grid[i, j] = np.mean([bool(x["stable"]) for x in cell])
                force[i, j] = _median(_num(x["peak_contact_force_norm_N"]) for x in cell)
            fig = Figure(figsize=(9, 4), dpi=110)
            FigureCanvasAgg(fig)
            for k, (data, title, cmap) in enumerate(
                ((grid, "fraction stable", "RdYlGn"), (force, "peak contact force [N]", "viridis"))
            ):
                ax = fig.add_subplot(1, 2, k + 1)
                im = ax.imshow(data, origin="lower", aspect="auto", cmap=cmap)
                ax.set_xticks(range(len(rtts)), [f"{x:g}" for x in rtts], rotation=45, fontsize=7)
                ax.set_yticks(range(len(losses)), [f"{x:g}" for x in losses])
                ax.set_xlabel("round-trip delay [ms]")
                ax.set_ylabel("loss [%]")
                ax.set_title(
                    f"{mode}: {title}"
                    if not extra
                    else f"{mode}, {_label(extra, tuple(others))}: {title}",
                    fontsize=9,
                )
                fig.colorbar(im, ax=ax)
            fig.tight_layout()
            tag = "".join(f"_{k.split('.')[-1]}{v}" for k, v in zip(extra, others, strict=True))
            path = out_dir / f"heatmap_{mode}{tag}.png"
            fig.savefig(path)
            paths.append(path)
    return paths


def _fmt(value: float) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if abs(value) >= 100 or value == 0:
        return f"{value:.0f}"
    return f"{value:.3g}"


def findings(rows: list[dict[str, Any]]) -> list[str]:
    """The sentences a reader wants first: where each mode stops being stable."""
    out = []
    with_rtt = [r for r in rows if r.get("rtt_ms") is not None]
    for (mode,), group in sorted(_groups(with_rtt, "mode").items(), key=str):
        stable_rtts = sorted({r["rtt_ms"] for r in group if r["stable"]})
        unstable_rtts = sorted({r["rtt_ms"] for r in group if not r["stable"]})
        energy = _max(_num(r["channel_energy_injected_J"]) for r in group)
        force = _max(_num(r["peak_contact_force_norm_N"]) for r in group)
        if not unstable_rtts:
            out.append(
                f"**{mode}**: stable in all {len(group)} runs up to {max(stable_rtts):g} ms round "
                f"trip; peak contact force <= {_fmt(force)} N"
                # `off` has no two-port channel, so no channel energy (None in its rows)
                + ("" if math.isnan(energy) else f", channel energy injected <= {_fmt(energy)} J")
                + "."
            )
        else:
            first = min(unstable_rtts)
            below = [x for x in stable_rtts if x < first]
            out.append(
                f"**{mode}**: unstable from {first:g} ms round trip"
                + (f" (stable up to {max(below):g} ms)" if below else "")
                + f"; {sum(not r['stable'] for r in group)} of {len(group)} runs unstable."
            )
    return out


def write_summary(rows: list[dict[str, Any]], path: Path, name: str, plots: list[Path]) -> None:
    """summary.md: findings, then a table per mode x round trip x loss."""
    lines = [f"# Sweep `{name}`: {len(rows)} runs", ""]
    lines += [f"- {f}" for f in findings(rows)] + [""]
    extra = other_axes(rows)
    keys = ("mode", "rtt_ms", "network.loss_percent", *extra)
    lines.append(
        "| mode | RTT [ms] | loss [%] "
        + "".join(f"| {k} " for k in extra)
        + "| runs | stable "
        + "".join(f"| {m.header} " for m in METRICS)
        + "|"
    )
    lines.append("|---" * (5 + len(extra) + len(METRICS)) + "|")

    def order(item: tuple[tuple[Any, ...], list[dict]]) -> tuple[Any, ...]:
        mode, rtt, loss, *others = item[0]
        return (str(mode), _num(rtt) if rtt is not None else -1.0, _num(loss or 0),
                *(_sort_key(o) for o in others))  # fmt: skip

    for key, group in sorted(_groups(rows, *keys).items(), key=order):
        mode, rtt, loss, *others = key
        shown = [m.factor * _median(_num(r.get(m.key)) for r in group) for m in METRICS]
        lines.append(
            f"| {mode} | {_fmt(_num(rtt))} | {_fmt(_num(loss or 0))} | "
            + "".join(f"{o} | " for o in others)
            + f"{len(group)} | "
            f"{sum(bool(r['stable']) for r in group)}/{len(group)} | "
            + " | ".join(_fmt(v) for v in shown)
            + " |"
        )
    lines.append("")
    lines.append("Medians over the runs of each row (seeds, patients, trajectories; every "
                 "other swept setting has a column of its own). A run is "
                 "unstable from the first tick where the contact force passes 100 N, a state "
                 "goes non-finite, or the slave leaves reach. Ĥ error = |Ĥ - H| / H at the "
                 "end, worst axis, in % (results.csv's H_hat_rel_error_final is the "
                 "fraction).")  # fmt: skip
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p.stem}](plots/{p.name})" for p in plots]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
