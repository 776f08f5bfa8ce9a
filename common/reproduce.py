"""`telerehab reproduce`: the paper's zero-delay experiment, its figures, metrics and checks."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from common.config import Config
from common.engine import run_inproc
from common.metrics import spec_checks
from common.results import write_outputs

log = logging.getLogger(__name__)


def rbf_off_ablation(cfg: Config, with_rbf: dict[str, Any]) -> dict[str, Any]:
    """The same run with Ŵσ switched off, in-process: how much the RBF term buys."""
    off = dataclasses.replace(cfg, master=dataclasses.replace(cfg.master, rbf_enabled=False))
    metrics = run_inproc(off).metrics()["master"]
    tail_on = with_rbf["tracking_rms_tail_rad"]
    tail_off = metrics["tracking_rms_tail_rad"]
    return {
        "tracking_rms_tail_rad": tail_off,
        "max_abs_error_after_5s_rad": metrics["max_abs_error_after_5s_rad"],
        "tail_rms_ratio": [
            b / a if a > 0 else None for a, b in zip(tail_on, tail_off, strict=True)
        ],
    }


def print_summary(metrics: dict[str, Any], out_dir: Path, console: Console | None = None) -> None:
    """The SPEC §5 checks as a table, and where the files are."""
    console = console or Console()
    table = Table(title="SPEC §5: what the zero-delay reproduction must show", show_lines=False)
    table.add_column("check")
    table.add_column("measured", justify="right")
    table.add_column("", justify="center")
    for what, measured, ok in spec_checks(metrics):
        table.add_row(what, measured, "[green]pass[/]" if ok else "[red]FAIL[/]")
    console.print(table)
    timing = metrics["timing"]
    console.print(
        f"transport {metrics['run'].get('transport')}, wall {timing['wall_s']:.2f} s"
        + (
            f", {timing['real_time_factor']:.1f}x real time"
            if timing.get("real_time_factor")
            else ""
        )
    )
    console.print(f"results in {out_dir}/: metrics.json, traces.parquet, figures/")


def reproduce(
    cfg: Config,
    out_dir: Path,
    *,
    transport: str = "inproc",
    figures: bool = True,
    ablation: bool = True,
    console: Console | None = None,
) -> dict[str, Any]:
    """Run the experiment, write the output folder, print the checks; return the metrics."""
    result = run_inproc(cfg)
    metrics = result.metrics({"command": "reproduce"})
    if ablation:
        metrics["ablation"] = {"rbf_off": rbf_off_ablation(cfg, metrics["master"])}
    write_outputs(
        out_dir, metrics, result.master.trace.table(), result.slave.trace.table(), figures=figures
    )
    print_summary(metrics, out_dir, console)
    return metrics
