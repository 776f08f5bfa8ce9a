"""All Rerun calls of telerehab: the --rerun choice, one recording per run, batching, blueprint."""

from __future__ import annotations

import dataclasses
import logging
import re
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import rerun.blueprint.encodings as rrbe
from rerun.chunk import RrdReader

from common.errors import ConfigError, TelerehabError
from common.protocol import DIRECTIONS, SAFETY_STATES
from telerehab.viz.spec import (  # noqa: F401 (the --rerun choice, re-exported)
    DEFAULT_GRPC_PORT,
    DEFAULT_URL,
    VALID_FORMS,
    Mode,
    RerunSpec,
    parse_rerun_spec,
)

log = logging.getLogger(__name__)

Array = npt.NDArray[np.float64]

# Every process of every run logs under this application id (one entry in the viewer).
APP_ID = "telerehab"
# namespace of the deterministic recording ids: uuid5(NAMESPACE, "<session>/<run_id>")
RECORDING_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "https://telerehab/rerun-recording")
# lane colours of RUN, DEGRADED, HOLD, STOPPED (common.protocol.SAFETY_STATES) [0xRRGGBBAA]
SAFETY_COLORS = (0x4CAF50FF, 0xFFC107FF, 0xFF7043FF, 0xE53935FF)
TIMELINE = "sim_time"
WALL_TIMELINE = "wall_time"

# Colours. The viewer is dark. A hue says WHICH joint, axis or direction a line belongs to,
# the same in every tab; within a panel the role of a line is its shade and width: the
# reference (ideal, desired, target) is pale and wide and lies underneath, the actual value
# is the full colour on top, a third signal is a darker shade. So a well-tracked signal reads
# as a line inside a pale band (the paper's red solid / black dotted cannot be drawn:
# rerun draws solid lines only, and black would vanish on the dark background).
Rgb = tuple[int, int, int]
Style = tuple[Rgb, float]
AXES = ("x", "y")
JOINT_COLORS: dict[int, Rgb] = {1: (255, 150, 40), 2: (60, 160, 255)}  # orange, blue
AXIS_COLORS: dict[str, Rgb] = {"x": (235, 80, 190), "y": (80, 205, 110)}  # magenta, green
# m2s: therapist → patient (gold); s2m: patient → therapist (violet)
DIRECTION_COLORS: dict[str, Rgb] = {"m2s": (240, 200, 40), "s2m": (165, 120, 255)}
NEUTRAL: Rgb = (225, 225, 225)
ENERGY: Rgb = (40, 215, 215)
DROPPED: Rgb = (240, 60, 60)
REF_WIDTH = 4.0
ACT_WIDTH = 1.5
DIRECTION_WIDE = 6.0
# the arm view
ARM_MASTER: Rgb = (215, 185, 150)
ARM_SLAVE: Rgb = (150, 185, 220)
ARM_DESIRED: Rgb = (255, 210, 150)
FORCE: Rgb = (255, 85, 60)
TARGET: Rgb = (250, 250, 250)
REST: Rgb = (40, 215, 215)


def _mix(c: Rgb, other: Rgb, f: float) -> Rgb:
    r, g, b = (round(a + (o - a) * f) for a, o in zip(c, other, strict=True))
    return r, g, b


def ref(c: Rgb) -> Style:
    """A reference (ideal, desired, target): pale and wide, drawn underneath."""
    return _mix(c, (255, 255, 255), 0.55), REF_WIDTH


def act(c: Rgb) -> Style:
    """The actual value: full colour."""
    return c, ACT_WIDTH


def alt(c: Rgb) -> Style:
    """A third signal of the same joint or axis: a darker shade."""
    return _mix(c, (0, 0, 0), 0.5), ACT_WIDTH + 0.5


def direction_style(direction: str, *, wide: bool) -> Style:
    """Of two directions in one panel, the one drawn first (rerun draws a panel's entities in
    path order) is wide: equal delays both ways still show as two lines."""
    c = DIRECTION_COLORS.get(direction, NEUTRAL)
    return (c, DIRECTION_WIDE) if wide else act(c)


# Rerun's 2D views put y downwards (rerun issue #1387); the arm view logs −y so "up" is up.
ARM_Y_SIGN = -1.0
# markdown headings over the overview's columns (static TextDocuments under HEADINGS/…)
HEADINGS = "headings"
HEADING_TEXT = {
    "therapist": "### Therapist side · master robot\n"
    "The therapist's robot follows the training trajectory q_d.",
    "patient": "### Patient side · slave robot\n"
    "It moves the patient's hand after the therapist's, giving way to the patient.",
    "network": "### Network · between the two sites\n"
    "How old the data each side uses is, the link's settings, and events.",
}

_ROLE_RE = re.compile(r"^[A-Za-z0-9_\-]{1,32}$")


def recording_id_for(session: str, run_id: str) -> str:
    """The recording id every process of one run shares: uuid5 of `<session>/<run_id>`."""
    if not session or not run_id:
        raise ConfigError(f"recording id needs a session and a run id, got {session!r}, {run_id!r}")
    return str(uuid.uuid5(RECORDING_NAMESPACE, f"{session}/{run_id}"))


def role_path(path: Path, role: str) -> Path:
    """The file one process writes for `save=PATH`: `run.rrd` → `run.<role>.rrd`."""
    return path.with_name(f"{path.stem}.{role}{path.suffix}")


# --------------------------------------------------------------------------- safety events

# the STOPPED at the end of a run is held in the lane this long, so that the lane shows it
STOPPED_TAIL_FRACTION = 0.05
STOPPED_TAIL_MIN_S = 0.1
# slave_site.safety's reasons, in words
SAFETY_REASONS = {
    "watchdog": "link lost: no fresh data from the therapist's side for {gap}",
    "link late": "link late: {gap} since fresh data from the therapist's side",
    "link fresh": "link fresh again",
    "waiting for the master": "waiting for the therapist's side",
    "force": "contact force close to its limit",
    "speed": "hand speed close to its limit",
    "workspace": "hand at the edge of the workspace",
    "not_finite": "a measurement is not a number",
    "resume": "resumed after the hold",
    "stop requested": "stop requested",
    "end of run": "end of the run, the arm is braked",
}


def safety_event_text(before: str, after: str, reason: str = "", gap_s: float | None = None) -> str:
    """'Patient side safety: RUN → HOLD (link lost: no fresh data … for 23 ms)'."""
    gap = "?" if gap_s is None else f"{gap_s * 1e3:.0f} ms"
    words = SAFETY_REASONS.get(reason, reason).format(gap=gap)
    return f"Patient side safety: {before} → {after}" + (f" ({words})" if words else "")


def safety_event_level(after: str, reason: str = "") -> str:
    """WARN when the patient's robot stops following the therapist on a fault, else INFO."""
    if after == "HOLD" or (after == "DEGRADED" and reason != "waiting for the master"):
        return "WARN"
    return "INFO"


# --------------------------------------------------------------------------- what the run is


@dataclass(frozen=True, slots=True, kw_only=True)
class RunKind:
    """What a run is, as far as the viewer is concerned: which panels have data.

    `bilateral` is `bilateral.mode` ("off": the paper's one-way scheme; "direct" or "wave":
    the contact force reaches back to the therapist, and the Coupling tab is shown);
    `network` is True when a netem relay between the sites reports the link (network/*);
    `impaired` when a netem impairment (delay, loss …) is configured on either direction;
    `live` is True when the run is watched while it runs (real time): the overview then
    shows a window that follows the newest data. The other fields only set fixed ranges.
    """

    bilateral: str = "off"
    network: bool = False
    impaired: bool = False
    live: bool = False
    # upper end of the fixed range of latencies and sample ages [ms]
    latency_range_ms: float = 100.0
    # the safety watchdog: the link gap's range is three times it [ms]
    watchdog_ms: float = 20.0
    # r1 + r2: sizes the arm view [m]
    reach_m: float = 1.8

    def __post_init__(self) -> None:
        if self.bilateral not in BILATERAL_MODES:
            raise ConfigError(
                f"run kind: bilateral {self.bilateral!r} is not one of {BILATERAL_MODES}"
            )

    @property
    def coupled(self) -> bool:
        """True in the bilateral runs: the therapist feels the patient through the link."""
        return self.bilateral != "off"

    @property
    def watch_link(self) -> bool:
        """The link is worth a column and a tab: a relay reports it, or it is impaired."""
        return self.network or self.impaired

    @classmethod
    def from_config(cls, cfg: Any, *, network: bool, live: bool) -> RunKind:
        """The kind of a run of `cfg` (a common.config.Config): `network` when a relay runs
        between the sites, `live` for a real-time run."""
        specs = (cfg.network.m2s, cfg.network.s2m)  # NetemSpec, parsed where the text entered
        worst_ms = max((s.delay_ns + 3 * s.jitter_ns) * 1e-6 for s in specs)
        return cls(
            bilateral=cfg.bilateral.mode,
            network=network,
            impaired=not all(s.is_perfect for s in specs),
            live=live,
            latency_range_ms=latency_range_for(worst_ms),
            watchdog_ms=cfg.safety.watchdog_s * 1e3,
            reach_m=cfg.arm.r1_m + cfg.arm.r2_m,
        )

    def describe(self) -> str:
        """One line for the viewer and the logs, e.g. "bilateral wave, over a netem relay"."""
        what = "one-way (the paper's scheme)" if not self.coupled else f"bilateral {self.bilateral}"
        where = ", over a netem relay" if self.network else ", in one process"
        return what + where + (", live" if self.live else "")


# "on": bilateral, the mode not known (a recording read back without its run_kind)
BILATERAL_MODES = ("off", "direct", "wave", "tdpa", "on")
RUN_KIND_PROPERTY = "run_kind"


def latency_range_for(worst_delay_ms: float) -> float:
    """A fixed upper bound for latency plots: 1.5x the worst configured delay, at least 10 ms,
    rounded up to a round number (10, 20, 50, 100, 200, …)."""
    want = max(10.0, 1.5 * worst_delay_ms)
    step = 10.0 ** np.floor(np.log10(want))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * step >= want - 1e-9:
            return float(m * step)
    return float(10 * step)


# --------------------------------------------------------------------------- entity layout


@dataclass(frozen=True, slots=True)
class _Series:
    """One entity of scalars: which trace columns feed it and how its series are drawn."""

    path: str
    inputs: tuple[str, ...]
    names: tuple[str, ...]
    # (colour, width) of each series, drawn in this order (the first lies underneath)
    styles: tuple[Style, ...]
    # (input arrays) -> (n, len(names)) or (n,) values; None stacks the inputs as they are
    build: Callable[..., Array] | None = None
    # Fig. 8: the first series is the true H of this task axis (0 = x, 1 = y), not a column
    H_axis: int | None = None

    @property
    def colors(self) -> list[Rgb]:
        return [c for c, _ in self.styles]

    @property
    def widths(self) -> list[float]:
        return [w for _, w in self.styles]


def _stack(*cols: Array) -> Array:
    return cols[0] if len(cols) == 1 else np.column_stack(cols)


def _diff(a: Array, b: Array) -> Array:
    return a - b


def _lumped_disturbance(delta: Array, d: Array, w_sigma: Array) -> Array:
    # paper Fig. 11: D = Δ + d (ideal) against the RBF estimate Ŵσ, with d alone
    return np.column_stack((delta + d, w_sigma, d))


def _settled(*cols: Array) -> Array:
    """Times and ages rounded to 1 ns: 50 ms reads 50, not 49.9999999999998 or 50.0000000002."""
    return np.round(_stack(*cols), 6)


def _master_series(kind: RunKind) -> tuple[_Series, ...]:
    # in the bilateral runs the master tracks q_d + q_a: the trajectory after the yield
    desired = "commanded (q_d + yield q_a)" if kind.coupled else "desired"
    s: list[_Series] = []
    for j in (1, 2):
        c = JOINT_COLORS[j]
        s += [
            _Series(f"master/position/joint{j}", (f"qd{j}_rad", f"q{j}_rad"),
                    (f"q_d{j} {desired} [rad]", f"q{j} actual [rad]"), (ref(c), act(c))),
            _Series(f"master/speed/joint{j}", (f"dqd{j}_radps", f"dq{j}_radps"),
                    (f"q̇_d{j} {desired} [rad/s]", f"q̇{j} actual [rad/s]"), (ref(c), act(c))),
            _Series(f"master/error/position/joint{j}", (f"q{j}_rad", f"qd{j}_rad"),
                    (f"e{j} = q{j} − q_d{j}, joint {j} [rad]",), (act(c),), _diff),
            _Series(f"master/error/speed/joint{j}", (f"dq{j}_radps", f"dqd{j}_radps"),
                    (f"ė{j}, joint {j} [rad/s]",), (act(c),), _diff),
            _Series(f"master/torque/joint{j}", (f"tau{j}_Nm",), (f"τ{j} joint {j} [N·m]",),
                    (act(c),)),
            _Series(f"master/uncertainty/joint{j}", (f"Delta{j}_Nm",), (f"Δ{j} joint {j} [N·m]",),
                    (act(c),)),
            _Series(f"master/disturbance/joint{j}",
                    (f"Delta{j}_Nm", f"d{j}_Nm", f"What_sigma{j}_Nm"),
                    (f"D{j} = Δ{j} + d{j}, true [N·m]", f"(Ŵσ){j} RBF estimate [N·m]",
                     f"d{j} friction part [N·m]"),
                    (ref(c), act(c), alt(c)), _lumped_disturbance),
        ]  # fmt: skip
    s += [
        _Series("master/W_norm", ("W_norm",), ("‖Ŵ‖ RBF weight norm",), (act(NEUTRAL),)),
        _Series("master/feedback/force", ("fb_fe_x_N", "fb_fe_y_N"),
                ("f_e,x as received [N]", "f_e,y as received [N]"),
                (act(AXIS_COLORS["x"]), act(AXIS_COLORS["y"]))),
        _Series("master/feedback/age_ms", ("fb_age_ms",),
                ("s2m: age of the patient-side data in use [ms]",),
                (direction_style("s2m", wide=True),), _settled),
    ]  # fmt: skip
    if kind.coupled:
        for a in AXES:
            c = AXIS_COLORS[a]
            s += [
                _Series(f"master/reflected_force/{a}", (f"fr_{a}_N",),
                        (f"f_r,{a} felt by the therapist [N]",), (act(c),)),
                _Series(f"master/hand/{a}", (f"{a}_m",),
                        (f"x_M,{a} therapist's hand, sent [m]",), (ref(c),)),
            ]  # fmt: skip
        s.append(
            _Series("master/yield", ("qa1_rad", "qa2_rad"),
                    ("q_a1 yield, joint 1 [rad]", "q_a2 yield, joint 2 [rad]"),
                    (act(JOINT_COLORS[1]), act(JOINT_COLORS[2])))
        )  # fmt: skip
    return tuple(s)


def _slave_series(kind: RunKind) -> tuple[_Series, ...]:
    s: list[_Series] = []
    for a in AXES:
        c = AXIS_COLORS[a]
        s += [
            _Series(f"slave/position/{a}", (f"xref_{a}_m", f"xM_{a}_m", f"xs_{a}_m"),
                    (f"x_m,{a} target, gives way to the patient [m]",
                     f"x_M,{a} therapist's hand, received [m]", f"x_s,{a} patient's hand [m]"),
                    (ref(c), alt(c), act(c))),
            _Series(f"slave/contact_force/{a}", (f"fe_{a}_N",), (f"f_e,{a} on the patient [N]",),
                    (act(c),) if not kind.coupled else (ref(c),)),
            _Series(f"slave/inertia/{a}", (f"Hhat_{a}_kg",),
                    (f"H_{a} true [kg]", f"Ĥ_{a} estimate [kg]"), (ref(c), act(c)),
                    H_axis=0 if a == "x" else 1),
        ]  # fmt: skip
    s += [
        _Series("slave/contact_force/magnitude", ("fe_x_N", "fe_y_N"), ("‖f_e‖ [N]",),
                (act(NEUTRAL),), np.hypot),
        _Series("slave/master_age_ms", ("master_age_ms",),
                ("m2s: age of the therapist-side data applied [ms]",),
                (direction_style("m2s", wide=False),), _settled),
        _Series("slave/safety/level", ("safety",), ("safety 0 RUN, 1 DEGRADED, 2 HOLD, 3 STOPPED",),
                (act(NEUTRAL),)),
        _Series("slave/link_gap_ms", ("link_gap_ms",), ("time since fresh therapist data [ms]",),
                (act(NEUTRAL),), _settled),
    ]  # fmt: skip
    if kind.coupled:
        s += [
            _Series(f"slave/command/{a}", (f"xcmd_{a}_m",),
                    (f"x_cmd,{a} commanded by the link [m]",), (act(AXIS_COLORS[a]),))
            for a in AXES
        ]  # fmt: skip
    return tuple(s)


def _link_series(kind: RunKind) -> tuple[_Series, ...]:
    return (
        _Series("link/channel_energy", ("channel_energy_J",),
                ("E energy held by the link [J]",), (act(ENERGY),)),
    )  # fmt: skip


DIRECTION_WORDS = {"m2s": "therapist → patient (m2s)", "s2m": "patient → therapist (s2m)"}


def network_series(direction: str) -> tuple[_Series, ...]:
    """The entities `log_network(direction, …)` writes (the relay's link statistics)."""
    c = DIRECTION_COLORS.get(direction, NEUTRAL)
    base = f"network/{direction}"
    return (
        _Series(f"{base}/latency_ms", ("latency_ms",), (f"{direction} latency [ms]",),
                (direction_style(direction, wide=direction == "m2s"),), _settled),
        _Series(f"{base}/packets", ("delivered", "dropped"),
                (f"{direction} delivered", f"{direction} dropped"), (act(c), act(DROPPED))),
        _Series(f"{base}/queue_depth", ("queue_depth",), (f"{direction} in flight",),
                (direction_style(direction, wide=direction == "m2s"),)),
    )  # fmt: skip


def netem_table(settings: Mapping[str, str]) -> str:
    """Markdown: the netem settings of each direction, in words."""
    rows = [f"| {DIRECTION_WORDS.get(d, d)} | `{t or '(none)'}` |" for d, t in settings.items()]
    return "| direction | netem now |\n|---|---|\n" + "\n".join(rows)


_SERIES_CACHE: dict[tuple[str, RunKind], tuple[_Series, ...]] = {}
_BUILDERS = {"master": _master_series, "slave": _slave_series, "link": _link_series}


def series_for(source: str, kind: RunKind | None = None) -> tuple[_Series, ...]:
    """The scalar entities `log_rows(source, …)` writes for a run of this kind."""
    kind = kind or RunKind()
    key = (source, kind)
    if key not in _SERIES_CACHE:
        _SERIES_CACHE[key] = _BUILDERS[source](kind)
    return _SERIES_CACHE[key]


SOURCES = ("master", "slave", "link")
ARM_SOURCES = ("master", "slave")
MASTER_SERIES = series_for("master")
SLAVE_SERIES = series_for("slave")
# written only in the bilateral runs (the Coupling tab)
COUPLING_ENTITIES = (
    "master/reflected_force/x", "master/reflected_force/y", "master/hand/x", "master/hand/y",
    "master/yield", "slave/command/x", "slave/command/y", "link/channel_energy",
)  # fmt: skip


def entity_paths(source: str, kind: RunKind | None = None) -> tuple[str, ...]:
    """The per-row scalar entities `log_rows(source, …)` writes (one sample per row each)."""
    return tuple(s.path for s in series_for(source, kind))


def channel_energy_columns(
    master: Mapping[str, npt.ArrayLike], slave: Mapping[str, npt.ArrayLike], dt: float
) -> dict[str, Array]:
    """`log_rows("link", …)` columns from whole master and slave traces: E(t) per tick
    (common.metrics.channel_energy, the same number as traces.parquet's link column)."""
    from common.metrics import channel_energy

    m = {k: np.asarray(v, dtype=np.float64) for k, v in master.items()}
    s = {k: np.asarray(v, dtype=np.float64) for k, v in slave.items()}
    energy = channel_energy(m, s, dt)
    return {"t_s": m["t_s"][: energy.size], "channel_energy_J": energy}


class ChannelEnergyMeter:
    """E(t) batch by batch, for a process that sees both sites' rows as they come (a bridge):
    `update(master_cols, slave_cols)` pairs the rows on their tick (`t_s`; either side may be
    ahead) and returns the `log_rows("link", …)` columns of the ticks paired so far. A row
    whose partner was lost on the way (the other side has gone past its tick) is dropped
    (counted in `unpaired`): E(t) then lacks those ticks' power but stays in step."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.energy_J = 0.0
        self.unpaired = 0
        self._m: dict[str, Array] = {}
        self._s: dict[str, Array] = {}

    _M = ("t_s", "fr_x_N", "fr_y_N", "dx_mps", "dy_mps")
    _S = ("t_s", "fe_x_N", "fe_y_N", "dxcmd_x_mps", "dxcmd_y_mps")

    @staticmethod
    def _append(
        held: dict[str, Array],
        cols: Mapping[str, npt.ArrayLike] | None,
        names: tuple[str, ...],
        prefix: str,
    ) -> dict[str, Array]:
        if not cols:
            return held
        new = {}
        for n in names:
            values = cols.get(n, cols.get(f"{prefix}.{n}"))
            if values is None:
                raise ValueError(f"channel energy: the {prefix} rows have no {n!r} column")
            new[n] = np.asarray(values, dtype=np.float64)
        return {n: np.concatenate((held[n], new[n])) if held else new[n] for n in names}

    def update(
        self,
        master: Mapping[str, npt.ArrayLike] | None = None,
        slave: Mapping[str, npt.ArrayLike] | None = None,
    ) -> dict[str, Array]:
        from common.metrics import channel_energy

        self._m = self._append(self._m, master, self._M, "master")
        self._s = self._append(self._s, slave, self._S, "slave")
        nothing = {"t_s": np.zeros(0), "channel_energy_J": np.zeros(0)}
        if not len(self._m.get("t_s", ())) or not len(self._s.get("t_s", ())):
            return nothing
        km = np.rint(self._m["t_s"] / self.dt).astype(np.int64)
        ks = np.rint(self._s["t_s"] / self.dt).astype(np.int64)
        _, im, is_ = np.intersect1d(km, ks, assume_unique=True, return_indices=True)
        m = {k: v[im] for k, v in self._m.items()}
        s = {k: v[is_] for k, v in self._s.items()}
        # kept for later: what is not paired yet and past the other side's newest tick
        keep_m = np.ones(len(km), dtype=bool)
        keep_m[im] = False
        keep_s = np.ones(len(ks), dtype=bool)
        keep_s[is_] = False
        lost_m, lost_s = keep_m & (km < ks.max()), keep_s & (ks < km.max())
        self.unpaired += int(lost_m.sum() + lost_s.sum())
        self._m = {k: v[keep_m & ~lost_m] for k, v in self._m.items()}
        self._s = {k: v[keep_s & ~lost_s] for k, v in self._s.items()}
        if not len(im):
            return nothing
        energy = self.energy_J + channel_energy(m, s, self.dt)
        self.energy_J = float(energy[-1])
        return {"t_s": m["t_s"], "channel_energy_J": energy}


# --------------------------------------------------------------------------- blueprint

# views whose scale the start-up transient would squash show t >= STARTUP_S as well
STARTUP_S = 1.0
# a live overview shows the last LIVE_WINDOW_S seconds
LIVE_WINDOW_S = 10.0
THERAPIST = "Therapist's robot (master)"
PATIENT = "Patient's robot (slave)"
NETWORK = "Network"
SAFETY_RANGE = (-0.2, 3.2)


def _from_zero(top: float) -> tuple[float, float]:
    """A fixed range from 0 to top, with a margin: a line at 0 does not hide in the axis, and
    the viewer labels 0 and top (it drops the label of a grid line on the border)."""
    return -0.05 * top, 1.05 * top


def _after_startup() -> rrb.VisibleTimeRange:
    return rrb.VisibleTimeRange(
        TIMELINE,
        start=rrb.TimeRangeBoundary.absolute(seconds=STARTUP_S),
        end=rrb.TimeRangeBoundary.infinite(),
    )


def _recent() -> rrb.VisibleTimeRange:
    return rrb.VisibleTimeRange(
        TIMELINE,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-LIVE_WINDOW_S),
        end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0),
    )


def _ts(
    name: str,
    *contents: str,
    y_range: tuple[float, float] | None = None,
    window: rrb.VisibleTimeRange | None = None,
    hide: Mapping[str, list[bool]] | None = None,
) -> rrb.TimeSeriesView:
    """A plot of `contents`; `hide` maps an entity to which of its series are shown."""
    overrides = None
    if hide:
        overrides = {f"/{p}": rr.SeriesLines.from_fields(visible_series=v) for p, v in hide.items()}
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=[f"+ /{c}" for c in contents],
        plot_legend=rrb.PlotLegend(corner="LeftTop"),
        axis_y=None if y_range is None else rrb.ScalarAxis(range=list(y_range)),
        time_ranges=window,
        overrides=overrides,
    )


def _heading(path: str) -> rrb.TextDocumentView:
    return rrb.TextDocumentView(origin=f"/{HEADINGS}/{path}", name=path, titlebar=False)


def _steady(name: str, *contents: str) -> list[rrb.TimeSeriesView]:
    """The whole run, and the same after the start-up (whose spike would squash the scale)."""
    return [
        _ts(f"{name}: whole run", *contents),
        _ts(f"{name}: after the start-up (t ≥ {STARTUP_S:g} s)", *contents,
            window=_after_startup()),
    ]  # fmt: skip


def arm_view_bounds(reach_m: float) -> tuple[list[float], list[float]]:
    """x and y range of the arm view: both robots side by side, titles, legend and scale."""
    right = slave_offset_m(reach_m) + 1.15 * reach_m
    # in the view's coordinates, y down (ARM_Y_SIGN): titles on top, key and scale below
    top, bottom = ARM_Y_SIGN * 1.3 * reach_m, ARM_Y_SIGN * -1.8 * reach_m
    return [-0.3 * reach_m, right], sorted([top, bottom])


def slave_offset_m(reach_m: float) -> float:
    """The patient's robot is drawn this far right of the therapist's [m]."""
    return 1.3 * reach_m


def _arms(kind: RunKind) -> rrb.Spatial2DView:
    x_range, y_range = arm_view_bounds(kind.reach_m)
    return rrb.Spatial2DView(
        name="Arms: therapist's robot (master, left), patient's robot (slave, right)",
        origin="/arm",
        visual_bounds=rrb.VisualBounds2D(x_range=x_range, y_range=y_range),
    )


def _lane() -> rrb.StateTimelineView:
    return rrb.StateTimelineView(
        name=f"{PATIENT}: safety state (RUN, DEGRADED, HOLD, STOPPED)",
        origin="/slave/safety/state",
    )


def _events() -> rrb.TextLogView:
    return rrb.TextLogView(
        name="Events (safety, network, run)",
        origin="/events",
        columns=rrb.TextLogColumns(
            timeline_columns=[rrbe.TimelineColumn(TIMELINE)],
            text_log_columns=[rrbe.TextLogColumn("LogLevel"), rrbe.TextLogColumn("Body"),
                              rrbe.TextLogColumn("EntityPath", visible=False)],
        ),
    )  # fmt: skip


def _site_column(views: Sequence[rrb.View], name: str) -> rrb.Vertical:
    """A heading and its panels; the heading keeps about the same height however many."""
    n = len(views) - 1
    return rrb.Vertical(*views, row_shares=[0.3 * n] + [2.0] * n, name=name)


def _overview(kind: RunKind) -> rrb.Container:
    recent = _recent() if kind.live else None
    settled = recent or _after_startup()
    # the column headings say whose the panels are: the titles are short
    master = [
        _heading("therapist"),
        *(_ts(f"Joint {j} tracking error e{j} = q{j} − q_d{j} [rad]",
              f"master/error/position/joint{j}", window=settled) for j in (1, 2)),
    ]  # fmt: skip
    patient = [
        _heading("patient"),
        _ts("Patient's hand x_s and the therapist's hand x_M, x and y [m]",
            "slave/position/**", window=recent,
            hide={f"slave/position/{a}": [False, True, True] for a in AXES}),
        _ts("Force on the patient ‖f_e‖ [N]", "slave/contact_force/magnitude", window=recent),
    ]  # fmt: skip
    if kind.coupled:
        master += [
            _ts("Force the therapist feels f_r, x and y [N]", "master/reflected_force/**",
                window=recent),
            _ts("How far the therapist gives way: yield q_a per joint [rad]", "master/yield",
                window=recent),
        ]  # fmt: skip
        patient.append(
            _ts("Patient robot's command x_cmd, x and y [m]", "slave/command/**", window=recent)
        )
    columns: list[rrb.Container | rrb.View] = [
        _site_column(master, "therapist"),
        _site_column(patient, "patient"),
    ]
    if kind.watch_link or kind.coupled:
        net: list[rrb.View] = [_heading("network")]
        if kind.watch_link:
            net.append(
                _ts("Age of the data each side uses [ms]",
                    "slave/master_age_ms", "master/feedback/age_ms",
                    y_range=_from_zero(kind.latency_range_ms), window=recent)
            )  # fmt: skip
        if kind.coupled:
            net.append(
                _ts("Link energy E [J] (passive: E ≥ 0)",
                    "link/channel_energy", window=recent)
            )  # fmt: skip
        if kind.watch_link:
            net.append(rrb.TextDocumentView(name="netem settings now",
                                            origin="/network/settings"))  # fmt: skip
        columns.append(_site_column(net, "network"))
    top = rrb.Horizontal(
        rrb.Vertical(_arms(kind), _events(), row_shares=[3, 1], name="arms"), *columns,
        column_shares=[6, 4, 4, 3][: 1 + len(columns)],
    )  # fmt: skip
    return rrb.Vertical(top, _lane(), row_shares=[9, 1.3], name="Overview")


def _figures(kind: RunKind) -> list[rrb.Container]:
    T = THERAPIST
    desired = "commanded q_d + q_a" if kind.coupled else "desired q_d"

    def joints(title: str, path: str) -> list[rrb.TimeSeriesView]:
        return [_ts(f"{T}, joint {j}: {title}", path.format(j=j)) for j in (1, 2)]

    return [
        rrb.Grid(
            *(_ts(f"{T}, joint {j}: position q{j} and {desired} [rad]",
                  f"master/position/joint{j}") for j in (1, 2)),
            *(_ts(f"{T}, joint {j}: speed q̇{j} and its {desired.split()[0]} value [rad/s]",
                  f"master/speed/joint{j}") for j in (1, 2)),
            grid_columns=2, name="Fig 3 · Tracking",
        ),
        rrb.Vertical(*joints(f"position q and {desired} [rad]", "master/position/joint{j}"),
                     name="Fig 4 · Position"),
        rrb.Vertical(*joints("speed q̇ and its target [rad/s]", "master/speed/joint{j}"),
                     name="Fig 5 · Speed"),
        rrb.Grid(
            *_steady(f"{T}: position error e per joint [rad]", "master/error/position/**"),
            *_steady(f"{T}: speed error ė per joint [rad/s]", "master/error/speed/**"),
            grid_columns=2, name="Fig 6 · Errors",
        ),
        rrb.Grid(
            *(v for j in (1, 2)
              for v in _steady(f"{T}, joint {j}: control torque τ [N·m]",
                               f"master/torque/joint{j}")),
            grid_columns=2, name="Fig 7 · Torque",
        ),
        rrb.Vertical(
            *(_ts(f"{PATIENT}, {a} axis: inertia estimate Ĥ and true H [kg]",
                  f"slave/inertia/{a}") for a in AXES),
            name="Fig 8 · Ĥ",
        ),
        rrb.Vertical(
            *(_ts(f"{PATIENT}, {a} axis: contact force f_e on the patient [N]",
                  f"slave/contact_force/{a}") for a in AXES),
            _ts(f"{PATIENT}: contact force magnitude ‖f_e‖ [N]", "slave/contact_force/magnitude"),
            name="Fig 9 · Contact force",
        ),
        rrb.Vertical(*joints("model uncertainty Δ [N·m]", "master/uncertainty/joint{j}"),
                     name="Fig 10 · Δ"),
        rrb.Vertical(
            rrb.Grid(
                *(v for j in (1, 2)
                  for v in _steady(f"{T}, joint {j}: disturbance D = Δ + d and RBF estimate Ŵσ"
                                   " [N·m]", f"master/disturbance/joint{j}")),
                grid_columns=2,
            ),
            _ts(f"{T}: RBF weight norm ‖Ŵ‖", "master/W_norm"),
            row_shares=[6, 1], name="Fig 11 · Ŵσ vs D",
        ),
    ]  # fmt: skip


def _coupling(kind: RunKind) -> rrb.Container:
    how = {"direct": "force sent back as is", "wave": "wave variables"}.get(
        kind.bilateral, "bilateral"
    )
    return rrb.Grid(
        *(_ts(f"{a} axis: force on the patient f_e and force the therapist feels f_r [N]",
              f"slave/contact_force/{a}", f"master/reflected_force/{a}") for a in AXES),
        _ts(f"{NETWORK}: energy the link holds E [J] ({how}; passive: E ≥ 0)",
            "link/channel_energy"),
        *(_ts(f"{a} axis: therapist's hand x_M and the patient robot's command x_cmd [m]",
              f"master/hand/{a}", f"slave/command/{a}") for a in AXES),
        _ts(f"{THERAPIST}: how far the therapist gives way, yield q_a per joint [rad]",
            "master/yield"),
        grid_columns=3,
        name=f"Coupling ({kind.bilateral})",
    )  # fmt: skip


def _patient_tab(kind: RunKind) -> rrb.Container:
    return rrb.Vertical(
        *(_ts(f"{PATIENT}, {a} axis: patient's hand x_s, target x_m, therapist's hand x_M [m]",
              f"slave/position/{a}") for a in AXES),
        _ts(f"{PATIENT}: safety level (0 RUN, 1 DEGRADED, 2 HOLD, 3 STOPPED)",
            "slave/safety/level", y_range=SAFETY_RANGE),
        _ts(f"{PATIENT}: time since fresh data from the therapist's side [ms] "
            f"(watchdog {kind.watchdog_ms:g} ms)",
            "slave/link_gap_ms", y_range=_from_zero(3.0 * kind.watchdog_ms)),
        _ts(f"{THERAPIST}: contact force as it arrives on the therapist's side [N]",
            "master/feedback/force"),
        name="Patient side",
    )  # fmt: skip


def _network_tab(kind: RunKind) -> rrb.Container:
    lat = _from_zero(kind.latency_range_ms)
    gap = _from_zero(3.0 * kind.watchdog_ms)
    sites = rrb.Vertical(
        _ts(f"{NETWORK}: age of the data each side uses, both directions [ms]",
            "slave/master_age_ms", "master/feedback/age_ms", y_range=lat),
        _ts(f"{PATIENT}: time since fresh data from the therapist's side [ms] "
            f"(watchdog {kind.watchdog_ms:g} ms)", "slave/link_gap_ms", y_range=gap),
        rrb.TextDocumentView(name=f"{NETWORK}: netem settings now", origin="/network/settings"),
        _events(),
        row_shares=[2, 2, 1, 2],
    )  # fmt: skip
    if not kind.network:  # no relay: what the sites see of the link
        return rrb.Horizontal(sites, name="Network")
    relay = rrb.Vertical(
        _ts(f"{NETWORK} (relay): one-way latency, both directions [ms]",
            *(f"network/{d}/latency_ms" for d in DIRECTIONS), y_range=lat),
        *(_ts(f"{NETWORK} (relay), {DIRECTION_WORDS[d]}: delivered and dropped (cumulative)",
              f"network/{d}/packets") for d in DIRECTIONS),
        _ts(f"{NETWORK} (relay): messages in flight, both directions",
            *(f"network/{d}/queue_depth" for d in DIRECTIONS)),
    )  # fmt: skip
    return rrb.Horizontal(relay, sites, name="Network")


def _tabs(kind: RunKind) -> list[rrb.Container]:
    tabs: list[rrb.Container] = [_overview(kind)]
    if kind.coupled:
        tabs.append(_coupling(kind))
    tabs += _figures(kind)
    tabs.append(_patient_tab(kind))
    if kind.watch_link:
        tabs.append(_network_tab(kind))
    return tabs


def blueprint_tabs(kind: RunKind | None = None) -> list[str]:
    """The names of the tabs `make_blueprint(kind)` shows, in order."""
    return [str(t.name) for t in _tabs(kind or RunKind())]


def make_blueprint(
    kind: RunKind | None = None, *, active: int | str | None = None
) -> rrb.Blueprint:
    """The viewer layout of a run of this kind; only the panels that get data are there.

    Tabs: Overview (the arms, one column per site and one for the network, the safety lane),
    Coupling (bilateral runs), the paper's figures (Fig 3 … Fig 11), Patient side, and
    Network (runs with a relay or an impaired link). `active` picks the tab shown first: its
    index, or its name or the start of it ("Coupling", "Fig 11").
    """
    kind = kind or RunKind()
    tabs = _tabs(kind)
    names = [str(t.name) for t in tabs]
    if isinstance(active, str):
        matches = [i for i, n in enumerate(names) if n.startswith(active)]
        if not matches:
            raise ValueError(f"blueprint: no tab {active!r}; the tabs are {names}")
        active = matches[0]
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=active or 0),
        # the cursor follows the newest data: a saved run opens at its end, a live one follows
        rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def save_blueprint(
    path: Path,
    kind: RunKind | None = None,
    *,
    active: int | str | None = None,
    **fields: Any,
) -> Path:
    """Write the blueprint as a `.rbl` file (open with `rerun run.rrd run.rbl`).

    `fields` override the kind's, e.g. `save_blueprint(p, bilateral="wave", network=True)`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fields:
        kind = dataclasses.replace(kind or RunKind(), **fields)
    make_blueprint(kind, active=active).save(APP_ID, str(path))
    return path


# --------------------------------------------------------------------------- merging files


def rerun_cli() -> list[str]:
    """The command that runs the rerun CLI bundled with rerun-sdk in this interpreter, exit
    status included (`python -m rerun_cli` drops it: rerun-sdk 0.41 exits 0 whatever the CLI
    returned, so a failed merge or verify looked fine)."""
    return [sys.executable, "-c", "import sys, rerun_cli.__main__ as m; sys.exit(m.main())"]


def recording_ids(path: Path) -> set[str]:
    """The recording ids an .rrd file holds (a whole-file scan when it has no footer)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer" on a part whose process was killed
        return {entry.recording_id for entry in RrdReader(path).recordings()}


def _mergeable(paths: Iterable[Path], recording_id: str | None) -> list[Path]:
    inputs: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            log.warning("rerun merge: %s does not exist, skipped", p)
        elif recording_id is not None and recording_id not in recording_ids(p):
            log.warning("rerun merge: %s belongs to another recording, skipped", p)
        else:
            inputs.append(p)
    return inputs


def merge_recordings(
    paths: Sequence[Path],
    out: Path,
    *,
    recording_id: str | None = None,
    blueprint: bool = True,
    kind: RunKind | None = None,
    timeout_s: float = 120.0,
) -> Path:
    """Merge per-process `.rrd` files into one with `rerun rrd merge`, adding one blueprint.

    The blueprint is the one of `kind`; without it, of the kind the parts say they are
    (`infer_run_kind`).

    Missing files are skipped with a warning (a process that never started), and so are files
    of another recording when `recording_id` is given (a part left over from an earlier run).
    Parts without a footer (their process was killed) merge fine: the output is complete.
    It is written next to `out` and renamed over it at the end. No input, a failing CLI or a
    timeout raises `TelerehabError`.
    """
    inputs = _mergeable(paths, recording_id)
    if not inputs:
        raise TelerehabError(f"rerun merge: none of {[str(p) for p in paths]} can be merged")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")
    with tempfile.TemporaryDirectory(prefix="telerehab-rbl-") as tmp:
        if blueprint:
            kind = kind or infer_run_kind(inputs)
        extra = [save_blueprint(Path(tmp) / "telerehab.rbl", kind)] if blueprint else []
        cmd = [*rerun_cli(), "rrd", "merge", "-o", str(partial), *map(str, [*inputs, *extra])]
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired as exc:
            partial.unlink(missing_ok=True)
            raise TelerehabError(f"rerun rrd merge timed out after {timeout_s:g} s") from exc
    if done.returncode != 0:
        partial.unlink(missing_ok=True)
        raise TelerehabError(
            f"rerun rrd merge failed (exit {done.returncode}): {done.stderr.strip()[-2000:]}"
        )
    partial.replace(out)
    log.info("merged %d recording files into %s", len(inputs), out)
    return out


# the relay's entities (network/<direction>/…): a run with them has a relay
RELAY_ENTITY_SUFFIXES = ("/latency_ms", "/packets", "/queue_depth")


def infer_run_kind(paths: Iterable[Path]) -> RunKind:
    """The kind of run recorded in these .rrd files: what their loggers said (the `run_kind`
    property), else what their entities show (network/* from a relay, the coupling entities,
    a wall_time timeline)."""
    said: dict[str, Any] = {}
    network = coupled = live = False
    for p in map(Path, paths):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer" on a part whose process was killed
            for chunk in RrdReader(p).stream():
                path = chunk.entity_path
                if path == f"/__properties/{RUN_KIND_PROPERTY}":
                    row = chunk.to_record_batch().to_pylist()[-1]
                    said.update({k: v[0] for k, v in row.items() if isinstance(v, list) and v})
                network = network or path.endswith(RELAY_ENTITY_SUFFIXES)
                coupled = coupled or path.lstrip("/") in COUPLING_ENTITIES
                live = live or WALL_TIMELINE in chunk.timeline_names
    fields = {f.name for f in dataclasses.fields(RunKind)}
    if said:
        known = {k: v for k, v in said.items() if k in fields}
        known["network"] = bool(known.get("network")) or network
        return RunKind(**known)
    return RunKind(bilateral="on" if coupled else "off", network=network, live=live)


def merge_role_files(
    path: Path,
    roles: Iterable[str],
    *,
    recording_id: str | None = None,
    remove_parts: bool = False,
    timeout_s: float = 120.0,
) -> Path:
    """After a multi-process `save=PATH` run: merge `role_path(PATH, r)` of each role into PATH.

    Pass the run's `recording_id_for(session, run_id)` to leave out stale parts;
    `remove_parts` deletes the parts that were merged (a stale one is left alone).
    """
    path = Path(path)
    parts = _mergeable([role_path(path, r) for r in roles], recording_id)
    merge_recordings(parts, path, timeout_s=timeout_s)
    if remove_parts:
        for p in parts:
            p.unlink(missing_ok=True)
    return path


def columns_from_rows(rows: Sequence[Sequence[float]], names: Sequence[str]) -> dict[str, Array]:
    """Rows as `TraceBuffer.take_new()` returns them, as the columns `log_rows` takes."""
    data = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(names))
    return {name: data[:, i] for i, name in enumerate(names)}


# --------------------------------------------------------------------------- the logger


def _as_array(values: float | Sequence[float] | npt.ArrayLike) -> Array:
    return np.atleast_1d(np.asarray(values, dtype=np.float64))


def _sim_ns(t_s: Array) -> npt.NDArray[np.timedelta64]:
    # rounded, not truncated: 0.001·k·1e9 is often 999999.9999 ns
    return np.rint(t_s * 1e9).astype(np.int64).astype("timedelta64[ns]")


def _wall_ns(wall_ns: Array) -> npt.NDArray[np.datetime64]:
    return np.asarray(wall_ns).astype(np.int64).astype("datetime64[ns]")


class _Index:
    """The time columns of one batch, built once and shared by every entity of the batch."""

    __slots__ = ("_columns", "sim", "wall")

    def __init__(
        self, sim: npt.NDArray[np.timedelta64], wall: npt.NDArray[np.datetime64] | None
    ) -> None:
        self.sim = sim
        self.wall = wall
        self._columns: list[rr.TimeColumn] | None = None

    def columns(self) -> list[rr.TimeColumn]:
        if self._columns is None:
            cols = [rr.TimeColumn(TIMELINE, duration=self.sim)]
            if self.wall is not None:
                cols.append(rr.TimeColumn(WALL_TIMELINE, timestamp=self.wall))
            self._columns = cols
        return self._columns

    def subset(self, rows: npt.NDArray[np.intp]) -> _Index:
        return _Index(self.sim[rows], None if self.wall is None else self.wall[rows])


_Send = Callable[[], None]

# --- columns built straight from numpy as Arrow arrays: send_columns accepts any
# ComponentBatchLike (rerun's protocol: an `as_arrow_array()` method), and skipping the
# archetype's per-call conversion makes a send 3x cheaper for strips, 20 % for scalars.


class _ArrowBatch:
    """A ComponentBatchLike over a ready Arrow array."""

    __slots__ = ("_array",)

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _descriptor(columns: Iterable[rr.ComponentColumn], component: str) -> rr.ComponentDescriptor:
    """The descriptor rerun itself gives `component` (e.g. "Arrows2D:origins")."""
    for column in columns:
        descriptor = column.component_descriptor()
        if descriptor.component == component:
            return descriptor
    raise LookupError(component)


_XY = np.zeros((1, 2))
_STRIP = np.zeros((1, 2, 2))
D_SCALARS = _descriptor(rr.Scalars.columns(scalars=[0.0]), "Scalars:scalars")
D_STRIPS = _descriptor(rr.LineStrips2D.columns(strips=_STRIP), "LineStrips2D:strips")
D_ORIGINS = _descriptor(rr.Arrows2D.columns(origins=_XY, vectors=_XY), "Arrows2D:origins")
D_VECTORS = _descriptor(rr.Arrows2D.columns(origins=_XY, vectors=_XY), "Arrows2D:vectors")
D_POSITIONS = _descriptor(rr.Points2D.columns(positions=_XY), "Points2D:positions")
D_ARROW_LABELS = _descriptor(
    rr.Arrows2D.columns(origins=_XY, vectors=_XY, labels=["f"]), "Arrows2D:labels"
)
_T_VEC2 = rr.components.Position2DBatch(_XY).as_arrow_array().type
_T_STRIP = rr.components.LineStrip2DBatch(list(_STRIP)).as_arrow_array().type
_OFFSETS: dict[tuple[int, int], npt.NDArray[np.int32]] = {}


def _offsets(n: int, k: int) -> npt.NDArray[np.int32]:
    """0, k, 2k, …, nk: n rows of k items each."""
    offsets = _OFFSETS.get((n, k))
    if offsets is None:
        offsets = _OFFSETS.setdefault((n, k), np.arange(0, n * k + 1, k, dtype=np.int32))
    return offsets


def _column(
    descriptor: rr.ComponentDescriptor, array: pa.Array, n: int, per_row: int = 1
) -> rr.ComponentColumn:
    return rr.ComponentColumn(descriptor, _ArrowBatch(array), offsets=_offsets(n, per_row))


def _scalar_column(values: Array) -> rr.ComponentColumn:
    """An (n,) or (n, k) array as n rows of k scalars."""
    n = values.shape[0]
    k = 1 if values.ndim == 1 else values.shape[1]
    flat = pa.array(np.ascontiguousarray(values, dtype=np.float64).ravel())
    return _column(D_SCALARS, flat, n, k)


def _vec2(xy: Array) -> pa.Array:
    """(m, 2) floats as m Position2D / Vector2D values."""
    flat = pa.array(np.ascontiguousarray(xy, dtype=np.float32).ravel())
    return pa.FixedSizeListArray.from_arrays(flat, type=_T_VEC2)


def _strips(points: Array) -> pa.Array:
    """(m, p, 2) floats as m line strips of p points."""
    m, p, _ = points.shape
    return pa.ListArray.from_arrays(
        pa.array(_offsets(m, p)), _vec2(points.reshape(m * p, 2)), type=_T_STRIP
    )


class RerunLogger:
    """One process's stream into the run's shared recording (context manager; idempotent close).

    `log_rows(source, columns)` takes a batch of trace rows (the columns of `MASTER_COLUMNS` or
    `SLAVE_COLUMNS`, or the link's `channel_energy_J`) and sends each entity with one
    `send_columns`. `kind` (a `RunKind`) says what the run is: which entities are logged (the
    coupling ones in bilateral runs) and which blueprint goes with them. The safety lane
    comes from the slave's `safety` column; the events of the safety supervisor come from
    `log_safety_transition` (one per transition), or, with `safety_events_from_rows=True`,
    from the changes of that column (for a caller that has only the trace rows).

    A batch costs one call per entity (40-150 µs each, ~31 for master + slave, ~39 in
    bilateral runs), so a real-time loop passes `defer=True` and calls `pump()` once per tick:
    the work is then spread over the following ticks and no tick pays for a whole batch
    (docs/RERUN.md, "Cost at 1 kHz").
    """

    def __init__(
        self,
        spec: RerunSpec,
        *,
        role: str,
        session: str,
        run_id: str,
        wall_clock: bool,
        H_true_kg: float | Sequence[float] | None = None,
        link_lengths_m: tuple[float, float] = (1.0, 0.8),
        rest_point_m: tuple[float, float] = (1.8, 0.0),
        arm_period_s: float = 1.0 / 30.0,
        force_scale_m_per_N: float = 0.02,
        split_files: bool = True,
        kind: RunKind | None = None,
        safety_events_from_rows: bool = False,
        footer: bool = True,
    ) -> None:
        """`split_files=False` makes `save=PATH` write PATH itself (one process owns the run);
        `footer=False` saves it without the RRD footer, whose index of every chunk the file
        sink holds in memory until it is closed (for a process that logs for hours)."""
        if not _ROLE_RE.match(role):
            raise ConfigError(f"rerun role {role!r} must be 1-32 letters, digits, '_' or '-'")
        self.spec = spec
        self.role = role
        self.session = session
        self.run_id = run_id
        self.wall_clock = wall_clock
        self.recording_id = recording_id_for(session, run_id)
        self.link_lengths_m = link_lengths_m
        self.rest_point_m = rest_point_m
        self.arm_period_s = arm_period_s
        self.force_scale_m_per_N = force_scale_m_per_N
        # None: what it was before the kinds (one-way, the default blueprint, no run_kind)
        self.kind_given = kind is not None
        self.kind = kind or RunKind(reach_m=sum(link_lengths_m))
        self.safety_events_from_rows = safety_events_from_rows
        self.footer = footer
        self.path: Path | None = None
        self.server_url: str | None = None
        self._H_true = self._two(H_true_kg)
        self._lock = threading.RLock()
        self._pending: deque[_Send] = deque()
        self._styled: set[str] = set()
        self._next_arm_slot: dict[str, float] = {}
        self._last_safety: float | None = None
        self._last_t_s = 0.0
        self._netem: dict[str, str] = {}
        self._closed = False
        self._rec: rr.RecordingStream | None = None
        if spec.enabled:
            self._rec = self._open(split_files)

    # ------------------------------------------------------------------ setup / teardown

    def _open(self, split_files: bool) -> rr.RecordingStream:
        rec = rr.RecordingStream(APP_ID, recording_id=self.recording_id)
        # sim_time (and wall_time when real-time) are the only timelines: rr.log would add
        # log_time/log_tick, which differ between runs of the same seed
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        # not told what the run is: the layout of a run over a relay, as before the kinds
        blueprint = make_blueprint(
            self.kind if self.kind_given else dataclasses.replace(self.kind, network=True)
        )
        spec = self.spec
        # spawn/connect: the blueprint is sent after connecting, as data. Given to
        # connect_grpc(default_blueprint=…) it blocks the caller for as long as no viewer
        # listens at the URL (rerun-sdk 0.41); without it the connect waits at most ~5 s.
        if spec.mode == "spawn":
            rec.spawn()
            rec.send_blueprint(blueprint, make_active=False, make_default=True)
        elif spec.mode == "connect":
            rec.connect_grpc(spec.url or DEFAULT_URL)
            rec.send_blueprint(blueprint, make_active=False, make_default=True)
        elif spec.mode == "serve":
            self.server_url = rec.serve_grpc(
                grpc_port=spec.port or DEFAULT_GRPC_PORT, default_blueprint=blueprint
            )
            log.info("rerun: serving the recording at %s", self.server_url)
        elif spec.mode == "save":
            assert spec.path is not None  # checked by RerunSpec
            path = role_path(spec.path, self.role) if split_files else spec.path
            path.parent.mkdir(parents=True, exist_ok=True)
            # the parts carry no blueprint: merge_recordings adds exactly one
            rec.save(
                path,
                default_blueprint=None if split_files else blueprint,
                write_footer=self.footer,
            )
            self.path = path
            log.info("rerun: %s saves its part of the recording to %s", self.role, path)
        rec.send_recording_name(f"telerehab {self.session} {self.run_id}")
        rec.send_property(
            f"process_{self.role}", rr.AnyValues(role=self.role, session=self.session,
                                                 run_id=self.run_id, wall_clock=self.wall_clock)
        )  # fmt: skip
        if self.kind_given:  # read back by infer_run_kind (the merge picks its blueprint)
            rec.send_property(RUN_KIND_PROPERTY, rr.AnyValues(**dataclasses.asdict(self.kind)))
        rec.log(
            "slave/safety/state",
            rr.StateConfiguration(
                values=list(SAFETY_STATES), colors=np.array(SAFETY_COLORS, dtype=np.uint32)
            ),
            static=True,
        )
        for name, text in HEADING_TEXT.items():
            rec.log(f"{HEADINGS}/{name}", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN),
                    static=True)  # fmt: skip
        return rec

    @property
    def enabled(self) -> bool:
        return self._rec is not None and not self._closed

    @property
    def pending(self) -> int:
        """Sends queued by `defer=True` calls and not yet done by `pump()`."""
        return len(self._pending)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def flush(self, timeout_s: float = 5.0) -> None:
        """Do every queued send and push the stream to its sink (file, viewer, server)."""
        with self._lock:
            if not self.enabled:
                return
            self._drain()
            assert self._rec is not None
            self._rec.flush(timeout_sec=timeout_s)

    def close(self, timeout_s: float = 5.0) -> None:
        """Flush and close the sink; a saved file is complete (footer written) afterwards.

        Idempotent, and safe from a signal handler that interrupted a log call (the lock is
        re-entrant; later log calls are no-ops).
        """
        with self._lock:
            if self._closed:
                return
            rec = self._rec
            try:
                if rec is not None:
                    self._drain()
                    try:
                        rec.flush(timeout_sec=timeout_s)
                    except RuntimeError as exc:  # a viewer/proxy that never answered
                        log.warning("rerun: %s could not flush its recording: %s", self.role, exc)
                    rec.disconnect()
            finally:
                self._closed = True
                self._pending.clear()
            if rec is not None:
                log.debug("rerun: %s closed its recording stream", self.role)

    # ------------------------------------------------------------------ queue

    def _submit(
        self,
        plan: Callable[..., list[_Send]],
        defer: bool,
        *args: object,
    ) -> None:
        """Run `plan(*args)` and its sends now, or queue the plan for `pump()`.

        A queued plan is itself one pump step: when it runs, its sends go to the front of the
        queue, so a batch costs the tick that logs it nothing and later ticks one step each.
        """
        if not defer:
            # through the queue, after what is queued already: a signal handler that calls
            # close() while this runs still sends the rest of the batch
            self._pending.extend(plan(*args))
            self._drain()
            return

        def expand() -> None:
            self._pending.extendleft(reversed(plan(*args)))

        self._pending.append(expand)

    def _drain(self) -> None:
        while self._pending:
            self._pending.popleft()()

    def pump(self, max_sends: int = 1) -> int:
        """Do up to `max_sends` queued sends (call once per tick); returns how many remain."""
        with self._lock:
            for _ in range(min(max_sends, len(self._pending))):
                self._pending.popleft()()
            return len(self._pending)

    # ------------------------------------------------------------------ low-level sends

    def _scalars(self, path: str, idx: _Index, values: Callable[[], Array]) -> _Send:
        def send() -> None:
            assert self._rec is not None
            self._rec.send_columns(path, indexes=idx.columns(), columns=[_scalar_column(values())])

        return send

    def _static(self, path: str, archetype: rr.AsComponents) -> _Send:
        def send() -> None:
            assert self._rec is not None
            self._rec.log(path, archetype, static=True)

        return send

    def _style(self, series: _Series) -> list[_Send]:
        if series.path in self._styled:
            return []
        self._styled.add(series.path)
        lines = rr.SeriesLines(
            names=list(series.names), colors=list(series.colors), widths=series.widths
        )
        return [self._static(series.path, lines)]

    def _set_time(self, sim_time_s: float | None, wall_ns: int | None = None) -> None:
        assert self._rec is not None
        t = self._last_t_s if sim_time_s is None else sim_time_s
        self._rec.set_time(TIMELINE, duration=np.timedelta64(round(t * 1e9), "ns"))
        if self.wall_clock:
            now = time.time_ns() if wall_ns is None else int(wall_ns)
            self._rec.set_time(WALL_TIMELINE, timestamp=np.datetime64(now, "ns"))

    @staticmethod
    def _two(value: float | Sequence[float] | None) -> tuple[float, float] | None:
        if value is None:
            return None
        if isinstance(value, int | float):
            return float(value), float(value)
        hx, hy = value
        return float(hx), float(hy)

    # ------------------------------------------------------------------ trace rows

    def log_rows(
        self,
        source: str,
        columns: Mapping[str, npt.ArrayLike],
        *,
        H_true_kg: float | Sequence[float] | None = None,
        defer: bool = False,
    ) -> None:
        """A batch of new trace rows of `source` ("master", "slave" or "link") on sim_time.

        `columns` maps trace column names (as in MASTER_COLUMNS / SLAVE_COLUMNS, optionally
        prefixed "master." / "slave."; for "link" `channel_energy_J`, as traces.parquet's
        `link.channel_energy_J` or `channel_energy_columns` / `ChannelEnergyMeter` give it) to
        equal-length arrays; `t_s` is required, a `wall_ns`
        column adds the wall_time timeline when the logger was made with wall_clock=True.
        Entities whose input columns are missing are skipped. The arms are logged from the same
        rows, decimated to `arm_period_s`. With `defer=True` the sends wait for `pump()`; the
        arrays must then not be modified by the caller until they are sent.
        """
        if source not in SOURCES:
            raise ValueError(f"rerun source {source!r} must be one of {SOURCES}")
        if "t_s" not in columns and f"{source}.t_s" not in columns:
            raise ValueError(f"log_rows({source!r}): the batch has no 't_s' column")
        with self._lock:
            if H_true_kg is not None:
                self._H_true = self._two(H_true_kg)
            if not self.enabled:
                return
            t_s = np.asarray(columns.get("t_s", columns.get(f"{source}.t_s")))
            if t_s.size:  # events logged meanwhile default to the newest time seen
                self._last_t_s = max(self._last_t_s, float(t_s[-1]))
            # a shallow copy: a deferred plan must not see the caller's dict change
            self._submit(self._plan_rows, defer, source, dict(columns))

    def _plan_rows(self, source: str, columns: Mapping[str, npt.ArrayLike]) -> list[_Send]:
        cols = self._normalise(source, columns)
        t_s = cols["t_s"]
        if t_s.size == 0:
            return []
        wall = cols.get("wall_ns") if self.wall_clock else None
        idx = _Index(_sim_ns(t_s), None if wall is None else _wall_ns(wall))
        self._last_t_s = max(self._last_t_s, float(t_s[-1]))
        sends: list[_Send] = []
        for series in series_for(source, self.kind):
            sends += self._series_sends(series, cols, idx)
        if source == "slave":
            sends += self._slave_extras(cols, idx)
        if source != "link":
            sends += self._arm_sends(source, cols, t_s, idx)
        return sends

    @staticmethod
    def _normalise(source: str, columns: Mapping[str, npt.ArrayLike]) -> dict[str, Array]:
        prefix = f"{source}."
        return {
            name.removeprefix(prefix): np.asarray(values, dtype=np.float64)
            for name, values in columns.items()
        }

    def _series_sends(self, series: _Series, cols: dict[str, Array], idx: _Index) -> list[_Send]:
        if not all(c in cols for c in series.inputs):
            return []
        inputs = [cols[c] for c in series.inputs]
        build = series.build or _stack
        if series.H_axis is not None:
            h_true = np.nan if self._H_true is None else self._H_true[series.H_axis]

            def build(h_hat: Array, h_true: float = h_true) -> Array:
                return np.column_stack((np.full_like(h_hat, h_true), h_hat))

        return [*self._style(series), self._scalars(series.path, idx, lambda: build(*inputs))]

    def _slave_extras(self, cols: dict[str, Array], idx: _Index) -> list[_Send]:
        return self._safety_sends(cols["safety"], idx) if "safety" in cols else []

    def _safety_sends(self, safety: Array, idx: _Index) -> list[_Send]:
        """The safety lane: a StateChange at every change of the state (and the first row);
        with safety_events_from_rows also one text event per change."""
        safety = np.rint(safety)  # an index into SAFETY_STATES carried as a float column
        last = np.nan if self._last_safety is None else self._last_safety
        prev = np.concatenate(([last], safety[:-1]))
        changed = np.flatnonzero((safety != prev) & ~(np.isnan(safety) & np.isnan(prev)))
        first_ever = self._last_safety is None
        self._last_safety = float(safety[-1])
        if changed.size == 0:
            return []
        states = [self._safety_name(v) for v in safety[changed]]
        sub = idx.subset(changed)
        sends: list[_Send] = [
            lambda: self._send_columns("slave/safety/state", sub,
                                       rr.StateChange.columns(state=states)),
        ]  # fmt: skip
        if self.safety_events_from_rows:
            # the first state of the run is no transition
            keep = changed[1:] if first_ever else changed
            if keep.size:
                texts = [
                    safety_event_text(self._safety_name(prev[k]), self._safety_name(safety[k]))
                    for k in keep
                ]
                levels = [safety_event_level(self._safety_name(safety[k])) for k in keep]
                sub_events = idx.subset(keep)
                sends.append(
                    lambda: self._send_columns("events/slave", sub_events,
                                               rr.TextLog.columns(text=texts, level=levels))
                )  # fmt: skip
        return sends

    def _send_columns(self, path: str, idx: _Index, columns: Iterable[rr.ComponentColumn]) -> None:
        assert self._rec is not None
        self._rec.send_columns(path, indexes=idx.columns(), columns=columns)

    def log_safety_transition(
        self,
        t_s: float,
        before: str,
        after: str,
        reason: str = "",
        *,
        gap_s: float | None = None,
    ) -> None:
        """One event for one change of the slave's safety state (slave_site.safety.Transition:
        t_s, before, after, reason, gap_s), at its sim time, in words. A STOPPED also goes
        into the safety lane, where it is held for a short while after the end of the run, so
        that the lane shows it (rows stop at the end of the run: none carries the STOPPED)."""
        with self._lock:
            if not self.enabled:
                return
            assert self._rec is not None
            self._set_time(t_s)
            self._rec.log(
                "events/slave",
                rr.TextLog(safety_event_text(before, after, reason, gap_s),
                           level=safety_event_level(after, reason)),
            )  # fmt: skip
            if after == "STOPPED":
                self._rec.log("slave/safety/state", rr.StateChange(state=after))
                tail = max(STOPPED_TAIL_MIN_S, STOPPED_TAIL_FRACTION * t_s)
                self._rec.set_time(TIMELINE, duration=np.timedelta64(round((t_s + tail) * 1e9),
                                                                     "ns"))  # fmt: skip
                self._rec.log("slave/safety/state", rr.StateChange(state=after))

    @staticmethod
    def _safety_name(value: float) -> str:
        if not np.isfinite(value):
            return "?"
        i = int(value)
        return SAFETY_STATES[i] if 0 <= i < len(SAFETY_STATES) else f"#{i}"

    # ------------------------------------------------------------------ arms

    def log_arms(
        self, source: str, columns: Mapping[str, npt.ArrayLike], *, defer: bool = False
    ) -> None:
        """The 2D arm view from trace rows of `source`, decimated to one pose per arm_period_s.

        log_rows calls this itself; call it directly only for rows not passed to log_rows.
        The master draws its arm (desired pose red, actual grey); the slave its arm, the contact
        force as an arrow at the hand, the received x_M and reference x_m, and the rest point.
        """
        if source not in ARM_SOURCES:
            raise ValueError(f"rerun arm source {source!r} must be one of {ARM_SOURCES}")
        with self._lock:
            if not self.enabled:
                return
            self._submit(self._plan_arms, defer, source, dict(columns))

    def _plan_arms(self, source: str, columns: Mapping[str, npt.ArrayLike]) -> list[_Send]:
        cols = self._normalise(source, columns)
        if "t_s" not in cols or cols["t_s"].size == 0:
            return []
        t_s = cols["t_s"]
        wall = cols.get("wall_ns") if self.wall_clock else None
        idx = _Index(_sim_ns(t_s), None if wall is None else _wall_ns(wall))
        return self._arm_sends(source, cols, t_s, idx)

    def _arm_rows(self, source: str, t_s: Array) -> npt.NDArray[np.intp]:
        """Rows of this batch that start a new arm_period_s slot not drawn yet."""
        if self.arm_period_s <= 0:
            return np.empty(0, dtype=np.intp)
        slot = np.floor(t_s / self.arm_period_s + 1e-9)
        first_in_slot = np.concatenate(([True], slot[1:] != slot[:-1]))
        fresh = np.flatnonzero(first_in_slot & (slot >= self._next_arm_slot.get(source, -np.inf)))
        if fresh.size:
            self._next_arm_slot[source] = float(slot[fresh[-1]]) + 1.0
        return fresh

    def _chain(self, q1: Array, q2: Array, hand: tuple[Array, Array] | None = None) -> Array:
        """(n, 3, 2) shoulder, elbow, hand of the 2-link arm, y flipped for the 2D view."""
        r1, r2 = self.link_lengths_m
        pts = np.zeros((q1.size, 3, 2))
        pts[:, 1, 0], pts[:, 1, 1] = r1 * np.cos(q1), r1 * np.sin(q1)
        if hand is None:
            pts[:, 2, 0] = pts[:, 1, 0] + r2 * np.cos(q1 + q2)
            pts[:, 2, 1] = pts[:, 1, 1] + r2 * np.sin(q1 + q2)
        else:
            pts[:, 2, 0], pts[:, 2, 1] = hand
        pts[..., 1] *= ARM_Y_SIGN
        return pts

    def _arm_sends(
        self, source: str, cols: dict[str, Array], t_s: Array, idx: _Index
    ) -> list[_Send]:
        """Pick the decimated rows now; the geometry is built when the send runs."""
        rows = self._arm_rows(source, t_s)
        if rows.size == 0:
            return []
        sub = idx.subset(rows)
        have = cols.keys()

        def pick(*names: str) -> list[Array] | None:
            return [cols[c][rows] for c in names] if all(c in have for c in names) else None

        sends = self._arm_styles(source)
        if source == "master":
            q, qd = pick("q1_rad", "q2_rad"), pick("qd1_rad", "qd2_rad")
            if q is not None:
                sends.append(lambda: self._send_master_arm(sub, q, qd))
                fr = pick("fr_x_N", "fr_y_N") if self.kind.coupled else None
                if fr is not None:
                    sends.append(lambda: self._send_felt_force(sub, q, fr))
            return sends
        qs, xs, fe = pick("qs1_rad", "qs2_rad"), pick("xs_x_m", "xs_y_m"), pick("fe_x_N", "fe_y_N")
        targets = pick("xM_x_m", "xM_y_m", "xref_x_m", "xref_y_m")
        if qs is not None:
            sends.append(lambda: self._send_slave_arm(sub, qs, xs))
        if xs is not None and fe is not None:
            sends.append(lambda: self._send_force(sub, xs, fe))
        if targets is not None:
            sends.append(lambda: self._send_targets(sub, targets))
        return sends

    def _legend(self, path: str, items: Sequence[tuple[str, Rgb]]) -> _Send:
        """A static key under a robot: one line of words per item, in the item's colour."""
        R = self.kind.reach_m
        pts = [[0.45 * R, ARM_Y_SIGN * -(1.08 + 0.14 * k) * R] for k in range(len(items))]
        return self._static(path, rr.Points2D(
            pts, labels=[t for t, _ in items], colors=[c for _, c in items], radii=0.001,
            show_labels=True))  # fmt: skip

    def _title(self, path: str, text: str, color: Rgb) -> _Send:
        R = self.kind.reach_m
        return self._static(path, rr.Points2D(
            [[0.45 * R, ARM_Y_SIGN * 1.2 * R]], radii=0.001, colors=[color], labels=[text],
            show_labels=True))  # fmt: skip

    def _arm_styles(self, source: str) -> list[_Send]:
        key = f"arm/{source}"
        if key in self._styled:
            return []
        self._styled.add(key)
        R = self.kind.reach_m
        base = self._static(f"arm/{source}/base", rr.Points2D(
            [[0.0, 0.0]], radii=0.07, colors=[(110, 110, 110)]))  # fmt: skip
        if source == "master":
            felt = [("arrow: f_r, felt by the therapist", DIRECTION_COLORS["s2m"])]
            return [
                base,
                self._static("arm/master/links", rr.LineStrips2D.from_fields(
                    colors=[ARM_DESIRED, ARM_MASTER], radii=[0.012, 0.035])),
                self._static("arm/master/felt_force", rr.Arrows2D.from_fields(
                    colors=[DIRECTION_COLORS["s2m"]], radii=[0.02], show_labels=True)),
                self._title("arm/master/title", "THERAPIST'S ROBOT (master)", ARM_MASTER),
                self._legend("arm/master/legend", [
                    ("thick: the therapist's robot arm", ARM_MASTER),
                    ("thin: its desired pose q_d", ARM_DESIRED),
                    *(felt if self.kind.coupled else []),
                ]),
                # the scale: a 1 m bar under the key
                self._static("arm/scale", rr.LineStrips2D(
                    [[[0.0, ARM_Y_SIGN * -1.58 * R], [1.0, ARM_Y_SIGN * -1.58 * R]]],
                    radii=0.015, colors=[(200, 200, 200)], labels=["scale: 1 m"],
                    show_labels=True)),
            ]  # fmt: skip
        x0, y0 = self.rest_point_m
        return [
            # the patient's robot is drawn to the right of the therapist's
            self._static("arm/slave", rr.Transform3D(translation=[slave_offset_m(R), 0.0, 0.0])),
            base,
            self._static("arm/slave/links", rr.LineStrips2D.from_fields(
                colors=[ARM_SLAVE], radii=[0.035])),
            self._title("arm/slave/title", "PATIENT'S ROBOT (slave), holding the patient",
                        ARM_SLAVE),
            self._static("arm/slave/patient_rest", rr.Points2D(
                [[x0, ARM_Y_SIGN * y0]], radii=0.05, colors=[REST])),
            self._static("arm/slave/force", rr.Arrows2D.from_fields(
                colors=[FORCE], radii=[0.02], show_labels=True)),
            self._static("arm/slave/targets", rr.Points2D.from_fields(
                colors=[DIRECTION_COLORS["m2s"], TARGET], radii=[0.045, 0.025])),
            self._static("arm/slave/give", rr.LineStrips2D.from_fields(
                colors=[TARGET], radii=[0.006])),
            self._legend("arm/slave/legend", [
                ("thick: the patient's robot arm", ARM_SLAVE),
                ("big dot: x_M, therapist's hand (received)", DIRECTION_COLORS["m2s"]),
                ("small dot: x_m, target: x_M giving way", TARGET),
                ("teal dot: the patient's rest point", REST),
                ("arrow: f_e, the force on the patient", FORCE),
            ]),
        ]  # fmt: skip

    def _send(self, path: str, idx: _Index, *columns: rr.ComponentColumn) -> None:
        assert self._rec is not None
        self._rec.send_columns(path, indexes=idx.columns(), columns=columns)

    def _send_master_arm(self, sub: _Index, q: list[Array], qd: list[Array] | None) -> None:
        actual = self._chain(*q)
        n = actual.shape[0]
        if qd is None:  # one strip per row: the actual arm only
            self._send("arm/master/links", sub, _column(D_STRIPS, _strips(actual), n))
            return
        # two strips per row: desired (thin, underneath) then actual
        both = np.stack((self._chain(*qd), actual), axis=1).reshape(2 * n, 3, 2)
        self._send("arm/master/links", sub, _column(D_STRIPS, _strips(both), n, 2))

    def _send_slave_arm(self, sub: _Index, qs: list[Array], xs: list[Array] | None) -> None:
        # the hand is drawn at the slave's own end-effector state when it is there
        chain = self._chain(*qs, hand=None if xs is None else (xs[0], xs[1]))
        self._send("arm/slave/links", sub, _column(D_STRIPS, _strips(chain), chain.shape[0]))

    def _arrow(self, path: str, sub: _Index, origins: Array, f: list[Array], what: str) -> None:
        """An arrow per row at `origins` (view coordinates) for the force f [N], with its value."""
        n = origins.shape[0]
        vectors = self.force_scale_m_per_N * np.column_stack((f[0], ARM_Y_SIGN * f[1]))
        labels = [f"{what} {v:.1f} N" for v in np.hypot(f[0], f[1])]
        self._send(
            path,
            sub,
            _column(D_ORIGINS, _vec2(origins), n),
            _column(D_VECTORS, _vec2(vectors), n),
            _column(D_ARROW_LABELS, pa.array(labels, type=pa.utf8()), n),
        )

    def _send_force(self, sub: _Index, xs: list[Array], fe: list[Array]) -> None:
        self._arrow("arm/slave/force", sub, np.column_stack((xs[0], ARM_Y_SIGN * xs[1])), fe,
                    "f_e")  # fmt: skip

    def _send_felt_force(self, sub: _Index, q: list[Array], fr: list[Array]) -> None:
        hand = self._chain(*q)[:, 2, :]
        self._arrow("arm/master/felt_force", sub, hand, fr, "f_r")

    def _send_targets(self, sub: _Index, xy: list[Array]) -> None:
        """Two points per row: the received x_M and the target x_m."""
        n = xy[0].size
        pts = np.empty((n, 2, 2))
        pts[:, 0, 0], pts[:, 0, 1] = xy[0], ARM_Y_SIGN * xy[1]
        pts[:, 1, 0], pts[:, 1, 1] = xy[2], ARM_Y_SIGN * xy[3]
        self._send(
            "arm/slave/targets", sub, _column(D_POSITIONS, _vec2(pts.reshape(2 * n, 2)), n, 2)
        )
        # the give: a thin line from x_M to x_m (the impedance model's deviation δ)
        self._send("arm/slave/give", sub, _column(D_STRIPS, _strips(pts), n))

    # ------------------------------------------------------------------ network

    def log_network(
        self,
        direction: str,
        sim_time_s: float | npt.ArrayLike,
        latency_ms: float | npt.ArrayLike,
        delivered: float | npt.ArrayLike,
        dropped: float | npt.ArrayLike,
        queue_depth: float | npt.ArrayLike,
        *,
        wall_ns: int | npt.ArrayLike | None = None,
        defer: bool = False,
    ) -> None:
        """Per-direction link statistics (scalars or equal-length arrays, one sample per time).

        `delivered`/`dropped` are cumulative counts, `queue_depth` the messages in flight,
        `latency_ms` the one-way latency of what was delivered (NaN when nothing was).
        """
        if not _ROLE_RE.match(direction):
            raise ValueError(f"network direction {direction!r} must be a simple name like 'm2s'")
        with self._lock:
            if not self.enabled:
                return
            t = _as_array(sim_time_s)
            values = {
                "latency_ms": _as_array(latency_ms),
                "delivered": _as_array(delivered),
                "dropped": _as_array(dropped),
                "queue_depth": _as_array(queue_depth),
            }
            for name, v in values.items():
                if v.shape != t.shape:
                    raise ValueError(f"log_network: {name} has {v.size} values for {t.size} times")
            wall = None
            if self.wall_clock and wall_ns is not None:
                wall = _wall_ns(np.atleast_1d(np.asarray(wall_ns, dtype=np.int64)))
            idx = _Index(_sim_ns(t), wall)
            self._last_t_s = max(self._last_t_s, float(t[-1]))
            sends: list[_Send] = []
            for s in network_series(direction):
                inputs = [values[c] for c in s.inputs]
                build = s.build or _stack
                sends += [*self._style(s),
                          self._scalars(s.path, idx, lambda i=inputs, b=build: b(*i))]  # fmt: skip
            self._submit(lambda: sends, defer)

    def log_netem_settings(
        self, direction: str, text: str, *, sim_time_s: float | None = None
    ) -> None:
        """The current netem settings of one direction: a text document per direction, one
        for both (`network/settings`, the Network panels), and an event line when they change."""
        if not _ROLE_RE.match(direction):
            raise ValueError(f"network direction {direction!r} must be a simple name like 'm2s'")
        with self._lock:
            if not self.enabled:
                return
            assert self._rec is not None
            self._set_time(sim_time_s)
            changed = self._netem.get(direction) != text
            self._netem[direction] = text
            self._rec.log(
                f"network/{direction}/netem",
                rr.TextDocument(
                    f"**{direction}** netem: `{text}`", media_type=rr.MediaType.MARKDOWN
                ),
            )
            self._rec.log("network/settings", rr.TextDocument(
                netem_table(self._netem), media_type=rr.MediaType.MARKDOWN))  # fmt: skip
            if changed:
                event = rr.TextLog(f"Network {DIRECTION_WORDS.get(direction, direction)}: "
                                   f"netem {text}", level="INFO")  # fmt: skip
                self._rec.log(f"events/{self.role}", event)

    # ------------------------------------------------------------------ events

    def log_event(self, text: str, level: str = "INFO", *, sim_time_s: float | None = None) -> None:
        """A text event under events/<role> at sim_time_s (default: the latest time logged)."""
        with self._lock:
            if not self.enabled:
                return
            assert self._rec is not None
            self._set_time(sim_time_s)
            self._rec.log(f"events/{self.role}", rr.TextLog(text, level=level.upper()))

    # ------------------------------------------------------------------ a whole in-process run

    def log_inproc_result(self, result: Any) -> None:
        """Everything of an in-process run (telerehab.engine.RunResult), after the fact: both
        sites' traces, the link's energy (bilateral), the configured netem settings and one
        event per safety transition."""
        cfg = result.cfg
        cols = {}
        for role, core in (("master", result.master), ("slave", result.slave)):
            rows, _ = core.trace.since(0)
            cols[role] = columns_from_rows(rows, core.trace.columns)
            self.log_rows(role, cols[role])
        if self.kind.coupled:
            self.log_rows("link", channel_energy_columns(cols["master"], cols["slave"],
                                                         cfg.run.dt_s))  # fmt: skip
        if self.kind.watch_link:
            for d in DIRECTIONS:
                text = getattr(cfg.network, d).to_text()
                self.log_netem_settings(d, text or "(none)", sim_time_s=0.0)
        for tr in result.slave.supervisor.transitions:
            self.log_safety_transition(tr.t_s, tr.before, tr.after, tr.reason, gap_s=tr.gap_s)
