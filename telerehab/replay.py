"""Replay a run's arrivals through the pure cores: is the run the model, bit for bit?

At every tick a site applies the newest peer sample it holds, and its trace records which
one: the slave's `master_seq`, the master's `fb_seq`. Fed the same samples at the same
ticks, the pure cores (`MasterCore`, `SlaveCore`) compute the same traces bit for bit,
whatever the link and the machine did: in a live run the network, the relay and the
scheduler decide only *when* a sample arrives. `replay_run` re-runs the cores in process on
a run folder's recorded arrivals (`telerehab.engine.replay_arrivals`) and compares every
column of both traces, a chunk at a time (an hour's run in bounded memory). Beside it, the
same config over an ideal link (each sample applied at the tick it was sent, as the
in-process engine with no impairment): so a live run's difference from the paper's
zero-delay run is seen to be its arrivals' timing, or not. `telerehab replay DIR` prints it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from common.config import Config, config_from_dict
from common.errors import ConfigError, TelerehabError
from master_site.core import MASTER_COLUMNS
from slave_site.core import SLAVE_COLUMNS
from telerehab.engine import replay_arrivals
from telerehab_runtime.files import load_trajectory, read_text
from telerehab_runtime.tracefile import read_trace

ROLES = ("master", "slave")
COLUMNS = {"master": MASTER_COLUMNS, "slave": SLAVE_COLUMNS}
# the column of each site's trace that says which peer sample it held at each tick
HELD = {"master": "fb_seq", "slave": "master_seq"}
# recorded rows read at a time [rows]
READ_ROWS = 16384


@dataclass
class Difference:
    """The first tick at which a replayed trace differs from the run's, and where."""

    role: str
    tick: int
    column: str
    recorded: float
    replayed: float


@dataclass
class ReplayReport:
    """What `replay_run` found."""

    run_dir: Path
    dt_s: float
    # ticks in each site's recorded trace, and how many of them the replay compared
    recorded: dict[str, int]
    compared: dict[str, int]
    # per site, the first difference (None: identical over the ticks compared)
    differences: dict[str, Difference | None]
    # why a site's replay stopped before the end of its trace (None: it did not)
    cut: dict[str, str | None]
    # Ĥ [kg] (x, y) at the slave's last tick compared: "run", "replayed", "ideal link"
    H_hat: dict[str, list[float]] = field(default_factory=dict)
    # the slave's ticks, from its first sample to the master's last tick, at which its
    # master sample did not advance by one (none arrived: the last one held again; or it
    # skipped ahead), and how many ticks that span has
    slave_irregular_ticks: int = 0
    slave_ticks_with_master: int = 0
    # what may make a replay differ other than the code: the two sites' configs differ, no
    # slave report (a stop request cannot be replayed)
    warnings: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        """Every tick compared is equal, and every recorded tick was compared."""
        return all(d is None for d in self.differences.values()) and self.compared == self.recorded

    @property
    def exit_status(self) -> int:
        """0: identical; 1: a trace differs; 3: no difference, but a site's replay stopped
        early (a killed peer's trace ends first, or a peer restarted)."""
        if any(d is not None for d in self.differences.values()):
            return 1
        return 0 if self.compared == self.recorded else 3


class _Compare:
    """Replayed rows of one site against its recorded trace, chunk by chunk: the first
    difference, how many rows were compared, and the last row of each."""

    def __init__(self, role: str, batches: Iterator[pa.RecordBatch]) -> None:
        self.role = role
        self.columns = COLUMNS[role]
        self._batches = batches
        self._pending = np.empty((0, len(self.columns)))
        self.ticks = 0
        self.first: Difference | None = None
        self.last_recorded: np.ndarray | None = None
        self.last_replayed: np.ndarray | None = None

    def _take(self, n: int) -> np.ndarray:
        while len(self._pending) < n:
            batch = next(self._batches, None)
            if batch is None:
                break
            missing = [c for c in self.columns if c not in batch.schema.names]
            if missing:
                raise TelerehabError(
                    f"replay: the {self.role} trace lacks columns {missing} (written by "
                    "another version of telerehab?)"
                )
            rows = np.column_stack(
                [batch.column(c).to_numpy(zero_copy_only=False) for c in self.columns]
            ).astype(np.float64)
            self._pending = np.concatenate([self._pending, rows])
        taken, self._pending = self._pending[:n], self._pending[n:]
        return taken

    def feed(self, rows: list[tuple[float, ...]]) -> None:
        if not rows:
            return
        mine = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(self.columns))
        theirs = self._take(len(mine))
        mine = mine[: len(theirs)]
        same = (theirs == mine) | (np.isnan(theirs) & np.isnan(mine))
        if self.first is None and not same.all():
            row, col = np.argwhere(~same)[0]
            self.first = Difference(
                self.role,
                self.ticks + int(row),
                self.columns[col],
                float(theirs[row, col]),
                float(mine[row, col]),
            )
        if len(mine):
            self.last_recorded, self.last_replayed = theirs[-1], mine[-1]
        self.ticks += len(mine)


def _site_report(run_dir: Path, role: str) -> dict[str, Any] | None:
    try:
        return json.loads((run_dir / role / f"{role}.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None


def _run_config(run_dir: Path, reports: dict[str, dict[str, Any] | None]) -> Config:
    for role, report in reports.items():
        if report is not None and "config" in report:
            try:
                return config_from_dict(report["config"], read_file=read_text)
            except ConfigError as exc:
                raise ConfigError(f"replay: the config in {role}/{role}.json: {exc}") from exc
    raise FileNotFoundError(
        f"replay: {run_dir} has no site report (master/master.json or slave/slave.json); "
        "give it the folder `telerehab run --out` or the sites' --out wrote into"
    )


def _stop_tick(report: dict[str, Any] | None, dt_s: float) -> int | None:
    """The tick at which the slave's supervisor saw a stop request (Ctrl-C), if any."""
    events = ((report or {}).get("safety") or {}).get("events") or []
    for event in events:
        if event.get("reason") == "stop requested":
            return round(event["t_s"] / dt_s)
    return None


def _trace_file(run_dir: Path, role: str) -> Path:
    """The site's trace: its Parquet file, or the stream a killed site left."""
    stem = run_dir / role / role
    for path in (stem.with_suffix(".parquet"), stem.with_suffix(".arrows")):
        if path.exists():
            return path
    raise TelerehabError(
        f"replay: no {role} trace in {run_dir / role}: {role}.parquet (or {role}.arrows, "
        "what a killed site leaves)"
    )


def _unreadable(path: Path, exc: Exception) -> TelerehabError:
    return TelerehabError(f"replay: cannot read {path}: {exc}")


def _open(path: Path, role: str) -> tuple[np.ndarray, Iterator[pa.RecordBatch]]:
    """The seq of the peer sample the site held at each tick (-1: none yet), and its recorded
    trace a chunk at a time. A Parquet file gives its one column first and its rows as they
    are compared; a killed site's stream is read once for both."""
    try:
        if path.suffix == ".parquet":
            column = pq.read_table(path, columns=[HELD[role]]).column(0)
            batches = _parquet_batches(path)
        else:
            table = read_trace(path.with_suffix(""))
            column = table.column(HELD[role])
            batches = iter(table.to_batches(max_chunksize=READ_ROWS))
    except KeyError as exc:
        raise TelerehabError(
            f"replay: {path} has no column {HELD[role]} (written by another version?)"
        ) from exc
    except (pa.ArrowException, OSError) as exc:
        raise _unreadable(path, exc) from exc
    return np.asarray(column.to_numpy(), dtype=np.int64), batches


def _parquet_batches(path: Path) -> Iterator[pa.RecordBatch]:
    try:
        # without pre-buffering: with it, reading a 10-minute trace held ~290 MB at the end,
        # without it ~130 MB whatever the length
        source = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
        yield from source.iter_batches(batch_size=READ_ROWS)
    except (pa.ArrowException, OSError) as exc:
        raise _unreadable(path, exc) from exc


def _H(row: np.ndarray | None) -> list[float]:
    if row is None:
        return []
    cols = SLAVE_COLUMNS
    return [float(row[cols.index("Hhat_x_kg")]), float(row[cols.index("Hhat_y_kg")])]


def _irregular(master_seq: np.ndarray, master_ticks: int) -> tuple[int, int]:
    """Of the slave's ticks from its first master sample to the master's last tick, how many
    held a sample that did not advance by one, and how many there were (after the master
    stopped, a slave winding down holds its last sample: not the link's doing)."""
    seq = master_seq[:master_ticks]
    got = np.flatnonzero(seq >= 0)
    if not len(got):
        return 0, 0
    span = seq[got[0] :]
    return int(np.sum(np.diff(span) != 1)), max(len(span) - 1, 0)


def replay_run(run_dir: Path, *, ideal: bool = True) -> ReplayReport:
    """Replay a run folder's arrivals through the pure cores and compare the traces; with
    `ideal`, also replay its config over an ideal link, for Ĥ beside the run's."""
    reports = {role: _site_report(run_dir, role) for role in ROLES}
    cfg = _run_config(run_dir, reports)
    warnings = []
    configs = [r.get("config") for r in reports.values() if r is not None]
    if len(configs) == 2 and configs[0] != configs[1]:
        warnings.append(
            "the two site reports hold different configs: both cores replay the master's, so "
            "a difference may be that"
        )
    if reports["slave"] is None:
        warnings.append(
            "no slave/slave.json: a stop request (Ctrl-C) the slave saw cannot be replayed"
        )
    opened = {role: _open(_trace_file(run_dir, role), role) for role in ROLES}
    held = {role: opened[role][0] for role in ROLES}
    compare = {role: _Compare(role, opened[role][1]) for role in ROLES}
    trajectory = load_trajectory(cfg)
    stop = _stop_tick(reports["slave"], cfg.run.dt_s)
    result = replay_arrivals(
        cfg,
        trajectory,
        held["slave"].tolist(),
        held["master"].tolist(),
        stop,
        sink=lambda role, rows: compare[role].feed(rows),
    )
    report = ReplayReport(
        run_dir,
        cfg.run.dt_s,
        recorded={role: len(held[role]) for role in ROLES},
        compared={role: compare[role].ticks for role in ROLES},
        differences={role: compare[role].first for role in ROLES},
        cut=result.cut,
        warnings=warnings,
    )
    report.slave_irregular_ticks, report.slave_ticks_with_master = _irregular(
        held["slave"], len(held["master"])
    )
    report.H_hat["run"] = _H(compare["slave"].last_recorded)
    report.H_hat["replayed"] = _H(compare["slave"].last_replayed)
    n = compare["slave"].ticks
    if ideal and n:
        # every sample at the tick it was sent (a site that ran longer holds the peer's last)
        n_m, n_s = len(held["master"]), n
        last: list[tuple[float, ...]] = []

        def keep_last(role: str, rows: list[tuple[float, ...]]) -> None:
            if role == "slave" and rows:
                last[:] = rows[-1:]

        replay_arrivals(
            cfg,
            trajectory,
            np.minimum(np.arange(n_s), n_m - 1).tolist(),
            np.minimum(np.arange(n_m), n_s - 1).tolist(),
            stop,
            sink=keep_last,
        )
        report.H_hat["ideal link"] = _H(np.asarray(last[0]) if last else None)
    return report


def describe(report: ReplayReport) -> list[str]:
    """The report as lines for the terminal."""
    lines = [f"replay of {report.run_dir}: each site fed the peer samples its trace says it held"]
    lines += [f"  warning: {w}" for w in report.warnings]
    for role in ROLES:
        n, total = report.compared[role], report.recorded[role]
        diff, cut = report.differences[role], report.cut[role]
        stopped = f"; its replay stopped at tick {n}: {cut}" if cut else ""
        if diff is not None:
            lines.append(
                f"  {role}: DIFFERS at tick {diff.tick} (t = {diff.tick * report.dt_s:.3f} s), "
                f"column {diff.column}: recorded {diff.recorded!r}, replayed {diff.replayed!r}"
                + stopped
            )
        elif total == 0:
            lines.append(f"  {role}: empty trace (0 ticks)")
        elif n == total:
            lines.append(f"  {role}: identical, bit for bit, over all {n} ticks")
        else:
            lines.append(f"  {role}: identical over {n} of {total} ticks{stopped}")
    if report.H_hat.get("run"):
        names = {"run": "the run", "replayed": "replayed", "ideal link": "over an ideal link"}
        lines.append(
            f"  Ĥ at tick {report.compared['slave'] - 1} [kg]: "
            + "; ".join(f"{names[k]} {v[0]:.4f}, {v[1]:.4f}" for k, v in report.H_hat.items() if v)
        )
    lines.append(
        f"  the slave's master sample did not advance by one in {report.slave_irregular_ticks} "
        f"of {report.slave_ticks_with_master} ticks (none new: the last held again; or it "
        "skipped ahead)"
    )
    return lines
