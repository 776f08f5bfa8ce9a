"""Merge what the three processes wrote into one run folder with the SPEC §7 contract.

Each process writes into its own subfolder: `master/master.parquet` + `master/master.json`,
`slave/...`, `netem/netem.json`. The merged `metrics.json` is computed by the same functions
as the in-process engine's, from the same quantities, so the two agree number for number.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from common.config import config_from_dict
from common.metrics import compute_metrics, link_metrics
from telerehab.results import write_outputs
from telerehab_runtime.files import read_text
from telerehab_runtime.tracefile import read_trace

log = logging.getLogger(__name__)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None


def _columns(table: Any) -> dict[str, Any]:
    return {name: table.column(name).to_numpy() for name in table.column_names}


def _tick0_after_launch(
    run_info: dict[str, Any], site_timing: dict[str, dict[str, Any] | None]
) -> float | None:
    launched = run_info.get("launched_mono_ns")
    tick0 = [t["tick0_mono_ns"] for t in site_timing.values() if t and "tick0_mono_ns" in t]
    if launched is None or not tick0:
        return None
    return (min(tick0) - launched) * 1e-9


def merge_run(
    out_dir: Path,
    *,
    wall_s: float | None,
    run_info: dict[str, Any],
    figures: bool = True,
) -> dict[str, Any]:
    """Read the per-process outputs under out_dir and write the merged run outputs there."""
    sites = {role: _read_json(out_dir / role / f"{role}.json") for role in ("master", "slave")}
    netem = _read_json(out_dir / "netem" / "netem.json")
    traces = {}
    for role in ("master", "slave"):
        try:
            traces[role] = read_trace(out_dir / role / role)
        except (FileNotFoundError, OSError) as exc:
            raise FileNotFoundError(f"no {role} trace in {out_dir / role}: {exc}") from exc
    if all(s is None for s in sites.values()):
        raise FileNotFoundError(
            f"no site report (master/master.json, slave/slave.json) in {out_dir}"
        )
    any_site = next(s for s in sites.values() if s is not None)
    cfg = config_from_dict(any_site["config"], read_file=read_text)
    channel = netem["stats"] if netem is not None else {"m2s": None, "s2m": None}
    network: dict[str, Any] = {}
    for direction, sender, receiver in (("m2s", "master", "slave"), ("s2m", "slave", "master")):
        snd, rcv = sites[sender], sites[receiver]
        if snd is None or rcv is None:
            network[direction] = None
            continue
        network[direction] = link_metrics(
            snd["sent"], rcv["inbox"], rcv["inbox"]["latency_ms"], channel[direction]
        )
    site_timing = {role: (s["timing"] if s else None) for role, s in sites.items()}
    misses = [t.get("deadline_miss_rate") for t in site_timing.values() if t]
    misses = [m for m in misses if m is not None]
    timing = {
        "wall_s": wall_s,
        "real_time_factor": (cfg.run.duration_s / wall_s) if wall_s else None,
        "deadline_miss_rate": max(misses) if misses else None,
        # the control thread's work per tick (wake-up to the end of its step) [µs], per site
        "control_work_us": {
            role: t["work_us"] for role, t in site_timing.items() if t and "work_us" in t
        },
        "sites": site_timing,
        # realtime, started by `telerehab run`: from its start to tick 0 [s]
        "tick0_after_launch_s": _tick0_after_launch(run_info, site_timing),
    }
    info = {
        **run_info,
        "completed": {role: bool(s and s["completed"]) for role, s in sites.items()},
        "errors": {
            role: s.get("error")
            for role, s in {**sites, "netem": netem}.items()
            if s and s.get("error")
        },
        "ticks": {
            role: (s["ticks"] if s else None) for role, s in {**sites, "netem": netem}.items()
        },
    }
    # a run started by hand: whether the sites ran without the relay, from their reports
    info.setdefault("direct", any(bool(s and s.get("direct")) for s in sites.values()))
    if netem is not None:
        info["netem_events"] = netem.get("events", [])
    # whether authentication was on, the key ids, and every control message each process
    # rejected (by channel and reason)
    info["auth"] = {
        role: s["auth"] for role, s in {**sites, "netem": netem}.items() if s and "auth" in s
    }
    slave_site = sites["slave"] or {}
    metrics = compute_metrics(
        cfg,
        _columns(traces["master"]),
        _columns(traces["slave"]),
        network,
        timing,
        info,
        slave_site.get("safety", {}).get("events"),
        (sites["master"] or {}).get("feedback"),
    )
    write_outputs(out_dir, metrics, traces["master"], traces["slave"], figures=figures)
    return metrics
