"""`telerehab sweep`: parsing, conditions, running in parallel, resuming, outputs."""

from __future__ import annotations

import csv
import json
import logging
import subprocess
import sys
from pathlib import Path
from typing import Any, ClassVar

import pyarrow.parquet as pq
import pytest
import rich.progress

from common.errors import ConfigError
from common.netem_spec import parse_netem
from telerehab.sweep import (
    SHORTHANDS,
    condition_config,
    netem_words,
    parse_sweep,
    run_sweep,
    write_results,
)
from telerehab.sweep_report import METRICS, findings, metric_figure, other_axes

QUICK = """
[sweep]
name = "t"
base = { "run.duration_s" = 0.5, "safety.enabled" = false }
[sweep.grid]
"bilateral.mode" = ["direct", "wave"]
"network.delay_ms" = [0, 20]
[[sweep.runs]]
"bilateral.mode" = "off"
"network.delay_ms" = 20
"network.loss_percent" = 10
"""


def test_grid_and_runs_make_the_conditions() -> None:
    spec = parse_sweep(QUICK)
    assert len(spec.conditions) == 5
    assert spec.base.run.duration_s == 0.5 and spec.base.safety.enabled is False
    cfg = condition_config(spec.base, spec.conditions[-1])
    assert cfg.bilateral.mode == "off"
    assert cfg.network.m2s == cfg.network.s2m == parse_netem("delay 20ms loss 10%")
    assert len({c.id for c in spec.conditions}) == 5


@pytest.mark.parametrize(
    ("settings", "words"),
    [
        ({"network.delay_ms": 0}, ""),
        ({"network.delay_ms": 50, "network.jitter_ms": 5, "network.distribution": "normal"},
         "delay 50ms 5ms distribution normal"),
        ({"network.loss_percent": 2}, "loss 2%"),
        ({"network.loss_percent": 10, "network.loss_model": "gemodel"},
         "loss gemodel 3.33333% 30%"),
    ],
    ids=["none", "delay-jitter", "loss", "gemodel"],
)  # fmt: skip
def test_network_shorthands(settings: dict, words: str) -> None:
    assert netem_words(settings) == words


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[other]\n", "needs a \\[sweep\\] table"),
        ('[sweep]\nname = "x"\n', "no runs"),
        ('[sweep]\n[sweep.grid]\n"master.gama" = [1]\n', "unknown config key 'master.gama'"),
        ('[sweep]\n[sweep.grid]\n"bilateral.mode" = []\n', "non-empty list"),
        ('[sweep]\nfoo = 1\n', "unknown \\[sweep\\] keys"),
        ('[sweep]\n[sweep.grid]\n"network.loss_percent" = [5]\n"network.loss_model" = ["bursty"]\n',
         "loss_model"),
        ('[sweep]\n[sweep.grid]\n"network.loss_percent" = [100]\n'
         '"network.loss_model" = ["gemodel"]\n',
         "'gemodel' must be at most 76.9 .*got 100"),
        ('[sweep]\n[sweep.grid]\n"network.loss_percent" = [150]\n',
         "network.loss_percent must be within 0..100, got 150"),
        ('[sweep]\n[sweep.grid]\n"network.delay_ms" = ["ten"]\n',
         "network.delay_ms must be a number, got 'ten'"),
    ],
    ids=["no-table", "no-runs", "bad-key", "empty", "unknown", "bad-loss-model", "gemodel-100",
         "loss-150", "delay-text"],
)  # fmt: skip
def test_bad_sweep_files_fail_before_running(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_sweep(text)


@pytest.mark.parametrize(
    ("text", "key", "closest"),
    [
        ('[sweep.grid]\n"network.delay_msec" = [0, 10]\n', "network.delay_msec",
         "network.delay_ms"),
        ('[[sweep.runs]]\n"network.loss_perc" = 5\n', "network.loss_perc", "network.loss_percent"),
        ('[sweep.grid]\n"jitter_ms" = [1]\n', "jitter_ms", "network.jitter_ms"),
        ('[sweep.grid]\n"bilateral.mod" = ["wave"]\n', "bilateral.mod", "bilateral.mode"),
    ],
    ids=["grid-network", "runs-network", "no-section", "config-key"],
)  # fmt: skip
def test_an_unknown_key_names_the_shorthands_and_the_closest_key(
    text: str, key: str, closest: str
) -> None:
    with pytest.raises(ConfigError) as err:
        parse_sweep("[sweep]\n" + text, "s.toml")
    message = str(err.value)
    assert f"unknown config key '{key}' (did you mean '{closest}'?)" in message
    for shorthand in ("seed", *SHORTHANDS):
        assert shorthand in message.split("sweep shorthands:")[1]


def test_a_network_typo_lists_the_network_keys() -> None:
    with pytest.raises(ConfigError, match="valid keys here: m2s, s2m; sweep shorthands: seed, "):
        parse_sweep('[sweep]\n[sweep.grid]\n"network.delay_msec" = [0]\n')


def test_base_refuses_a_shorthand_and_says_where_it_goes() -> None:
    text = '[sweep]\nbase = { "network.delay_ms" = 50 }\n[sweep.grid]\nseed = [0]\n'
    with pytest.raises(ConfigError, match=r"'network\.delay_ms' is a sweep shorthand.*sweep\.grid"):
        parse_sweep(text)


def test_unquoted_dotted_keys_mean_the_quoted_ones() -> None:
    quoted = parse_sweep(
        '[sweep]\nbase = { "run.duration_s" = 0.5 }\n'
        '[sweep.grid]\n"network.delay_ms" = [0, 20]\n'
        '[[sweep.runs]]\n"network.delay_ms" = 50\n"bilateral.mode" = "wave"\n'
    )
    bare = parse_sweep(
        "[sweep]\nbase = { run.duration_s = 0.5 }\n"
        "[sweep.grid]\nnetwork.delay_ms = [0, 20]\n"
        '[[sweep.runs]]\nnetwork.delay_ms = 50\nbilateral.mode = "wave"\n'
    )
    assert bare.base == quoted.base and bare.base.run.duration_s == 0.5
    assert [c.id for c in bare.conditions] == [c.id for c in quoted.conditions]


def test_a_run_repeating_a_grid_point_in_another_key_order_runs_once() -> None:
    spec = parse_sweep(
        '[sweep]\n[sweep.grid]\n"bilateral.mode" = ["direct"]\n"network.delay_ms" = [20]\n'
        '[[sweep.runs]]\n"network.delay_ms" = 20\n"bilateral.mode" = "direct"\n'
    )
    assert len(spec.conditions) == 1


def _row(mode: str, rtt_ms: float, energy_J: float, force_N: float, **extra: Any) -> dict:
    """A results row with the columns the report reads (values as a real sweep gives them)."""
    return {
        "id": f"{mode}-{rtt_ms:g}",
        "mode": mode,
        "rtt_ms": rtt_ms,
        "tracking_rms_tail_rad": 5e-4,
        "master_slave_rms_m": 0.4,
        "master_age_p50_ms": rtt_ms / 2,
        "peak_contact_force_norm_N": 16.0,
        "force_tracking_rms_N": force_N,
        "channel_energy_injected_J": energy_J,
        "H_hat_rel_error_final": 0.424,
        "stable": energy_J < 100,
        **extra,
    }


# `telerehab sweep examples/sweep_quick.toml`'s direct and wave rows (rounded)
QUICK_ROWS = [
    _row("direct", 0, 0.0, 0.0),
    _row("direct", 20, 1.26, 0.448),
    _row("direct", 50, 8.74, 1.64),
    _row("direct", 100, 24041.0, 112.0),
    _row("direct", 200, 9015.0, 67.0),
    _row("wave", 0, 0.0, 0.819),
    _row("wave", 100, 0.0, 1.79),
    _row("wave", 200, 0.0, 2.71),
]


def _axes_heights(metric_key: str, mode: str) -> list[float]:
    """Where each plotted point of `mode` sits, as a fraction of the axes' height."""
    (metric,) = (m for m in METRICS if m.key == metric_key)
    fig = metric_figure(QUICK_ROWS, metric)
    assert fig is not None
    fig.canvas.draw()
    ax = fig.axes[0]
    (line,) = (line for line in ax.get_lines() if line.get_label() == mode)
    display = ax.transData.transform(line.get_xydata())
    return [float(y) for _, y in ax.transAxes.inverted().transform(display)]


@pytest.mark.parametrize(
    "metric_key", ["channel_energy_injected_J", "force_tracking_rms_N"], ids=["energy", "force"]
)
def test_zeros_and_small_values_are_visible_next_to_large_ones(metric_key: str) -> None:
    heights = _axes_heights(metric_key, "direct")
    assert all(0.0 <= h <= 1.0 for h in heights), heights  # 0 at RTT 0 is on the axes
    low = heights[:3]  # 0, then the few J (tenths of N) at 20 and 50 ms
    assert low[1] - low[0] > 0.05 and low[2] - low[1] > 0.05, heights


def test_every_plotted_point_is_on_its_axes() -> None:
    rows = [{**r, "peak_contact_force_norm_N": 0.0} if r["rtt_ms"] == 0 else r for r in QUICK_ROWS]
    for metric in METRICS:
        fig = metric_figure(rows, metric)
        assert fig is not None
        fig.canvas.draw()
        ax = fig.axes[0]
        for line in ax.get_lines():
            display = ax.transData.transform(line.get_xydata())
            ys = ax.transAxes.inverted().transform(display)[:, 1]
            assert ((ys >= 0) & (ys <= 1)).all(), (metric.key, line.get_label(), ys)


def test_summary_shows_the_H_error_in_percent_and_the_csv_keeps_the_fraction(
    tmp_path: Path,
) -> None:
    write_results(QUICK_ROWS, tmp_path, "t")
    lines = (tmp_path / "summary.md").read_text(encoding="utf-8").splitlines()
    header = next(line for line in lines if line.startswith("| mode |"))
    cells = [c.strip() for c in header.strip("|").split("|")]
    column = cells.index("Ĥ error [%]")
    first = next(line for line in lines if line.startswith("| direct | 0 |"))
    assert [c.strip() for c in first.strip("|").split("|")][column] == "42.4"
    with (tmp_path / "results.csv").open(newline="", encoding="utf-8") as f:
        table = list(csv.DictReader(f))
    assert {float(r["H_hat_rel_error_final"]) for r in table} == {0.424}


def test_findings_leave_out_the_channel_energy_of_off() -> None:
    off = _row("off", 100, 0.0, 0.0, channel_energy_injected_J=None, force_tracking_rms_N=None)
    (line,) = findings([off])
    assert (
        line == "**off**: stable in all 1 runs up to 100 ms round trip; peak contact force <= 16 N."
    )


class _SpyProgress(rich.progress.Progress):
    """The progress bar, keeping what it showed: (completed, total) at the start and the end."""

    shown: ClassVar[list[tuple[float, float | None]]] = []

    def add_task(self, *args: Any, **kwargs: Any) -> rich.progress.TaskID:
        task = super().add_task(*args, **kwargs)
        self.shown.append((self.tasks[-1].completed, self.tasks[-1].total))
        return task

    def __exit__(self, *exc: object) -> None:
        self.shown.extend((t.completed, t.total) for t in self.tasks)
        super().__exit__(*exc)  # type: ignore[arg-type]


@pytest.mark.slow
def test_resume_counts_only_this_sweeps_rows_and_warns_once_of_the_rest(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    grid = '[sweep]\nbase = {{ "run.duration_s" = 0.2, "safety.enabled" = false }}\n' + (
        '[sweep.grid]\n"network.delay_ms" = {}\n'
    )
    run_sweep(parse_sweep(grid.format([0, 10, 25])), tmp_path, jobs=1, progress=False)
    edited = parse_sweep(grid.format([0, 40]))  # keeps 0, drops 10 and 25, adds 40
    monkeypatch.setattr(rich.progress, "Progress", _SpyProgress)
    monkeypatch.setattr(_SpyProgress, "shown", [])
    with caplog.at_level(logging.WARNING, logger="telerehab.sweep"):
        rows = run_sweep(edited, tmp_path, jobs=1, progress=False)
    assert [r["network.delay_ms"] for r in rows] == [0, 40]
    assert _SpyProgress.shown == [(1, 2), (2, 2)]  # 1/2 done at the start, 2/2 at the end
    (warning,) = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert str(tmp_path) in warning and "holds 2 finished rows of another" in warning
    assert "--out" in warning
    with (tmp_path / "results.csv").open(newline="", encoding="utf-8") as f:
        assert len(list(csv.DictReader(f))) == 2


@pytest.mark.slow
def test_run_writes_results_and_resumes(tmp_path: Path) -> None:
    spec = parse_sweep(QUICK)
    rows = run_sweep(spec, tmp_path, jobs=2, progress=False)
    assert len(rows) == 5
    for name in ("results.csv", "results.parquet", "summary.md", "rows.jsonl"):
        assert (tmp_path / name).exists()
    table = pq.read_table(tmp_path / "results.parquet")
    assert table.num_rows == 5
    for col in (
        "tracking_rms_tail_rad",
        "master_slave_rms_m",
        "peak_contact_force_norm_N",
        "force_tracking_rms_N",
        "channel_energy_injected_J",
        "stable",
        "unstable_from_s",
    ):
        assert col in table.column_names  # fmt: skip
    assert list((tmp_path / "plots").glob("*_vs_rtt.png"))
    summary = (tmp_path / "summary.md").read_text()
    assert "| direct |" in summary and "**wave**" in summary
    # a second run finds every row done and runs nothing
    before = (tmp_path / "rows.jsonl").read_text()
    again = run_sweep(spec, tmp_path, jobs=2, progress=False)
    assert [r["id"] for r in again] == [r["id"] for r in rows]
    assert (tmp_path / "rows.jsonl").read_text() == before


@pytest.mark.slow
def test_resume_runs_only_what_is_missing(tmp_path: Path) -> None:
    spec = parse_sweep(QUICK)
    run_sweep(spec, tmp_path, jobs=1, progress=False)
    lines = (tmp_path / "rows.jsonl").read_text().splitlines()
    # as if interrupted after two runs
    (tmp_path / "rows.jsonl").write_text("\n".join(lines[:2]) + "\n")
    rows = run_sweep(spec, tmp_path, jobs=1, progress=False)
    assert len(rows) == 5
    assert len((tmp_path / "rows.jsonl").read_text().splitlines()) == 5
    kept = {json.loads(line)["id"] for line in lines[:2]}
    assert kept <= {r["id"] for r in rows}


def test_sweep_cli_dry_run_lists_conditions(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(QUICK)
    out = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "sweep", str(path), "--dry-run"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert len(out.stdout.strip().splitlines()) == 5


def test_an_edited_base_is_another_sweep_not_a_resume() -> None:
    # the same grid on another base config: other runs, so finished rows are not reused
    ids = [c.id for c in parse_sweep(QUICK).conditions]
    assert ids == [c.id for c in parse_sweep(QUICK).conditions]
    edited = QUICK.replace('"run.duration_s" = 0.5', '"run.duration_s" = 0.6')
    assert edited != QUICK
    assert not set(ids) & {c.id for c in parse_sweep(edited).conditions}


def test_every_other_swept_setting_keeps_its_rows_apart(tmp_path: Path) -> None:
    # jitter 5 and 10 ms at the same delay and loss: two rows and two lines, not one median
    rows = [
        _row(
            "off",
            100,
            0.0,
            0.0,
            **{
                "network.delay_ms": 50,
                "network.jitter_ms": j,
                "seed": s,
                "H_hat_rel_error_final": e,
            },
        )
        for j, s, e in ((10, 0, 0.110), (10, 1, 0.110), (5, 0, 0.288), (5, 1, 0.288))
    ]
    assert other_axes(rows) == ("network.jitter_ms",)  # the seed is pooled, as said
    write_results(rows, tmp_path, "jitter")
    lines = (tmp_path / "summary.md").read_text(encoding="utf-8").splitlines()
    header = next(line for line in lines if line.startswith("| mode |"))
    assert "| network.jitter_ms |" in header
    table = [line for line in lines if line.startswith("| off |")]
    assert len(table) == 2
    assert " 28.8 |" in table[0] and " 11 |" in table[1]  # 5 before 10: in numeric order
    fig = metric_figure(rows, next(m for m in METRICS if m.key == "H_hat_rel_error_final"))
    assert fig is not None
    labels = sorted(line.get_label() for line in fig.axes[0].get_lines())
    assert labels == ["off, jitter_ms 10", "off, jitter_ms 5"]


def test_a_metric_within_a_decade_gets_a_linear_axis_with_labelled_ticks() -> None:
    # wave and tdpa's force errors of 1.09-2.88 N: a log axis there had no tick label at all
    rows = [_row("wave", 50, 0.0, 1.09), _row("wave", 200, 0.0, 2.88)]
    metric = next(m for m in METRICS if m.key == "force_tracking_rms_N")
    fig = metric_figure(rows, metric)
    assert fig is not None
    fig.canvas.draw()
    ax = fig.axes[0]
    assert ax.get_yscale() == "linear"
    assert [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    # over decades the metric's own scale stays
    wide = [_row("wave", 50, 0.0, 0.1), _row("wave", 200, 0.0, 30.0)]
    assert metric_figure(wide, metric).axes[0].get_yscale() == "symlog"
