"""A run's Rerun recording made after the run from what it wrote (in-process and lockstep runs:
nothing live to show, and the traces hold every row), with the blueprint beside it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config
from common.protocol import DIRECTIONS
from common.trajectory import patient_rest_point
from telerehab.viz.spec import RerunSpec
from telerehab_runtime.files import load_trajectory

# (t_s, before, after, reason, gap_s) of one safety transition
Transition = tuple[float, str, str, str, float]


def transitions_from_report(safety: Mapping[str, Any]) -> list[Transition]:
    """The transitions of a slave report's `safety` section (slave.json, metrics.json)."""
    return [
        (e["t_s"], e["from"], e["to"], e["reason"], (e.get("gap_ms") or 0.0) * 1e-3)
        for e in safety.get("events", [])
    ]


def record_run(
    cfg: Config,
    spec: RerunSpec,
    sites: Mapping[str, Mapping[str, np.ndarray]],
    *,
    run_id: str,
    network: bool,
    transitions: Sequence[Transition] = (),
    netem_samples: Mapping[str, Any] | None = None,
    events: Sequence[tuple[str, float, str, str]] = (),
) -> Path | None:
    """Log the sites' trace columns (by role), the link's energy (bilateral), the netem
    settings and the relay's statistics rows (`network`: a relay ran), one event per safety
    transition and other (role, t_s, text, level) events into one recording, laid out for
    the kind of run; returns the .rrd path when saved."""
    if not spec.enabled:
        return None
    # rerun is slow to import: only when a recording is made
    from telerehab.viz.logger import RerunLogger, RunKind, channel_energy_columns, save_blueprint

    kind = RunKind.from_config(cfg, network=network, live=False)
    with RerunLogger(
        spec,
        role="run",
        session="run",
        run_id=run_id,
        wall_clock=False,
        H_true_kg=cfg.slave.H_true_kg,
        link_lengths_m=(cfg.arm.r1_m, cfg.arm.r2_m),
        rest_point_m=patient_rest_point(cfg, load_trajectory(cfg)),
        split_files=False,
        kind=kind,
    ) as viz:
        for role, columns in sites.items():
            viz.log_rows(role, dict(columns))
        if kind.coupled and {"master", "slave"} <= set(sites):
            viz.log_rows(
                "link", channel_energy_columns(sites["master"], sites["slave"], cfg.run.dt_s)
            )
        if kind.watch_link:
            for d in DIRECTIONS:
                text = getattr(cfg.network, d).to_text()
                viz.log_netem_settings(d, text or "(none)", sim_time_s=0.0)
        if netem_samples and netem_samples.get("rows"):
            data = np.asarray(netem_samples["rows"], dtype=np.float64)
            cols = {c: data[:, i] for i, c in enumerate(netem_samples["columns"])}
            for d in DIRECTIONS:
                viz.log_network(
                    d,
                    cols["t_s"],
                    cols[f"{d}_latency_p50_ms"],
                    cols[f"{d}_delivered"],
                    cols[f"{d}_dropped"],
                    cols[f"{d}_in_flight"],
                )
        for t_s, before, after, reason, gap_s in transitions:
            viz.log_safety_transition(t_s, before, after, reason, gap_s=gap_s)
        for role, t_s, text, level in events:
            viz.log_event(f"{role}: {text}", level, sim_time_s=t_s)
    if spec.path is not None:
        save_blueprint(spec.path.with_suffix(".rbl"), kind)
    return spec.path
