"""`telerehab reproduce`: the paper's zero-delay experiment, its figures, metrics and checks."""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from common.config import Config
from common.metrics import spec_checks
from telerehab.console import make_console
from telerehab.engine import run_inproc
from telerehab.results import write_outputs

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


def save_inproc_recording(result: Any, out_dir: Path, rerun: str) -> Path | None:
    """The in-process run as one Rerun recording (both sites' traces, after the fact)."""
    from telerehab.viz.after_run import record_run
    from telerehab.viz.spec import rerun_spec_for

    cfg = result.cfg
    master_events, _ = result.master.events_since(0)
    return record_run(
        cfg,
        rerun_spec_for(rerun, out_dir),
        {core.role: core.trace.columns_dict() for core in (result.master, result.slave)},
        run_id=f"inproc-{cfg.run.seed}",
        network=False,
        transitions=[
            (tr.t_s, tr.before, tr.after, tr.reason, tr.gap_s)
            for tr in result.slave.supervisor.transitions
        ],
        events=[("master", t, text, level) for t, text, level in master_events],
    )


def print_control(metrics: dict[str, Any], console: Console) -> None:
    """What a researcher wants first from any run: tracking, force, Ĥ, safety, coupling."""
    m, s, c = metrics["master"], metrics["slave"], metrics["coupling"]

    def pair(values: list[float] | None, spec: str, na: str = "n/a") -> str:
        if values is None or not all(v is not None and math.isfinite(v) for v in values):
            return na
        return ", ".join(format(v, spec) for v in values)

    ticks = s["safety"]["ticks"]
    total = sum(ticks.values()) or 1
    table = Table(title="control")
    table.add_column("quantity")
    table.add_column("value", justify="right")

    def row(label: str, value: str) -> None:
        # a unit in brackets is text, not rich markup ("[kg]" would vanish as a style tag)
        table.add_row(escape(label), value)

    run_cfg = metrics["config"]["run"]
    half = run_cfg["duration_s"] / 2
    window = f"t >= T/2 = {half:g} s"
    short = f"n/a (run shorter than T/2 = {half:g} s)"
    master_ticks = (metrics.get("timing", {}).get("sites", {}).get("master") or {}).get("ticks")
    if metrics.get("run", {}).get("interrupted") and master_ticks:
        end = master_ticks * run_cfg["dt_s"]
        if half < end < run_cfg["duration_s"]:
            window = f"{half:g} s <= t < {end:g} s (stopped)"
        elif end <= half:
            short = f"n/a (stopped at {end:.1f} s, before T/2 = {half:g} s)"
    row(f"master tracking RMS, {window} [rad]", pair(m["tracking_rms_tail_rad"], ".2e", short))
    age = s.get("master_age_ms")
    if age is not None:
        row(
            "age of the master state the slave follows, p50 / p99 [ms]",
            f"{age['p50']:.1f} / {age['p99']:.1f}",
        )
    row("peak contact force [N]", f"{s['peak_contact_force_norm_N']:.1f}")
    row("Ĥ at the end [kg] (H = {})".format(pair(s["H_true"], "g")), pair(s["H_hat_final"], ".3f"))
    row(
        "safety: RUN / DEGRADED / HOLD [% of ticks]",
        " / ".join(f"{100 * ticks[k] / total:.2f}" for k in ("RUN", "DEGRADED", "HOLD")),
    )
    if c["mode"] != "off":
        energy = c["channel_energy_injected_J"]
        row(
            f"coupling {c['mode']}: energy injected by the channel [J]",
            "-" if energy is None else f"{energy:.3g}",
        )
        held = 100 * ticks["HOLD"] / total
        stable = "yes" + (f", but {held:.1f} % of the ticks in HOLD" if ticks["HOLD"] else "")
        row(
            "stable (force < 100 N, states finite, within reach)",
            stable if c["stable"] else f"no, from t = {c['unstable_from_s']} s",
        )
    console.print(table)


def print_network(metrics: dict[str, Any], console: Console) -> None:
    """Per direction: sent, delivered, not received (and dropped), rejected, latency."""
    direct = metrics.get("run", {}).get("direct")
    lost = "lost on the direct link" if direct else "dropped by the relay's netem"
    table = Table(
        title="network",
        caption=f"not received = sent - delivered: {lost}, in flight at the end, or sent after "
        "the receiver stopped; stale: arrived behind a newer sample",
    )
    for col in (
        "direction", "sent", "delivered", "not received", "dropped", "stale (late/reordered)",
        "other rejected", "p50 ms", "p99 ms",
    ):  # fmt: skip
        table.add_column(col, justify="right")
    for d in ("m2s", "s2m"):
        link = metrics["network"].get(d)
        if link is None:
            table.add_row(d, *["-"] * 8)
            continue
        lat = link["latency_ms"]
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        table.add_row(
            d,
            str(link["sent"]),
            str(link["delivered"]),
            str(link.get("not_received", link["sent"] - link["delivered"])),
            "-" if link.get("dropped") is None else str(link["dropped"]),
            str(link["rejected"].get("stale", 0)),
            str(sum(v for k, v in link["rejected"].items() if k != "stale")),
            fmt(lat["p50"]),
            fmt(lat["p99"]),
        )
    console.print(table)


def failed_checks(metrics: dict[str, Any]) -> list[str]:
    """The SPEC §5 checks the run fails (those that do not apply are not counted)."""
    return _failed(spec_checks(metrics))


def _failed(checks: list[tuple[str, str, bool | None]]) -> list[str]:
    return [what for what, _, ok in checks if ok is False]


def print_summary(metrics: dict[str, Any], out_dir: Path, console: Console | None = None) -> None:
    """The SPEC §5 checks as a table, and where the files are."""
    console = console or make_console()
    table = Table(title="SPEC §5: what the zero-delay reproduction must show")
    table.add_column("check")
    table.add_column("measured", justify="right")
    table.add_column("", justify="center")
    checks = spec_checks(metrics)
    for what, measured, ok in checks:
        verdict = "-" if ok is None else "[green]pass[/]" if ok else "[red]FAIL[/]"
        table.add_row(what, measured, verdict)
    console.print(table)
    failed = _failed(checks)
    if failed:
        judged = sum(ok is not None for _, _, ok in checks)
        console.print(
            f"[red]{len(failed)} of {judged} checks FAIL[/] (exit code 1). They are the "
            "paper's, for its default experiment: with --set or --config, a FAIL may be what "
            "the change shows."
        )
    run, timing = metrics["run"], metrics["timing"]
    zenoh = run.get("transport") == "zenoh"
    how = "three processes over Zenoh, lockstep" if zenoh else "in-process"
    rtf = timing.get("real_time_factor")
    console.print(
        f"{how}: wall {timing['wall_s']:.2f} s" + (f", {rtf:.1f}x real time" if rtf else "")
    )
    recording = metrics["run"].get("recording")
    files = ["metrics.json", "traces.parquet", "config.toml"]
    if metrics.get("files", {}).get("figures"):
        files.append("figures/")
    console.print(
        f"results in {out_dir}/: {', '.join(files)}"
        + (
            f", {Path(recording).name} (open it with: rerun {recording}), "
            f"{Path(recording).with_suffix('.rbl').name} (its layout, to open beside any "
            "recording)"
            if recording
            else ""
        )
    )


def reproduce(
    cfg: Config,
    out_dir: Path,
    *,
    transport: str = "zenoh",
    figures: bool = True,
    ablation: bool = True,
    session: str = "reproduce",
    key_file: str | None = None,
    rerun: str = "save",
    console: Console | None = None,
) -> dict[str, Any]:
    """Run the experiment, write the output folder, print the checks; return the metrics."""
    info = {"command": "reproduce"}
    # the ablation compares with the RBF term off: meaningless when it is off already
    ablation = ablation and cfg.master.rbf_enabled
    if transport == "inproc":
        from telerehab.launcher import clear_outputs
        from telerehab_runtime.options import make_out_dir

        result = run_inproc(cfg)
        make_out_dir(out_dir)  # (a clear message when it cannot be a folder)
        clear_outputs(out_dir)
        metrics = result.metrics(info)
        master, slave = result.master.trace.table(), result.slave.trace.table()
        if ablation:
            metrics["ablation"] = {"rbf_off": rbf_off_ablation(cfg, metrics["master"])}
        if rerun != "off":
            metrics["run"]["recording"] = str(save_inproc_recording(result, out_dir, rerun))
        if figures:
            print("telerehab: drawing the figures ...", file=sys.stderr, flush=True)
        write_outputs(out_dir, metrics, master, slave, figures=figures)
    else:
        from telerehab.launcher import LaunchOptions, launch_run
        from telerehab.results import read_metrics
        from telerehab_runtime.files import write_metrics

        opts = LaunchOptions(
            out_dir=out_dir,
            session=session,
            clock="lockstep",
            key_file=key_file,
            figures=figures,
            rerun=rerun,
        )
        metrics = launch_run(cfg, opts, info)
        if ablation:
            print("telerehab: the RBF-off comparison run (in-process) ...", file=sys.stderr,
                  flush=True)  # fmt: skip
            metrics["ablation"] = {"rbf_off": rbf_off_ablation(cfg, metrics["master"])}
            on_disk = read_metrics(out_dir)
            on_disk["ablation"] = metrics["ablation"]
            write_metrics(out_dir / "metrics.json", on_disk)
    print_summary(metrics, out_dir, console)
    return metrics
