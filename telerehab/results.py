"""Writing a run's output folder: metrics.json, traces.parquet, figures; and reading it back."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from common.traces import merge_site_tables
from telerehab_runtime.files import write_metrics
from telerehab_runtime.options import make_out_dir

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.json"
TRACES_FILE = "traces.parquet"
FIGURES_DIR = "figures"


def write_outputs(
    out_dir: Path,
    metrics: dict[str, Any],
    master: pa.Table,
    slave: pa.Table,
    *,
    figures: bool = True,
) -> dict[str, Any]:
    """Write metrics.json, the merged traces.parquet and (optionally) Figures 3-11."""
    make_out_dir(out_dir)
    from common.config import config_from_dict, config_to_toml
    from telerehab_runtime.files import read_text

    (out_dir / "config.toml").write_text(
        config_to_toml(config_from_dict(metrics["config"], read_file=read_text)), encoding="utf-8"
    )
    table = merge_site_tables(master, slave)
    if metrics["config"]["bilateral"]["mode"] != "off":
        # the energy the network link holds over the run, for the bilateral couplings
        from common.metrics import channel_energy

        cols = {t: {n: tab.column(n).to_numpy() for n in tab.column_names} for t, tab in
                (("m", master), ("s", slave))}  # fmt: skip
        energy = channel_energy(cols["m"], cols["s"], metrics["config"]["run"]["dt_s"])
        column = np.full(table.num_rows, np.nan)
        column[: len(energy)] = energy[: table.num_rows]
        table = table.append_column("link.channel_energy_J", pa.array(column))
    pq.write_table(table, out_dir / TRACES_FILE, compression="zstd")
    written: dict[str, Any] = {"traces": str(out_dir / TRACES_FILE)}
    if figures:
        from telerehab.figures import make_figures  # matplotlib is slow to import: only when asked

        paths = make_figures(
            table,
            out_dir / FIGURES_DIR,
            H_true=tuple(metrics["slave"]["H_true"]),
        )
        written["figures"] = [str(p) for p in paths]
    metrics.setdefault("files", {}).update(
        {
            k: ([Path(p).name for p in v] if isinstance(v, list) else Path(v).name)
            for k, v in written.items()
        }
    )
    write_metrics(out_dir / METRICS_FILE, metrics)
    return written


def read_metrics(out_dir: Path) -> dict[str, Any]:
    """metrics.json of a finished run."""
    return json.loads((out_dir / METRICS_FILE).read_text(encoding="utf-8"))
