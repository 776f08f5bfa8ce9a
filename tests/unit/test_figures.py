"""Unit tests for telerehab.figures: the nine PNGs of Figs. 3–11 and the input checks."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from matplotlib import _pylab_helpers

from telerehab.figures import (
    DPI,
    FIGSIZE_IN,
    FIGURE_FILES,
    REQUIRED_COLUMNS,
    TraceColumnError,
    _decimate,
    _Drawing,
    make_figures,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
H_TRUE = (2.0, 2.0)


def synthetic_table(duration_s: float = 3.0, dt_s: float = 0.01) -> pa.Table:
    """A coarse run that looks like the default one: sin t tracking, sgn friction, Ĥ → H."""
    t = np.arange(0.0, duration_s, dt_s)
    decay = np.exp(-5.0 * t)
    cols: dict[str, np.ndarray] = {"t_s": t}
    for j in (1, 2):
        dq = np.cos(t) - decay
        cols[f"master.q{j}_rad"] = np.sin(t) - 0.01 * decay
        cols[f"master.qd{j}_rad"] = np.sin(t)
        cols[f"master.dq{j}_radps"] = dq
        cols[f"master.dqd{j}_radps"] = np.cos(t)
        cols[f"master.tau{j}_Nm"] = 400.0 * decay + 40.0 * np.sin(t)
        cols[f"master.Delta{j}_Nm"] = 10.0 * dq
        cols[f"master.d{j}_Nm"] = 30.0 * np.sign(dq)
        cols[f"master.What_sigma{j}_Nm"] = (1.0 - decay) * (10.0 * dq + 30.0 * np.tanh(20 * dq))
    cols["master.W_norm"] = 1.0 - decay  # an extra column the figures ignore
    for k, axis in enumerate(("x", "y")):
        cols[f"slave.Hhat_{axis}_kg"] = 2.0 * (1.0 - decay) + 0.5 * decay * np.sin(20 * t)
        cols[f"slave.fe_{axis}_N"] = 20.0 * np.sin(t + k)
    return pa.table(cols)


def png_size(path: Path) -> tuple[int, int]:
    """Width and height from the IHDR chunk, which follows the 8-byte signature."""
    header = path.read_bytes()[:24]
    assert header[12:16] == b"IHDR"
    return struct.unpack(">II", header[16:24])


def with_nan_gap(table: pa.Table, column: str, rows: slice) -> pa.Table:
    values = table.column(column).to_numpy().copy()
    values[rows] = np.nan
    return table.set_column(table.column_names.index(column), column, pa.array(values))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("duration_s", "dt_s", "nan_gap"),
    [(3.0, 0.01, True), (0.1, 0.005, False)],
    ids=["3s-coarse-with-nan-gap", "shorter-than-zoom-windows"],
)
def test_writes_the_nine_figures_as_png(
    tmp_path: Path, duration_s: float, dt_s: float, nan_gap: bool
) -> None:
    table = synthetic_table(duration_s, dt_s)
    if nan_gap:  # a dropped stretch of samples is drawn as a gap, not an error
        table = with_nan_gap(table, "slave.fe_x_N", slice(50, 80))
    out_dir = tmp_path / "run" / "figures"  # created, parents included
    if nan_gap:  # a used folder: an earlier joint-space run's figure goes, a user's file stays
        out_dir.mkdir(parents=True)
        (out_dir / "fig12_joint_slave_tracking.png").write_bytes(PNG_MAGIC)
        (out_dir / "notes.txt").write_text("mine")
    open_before = _pylab_helpers.Gcf.get_num_fig_managers()

    # (the short case in two processes, the other as a caller would: one per CPU)
    processes = None if nan_gap else 2
    paths = make_figures(table, out_dir, H_true=H_TRUE, title_suffix=" (test)", processes=processes)

    assert [p.name for p in paths] == list(FIGURE_FILES)
    assert [p.name[:5] for p in paths] == [f"fig{n:02d}" for n in range(3, 12)]
    mine = ["notes.txt"] if nan_gap else []
    assert sorted(p.name for p in out_dir.iterdir()) == sorted([*FIGURE_FILES, *mine])
    expected_px = (round(FIGSIZE_IN[0] * DPI), round(FIGSIZE_IN[1] * DPI))
    for path in paths:
        assert path.parent == out_dir
        assert path.read_bytes()[:8] == PNG_MAGIC, path.name
        assert 10_000 < path.stat().st_size < 2_000_000, path.name
        assert png_size(path) == expected_px, path.name
    # the Agg canvas is used directly: no pyplot figure is left registered
    assert _pylab_helpers.Gcf.get_num_fig_managers() == open_before
    if not nan_gap:
        # the helper's share (every other figure) drawn by this process, byte for byte the same
        helped = list(FIGURE_FILES[1::2])
        alone = tmp_path / "alone"
        alone.mkdir()
        _Drawing.of(table, H_TRUE, " (test)", alone).draw(helped)
        for name in helped:
            assert (alone / name).read_bytes() == (out_dir / name).read_bytes(), name


def test_the_share_of_a_helper_that_fails_is_drawn_here_and_said_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import sys

    from matplotlib.figure import Figure

    from telerehab import figures

    def tiny(*_: object) -> Figure:  # (cheap figures: what is tested is who draws them)
        return Figure(figsize=(1, 1))

    names = ["a.png", "b.png", "c.png"]
    monkeypatch.setattr(figures, "_BUILDERS", tuple((n, tiny) for n in names))
    monkeypatch.setattr(sys, "executable", "/bin/false")  # the helpers' interpreter
    paths = make_figures(synthetic_table(0.1, 0.005), tmp_path, H_true=H_TRUE, processes=3)
    # both helpers failed, and this process drew their figures after all
    assert sorted(p.name for p in tmp_path.iterdir()) == names
    assert [p.name for p in paths] == names
    failed = [r for r in caplog.records if "failed (exit 1); drawn here" in r.getMessage()]
    assert len(failed) == 2
    assert not list(tmp_path.glob(".traces-*"))  # the traces handed over are removed


def test_the_number_of_drawing_processes_is_checked_and_bounded(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from telerehab import figures

    with pytest.raises(ValueError, match="processes must be at least 1, got 0"):
        figures._processes(0, 9)
    assert figures._processes(12, 9) == 9
    monkeypatch.setattr(figures.os, "sched_getaffinity", lambda _pid: set(range(64)))
    assert figures._processes(None, 9) == figures.MAX_PROCESSES
    monkeypatch.setattr(figures.os, "sched_getaffinity", lambda _pid: {0})
    assert figures._processes(None, 9) == 1
    monkeypatch.setattr(figures.os, "sched_getaffinity", lambda _pid: set(range(64)))
    import matplotlib as mpl

    with mpl.rc_context({"font.size": 20}):  # a caller's own style: drawn by it alone
        assert figures._processes(None, 9) == 1
    assert figures._processes(None, 9) == figures.MAX_PROCESSES


@pytest.mark.parametrize(
    "column",
    ["t_s", "master.tau1_Nm", "master.What_sigma2_Nm", "slave.Hhat_y_kg", "slave.fe_x_N"],
)
def test_missing_column_is_named(tmp_path: Path, column: str) -> None:
    table = synthetic_table().drop_columns([column])
    out_dir = tmp_path / "figs"

    with pytest.raises(KeyError, match=re.escape(column)) as info:
        make_figures(table, out_dir, H_true=H_TRUE)

    assert isinstance(info.value, TraceColumnError)
    assert not out_dir.exists()  # checked before anything is written


def test_every_missing_column_is_listed(tmp_path: Path) -> None:
    table = pa.table({"t_s": np.arange(10.0)})

    with pytest.raises(TraceColumnError) as info:
        make_figures(table, tmp_path, H_true=H_TRUE)

    assert all(name in str(info.value) for name in REQUIRED_COLUMNS[1:])


@pytest.mark.parametrize(
    "H_true",
    [(2.0,), (2.0, 0.0), (2.0, -1.0), (float("nan"), 2.0), (2.0, 2.0, 2.0)],
    ids=["one", "zero", "negative", "nan", "three"],
)
def test_bad_H_true_is_rejected(tmp_path: Path, H_true: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="H_true"):
        make_figures(synthetic_table(), tmp_path, H_true=H_true)  # type: ignore[arg-type]


def test_unusable_tables_are_rejected(tmp_path: Path) -> None:
    table = synthetic_table()
    with pytest.raises(ValueError, match="at least 2"):
        make_figures(table.slice(0, 1), tmp_path, H_true=H_TRUE)
    backwards = table.set_column(0, "t_s", pa.array(table.column("t_s").to_numpy()[::-1]))
    with pytest.raises(ValueError, match="t_s"):
        make_figures(backwards, tmp_path, H_true=H_TRUE)
    text = table.set_column(1, table.column_names[1], pa.array(["x"] * table.num_rows))
    with pytest.raises(ValueError, match=re.escape(table.column_names[1])):
        make_figures(text, tmp_path, H_true=H_TRUE)


def test_decimation_keeps_spikes_and_order() -> None:
    t = np.arange(100_000) * 1e-3
    y = np.sin(t)
    y[12_345] = 500.0  # a one-sample torque spike
    y[67_890] = -500.0

    td, yd = _decimate(t, y, max_points=2_000)

    assert td.size <= 2_100
    assert np.all(np.diff(td) > 0)
    assert yd.max() == 500.0 and yd.min() == -500.0


def test_decimation_leaves_short_series_alone() -> None:
    t = np.arange(1_000.0)
    td, yd = _decimate(t, t**2, max_points=2_000)
    assert td is t and np.array_equal(yd, t**2)


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["peak-above", "peak-below"])
def test_the_off_scale_peaks_note_covers_no_curve(sign: float) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from telerehab.figures import _clip_to_steady

    # a start spike far off the steady range, then a sine whose crests pass under the note
    t = np.arange(0.0, 20.0, 0.001)
    y = sign * (np.sin(t) + 40.0 * np.exp(-t / 0.02))
    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(t, y)
    ax.set_xlim(0.0, 20.0)
    _clip_to_steady(ax, t, [y], "N·m")
    fig.canvas.draw()  # (the note's box takes its place when drawn)
    renderer = fig.canvas.get_renderer()
    (note,) = ax.texts
    box = note.get_bbox_patch().get_window_extent(renderer)
    assert "off scale" in note.get_text()
    shown = (y >= ax.get_ylim()[0]) & (y <= ax.get_ylim()[1])
    px = ax.transData.transform(np.column_stack([t[shown], y[shown]]))
    inside = (
        (px[:, 0] >= box.x0) & (px[:, 0] <= box.x1) & (px[:, 1] >= box.y0) & (px[:, 1] <= box.y1)
    )
    assert not inside.any(), f"{inside.sum()} points of the curve under the note"
