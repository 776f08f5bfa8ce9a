"""`telerehab sweep`: run a grid (or list) of conditions, in parallel, resumable.

A sweep file is TOML:

    [sweep]
    name = "delay"
    base = { "run.duration_s" = 20.0, "safety.enabled" = false }   # every run
    [sweep.grid]                          # every combination of these
    "network.delay_ms" = [0, 50, 100]     # one-way delay of each direction (RTT = 2x)
    "bilateral.mode" = ["direct", "wave"]
    seed = [0, 1]
    [[sweep.runs]]                        # and/or explicit runs
    "bilateral.mode" = "off"

Keys are config keys (`section.key`), `seed`, or the network shorthands `network.delay_ms`,
`network.jitter_ms`, `network.distribution`, `network.loss_percent`,
`network.loss_model` ("random" or "gemodel", whose bad state then holds 1/r = 1/(30 %) ≈ 3
messages), which build the same tc netem words for both directions (`network.m2s` /
`network.s2m` may also be given whole). `seed` and the shorthands belong in the grid and the
runs; `base` takes config keys only.

Each finished run is appended to `rows.jsonl` at once, so Ctrl-C keeps what finished and
running the same sweep again skips it; rows of another sweep (an edited grid or base) in the
same folder are ignored, with one warning. At the end `results.csv`, `results.parquet`, plots and
`summary.md` are written from this sweep's finished rows. docs/SWEEPS.md is the user's guide.

The rows run in a local process pool by default, or on an existing Dask distributed cluster
with `scheduler="tcp://HOST:8786"` (`telerehab sweep --scheduler`; `telerehab.sweep_cluster`,
docs/CLUSTER.md): the same rows, bit for bit, and only this process writes the files.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import itertools
import json
import logging
import math
import os
import time
import tomllib
import typing
from collections.abc import Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from common.config import Config, config_from_dict, config_to_dict, config_to_toml, parse_overrides
from common.errors import ConfigError
from common.netem_spec import NetemSpec
from telerehab_runtime.files import load_config, read_text

log = logging.getLogger(__name__)

SHORTHANDS = (
    "network.delay_ms",
    "network.jitter_ms",
    "network.distribution",
    "network.loss_percent",
    "network.loss_model",
)
# what a sweep's grid and runs take besides config keys (`seed` is run.seed)
SWEEP_KEYS = ("seed", *SHORTHANDS)
ROWS_FILE = "rows.jsonl"


def _config_keys(cls: type = Config, prefix: str = "") -> dict[str, list[str]]:
    """Each table of the config (\"\" for the top) and the names it holds, dotted from the top."""
    names: list[str] = []
    out: dict[str, list[str]] = {prefix.rstrip("."): names}
    for name, tp in typing.get_type_hints(cls).items():
        names.append(name)
        if dataclasses.is_dataclass(tp) and tp is not NetemSpec:
            out.update(_config_keys(tp, f"{prefix}{name}."))
    return out


CONFIG_TABLES = _config_keys()


def _is_config_key(key: str) -> bool:
    table, _, name = key.rpartition(".")
    return name in CONFIG_TABLES.get(table, ())


def _unknown_key(key: str, where: str) -> ConfigError:
    """An unknown sweep key: the closest key it may mean, the valid ones here, the shorthands."""
    table = key.rpartition(".")[0]
    while table not in CONFIG_TABLES:  # the deepest table of the key that exists
        table = table.rpartition(".")[0]
    prefix = f"{table}." if table else ""
    here = [prefix + name for name in CONFIG_TABLES[table]] + list(SWEEP_KEYS)
    every = [f"{t}.{n}" if t else n for t, names in CONFIG_TABLES.items() for n in names]
    close = difflib.get_close_matches(key, here, n=1) or difflib.get_close_matches(
        key, every + list(SWEEP_KEYS), n=1
    )
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return ConfigError(
        f"{where}: unknown config key '{key}'{hint}; valid keys here: "
        f"{', '.join(CONFIG_TABLES[table])}; sweep shorthands: {', '.join(SWEEP_KEYS)}"
    )


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables as dotted keys: TOML reads `network.delay_ms = 1` as a table `network`,
    the same key as the quoted `"network.delay_ms" = 1`."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _check_keys(keys: Iterable[str], where: str, shorthands: bool = True) -> None:
    for key in keys:
        if key in SWEEP_KEYS and not shorthands:
            raise ConfigError(
                f"{where}: '{key}' is a sweep shorthand, which sweep.base does not take: put it "
                "in sweep.grid (a list of one value is fine) or in each [[sweep.runs]], or in "
                "base give the config key itself (run.seed; network.m2s and network.s2m as "
                'tc netem words, e.g. "delay 50ms")'
            )
        if not (_is_config_key(key) or key in SWEEP_KEYS):
            raise _unknown_key(key, where)


@dataclasses.dataclass(frozen=True, slots=True)
class Condition:
    """One run of a sweep: its settings (as written in the sweep file), the hash of the base
    config they apply to, and its id (of both: a row computed on another base is not this
    run's, so an edited sweep.base or --config runs again instead of resuming)."""

    settings: tuple[tuple[str, Any], ...]
    base_hash: str = ""

    @property
    def id(self) -> str:
        text = json.dumps(dict(self.settings), sort_keys=True, default=str)
        return hashlib.sha1((text + self.base_hash).encode()).hexdigest()[:12]

    def as_dict(self) -> dict[str, Any]:
        return dict(self.settings)


def _number(settings: dict[str, Any], key: str) -> float:
    value = settings.get(key, 0)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{key} must be a number, got {value!r}")
    return float(value)


def netem_words(settings: dict[str, Any]) -> str:
    """tc netem words for one direction from the network shorthands."""
    words = []
    delay = _number(settings, "network.delay_ms")
    jitter = _number(settings, "network.jitter_ms")
    if delay or jitter:
        words.append(f"delay {delay:g}ms")
        if jitter:
            words.append(f"{jitter:g}ms")
            dist = settings.get("network.distribution")
            if dist:
                words.append(f"distribution {dist}")
    loss = _number(settings, "network.loss_percent")
    if not 0 <= loss <= 100:
        raise ConfigError(f"network.loss_percent must be within 0..100, got {loss:g}")
    if loss:
        model = settings.get("network.loss_model", "random")
        if model == "gemodel":
            # bursts: p chosen so the chain's mean loss is `loss` with r = 30 % (mean burst ~3)
            r = 30.0
            most = 100.0 * 100.0 / (100.0 + r)  # where p reaches 100 %
            if loss > most:
                raise ConfigError(
                    f"network.loss_percent with network.loss_model 'gemodel' must be at most "
                    f"{most:.3g} (bursts of 1/r = 1/(30 %) messages), got {loss:g}; "
                    "use loss_model 'random' for more"
                )
            p = r * loss / (100.0 - loss)
            words.append(f"loss gemodel {p:g}% {r:g}%")
        elif model == "random":
            words.append(f"loss {loss:g}%")
        else:
            raise ConfigError(f"network.loss_model must be 'random' or 'gemodel', got {model!r}")
    return " ".join(words)


def condition_config(base: Config, cond: Condition) -> Config:
    """The full config of one condition."""
    settings = cond.as_dict()
    over: list[str] = []
    data = config_to_dict(base)
    plain: dict[str, Any] = {}
    for key, value in settings.items():
        if key in SHORTHANDS:
            continue
        if key == "seed":
            plain["run.seed"] = value
        else:
            plain[key] = value
    if any(k in settings for k in SHORTHANDS):
        words = netem_words(settings)
        plain.setdefault("network.m2s", words)
        plain.setdefault("network.s2m", words)
    nested = parse_overrides(over)
    for key, value in plain.items():
        node = nested
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    for section, values in nested.items():
        if section not in data or not isinstance(data[section], dict):
            raise ConfigError(f"sweep: unknown config section {section!r} in {sorted(nested)}")
        if not isinstance(values, dict):
            raise ConfigError(f"sweep: {section!r} needs a key, like {section}.something")
        data[section] = {**data[section], **values}
    return config_from_dict(data, read_file=read_text)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file."""

    name: str
    base: Config
    conditions: tuple[Condition, ...]


def parse_sweep(text: str, source: str = "<sweep>", config_path: str | None = None) -> SweepSpec:
    """Read a sweep file's text into its base config and list of conditions."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source} is not valid TOML: {exc}") from exc
    sweep = doc.get("sweep")
    if not isinstance(sweep, dict):
        raise ConfigError(f"{source}: needs a [sweep] table")
    unknown = set(sweep) - {"name", "base", "grid", "runs"}
    if unknown:
        raise ConfigError(
            f"{source}: unknown [sweep] keys {sorted(unknown)}; use name, base, grid, runs"
        )
    base_over = sweep.get("base", {})
    if not isinstance(base_over, dict):
        raise ConfigError(f"{source}: sweep.base must be a table of config keys")
    base_over = _flatten(base_over)
    _check_keys(base_over, f"{source}: sweep.base", shorthands=False)
    base = load_config(
        config_path,
        [f"{k}={json.dumps(v) if isinstance(v, str) else _toml(v)}" for k, v in base_over.items()],
    )
    base_hash = hashlib.sha1(config_to_toml(base).encode()).hexdigest()[:12]
    conditions: list[Condition] = []
    grid = sweep.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError(f"{source}: sweep.grid must be a table of lists")
    grid = _flatten(grid)
    _check_keys(grid, f"{source}: sweep.grid")
    if grid:
        keys = list(grid)
        for key in keys:
            if not isinstance(grid[key], list) or not grid[key]:
                raise ConfigError(f"{source}: sweep.grid.{key} must be a non-empty list")
        for values in itertools.product(*(grid[k] for k in keys)):
            conditions.append(Condition(tuple(zip(keys, values, strict=True)), base_hash))
    for i, run in enumerate(sweep.get("runs", [])):
        if not isinstance(run, dict):
            raise ConfigError(f"{source}: sweep.runs[{i}] must be a table")
        run = _flatten(run)
        _check_keys(run, f"{source}: sweep.runs[{i}]")
        conditions.append(Condition(tuple(run.items()), base_hash))
    if not conditions:
        raise ConfigError(f"{source}: no runs: give sweep.grid and/or [[sweep.runs]]")
    by_id: dict[str, Condition] = {}
    for cond in conditions:  # the same settings in another key order are the same run
        by_id.setdefault(cond.id, cond)
    unique = list(by_id.values())
    for cond in unique:  # fail before running anything
        condition_config(base, cond)
    return SweepSpec(str(sweep.get("name", Path(source).stem)), base, tuple(unique))


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return json.dumps(value)


def _summary_row(
    cond: Condition, cfg: Config, metrics: dict[str, Any], wall_s: float
) -> dict[str, Any]:
    """One results row: the condition's settings, the derived network figures, the metrics."""
    settings = cond.as_dict()
    delay = float(settings.get("network.delay_ms", 0) or 0)
    m, s, c = metrics["master"], metrics["slave"], metrics["coupling"]

    def worst(values: list[float] | None) -> float | None:
        if values is None:
            return None
        finite = [v for v in values if v is not None and math.isfinite(v)]
        return max(finite) if len(finite) == len(values) else math.inf

    row: dict[str, Any] = {"id": cond.id}
    for key, value in settings.items():
        row[key] = value
    row.update(
        {
            "mode": cfg.bilateral.mode,
            "rtt_ms": 2 * delay if "network.delay_ms" in settings else None,
            "m2s": cfg.network.m2s.to_text(),
            "s2m": cfg.network.s2m.to_text(),
            "patient": cfg.patient.kind,
            "trajectory": cfg.trajectory.kind,
            "seed": cfg.run.seed,
            "tracking_rms_tail_rad": worst(m["tracking_rms_tail_rad"]),
            "master_slave_rms_m": worst(s["master_slave_rms_m"]),
            # the delay as the slave met it: how old the master's state it followed was
            "master_age_p50_ms": (s.get("master_age_ms") or {}).get("p50"),
            "peak_contact_force_norm_N": s["peak_contact_force_norm_N"],
            "force_tracking_rms_N": worst(c["force_tracking_rms_N"]),
            "channel_energy_injected_J": c["channel_energy_injected_J"],
            "H_hat_rel_error_final": _H_error(s),
            "tdpa_dissipated_J": (
                sum(c["tdpa_dissipated_J"].values()) if "tdpa_dissipated_J" in c else None
            ),
            "slave_mode": cfg.slave.mode,
            "stable": c["stable"],
            "unstable_from_s": c["unstable_from_s"],
            "hold_ticks": s["safety"]["ticks"]["HOLD"],
            "finite": bool(m["finite"] and s["finite"]),
            "wall_s": wall_s,
        }
    )
    return row


def _H_error(s: dict[str, Any]) -> float | None:
    """|Ĥ - H| / H at the end of the run, worst axis (None where Ĥ is not adapted)."""
    final = s.get("H_hat_final")
    if not final or any(h is None or not math.isfinite(h) for h in final):
        return None
    return max(abs(h - ht) / ht for h, ht in zip(final, s["H_true"], strict=True))


def run_condition_inproc(base: Config, cond: Condition) -> dict[str, Any]:
    """Run one condition in this process (the pool's work item)."""
    from telerehab.engine import run_inproc

    cfg = condition_config(base, cond)
    started = time.perf_counter()
    result = run_inproc(cfg)
    metrics = result.metrics({"command": "sweep"})
    return _summary_row(cond, cfg, metrics, time.perf_counter() - started)


def run_condition_zenoh(base: Config, cond: Condition, out_dir: Path) -> dict[str, Any]:
    """Run one condition as three processes over Zenoh in lockstep."""
    from telerehab.launcher import LaunchOptions, launch_run

    cfg = condition_config(base, cond)
    started = time.perf_counter()
    opts = LaunchOptions(
        out_dir=out_dir / "runs" / cond.id,
        session=f"sweep-{cond.id}",
        clock="lockstep",
        show_status=False,
        figures=False,
    )
    metrics = launch_run(cfg, opts, {"command": "sweep"})
    return _summary_row(cond, cfg, metrics, time.perf_counter() - started)


def _load_rows(path: Path) -> dict[str, dict[str, Any]]:
    rows: dict[str, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            if line.strip():
                row = json.loads(line)
                rows[row["id"]] = row
    return rows


def run_sweep(
    spec: SweepSpec,
    out_dir: Path,
    *,
    transport: str = "inproc",
    jobs: int | None = None,
    progress: bool = True,
    scheduler: str | None = None,
    cluster_options: dict[str, float] | None = None,
) -> list[dict[str, Any]]:
    """Run every unfinished condition, then write the results; returns every finished row.

    `scheduler` (a Dask scheduler address, `tcp://HOST:8786`) runs the rows on that cluster
    instead of the local process pool (`telerehab.sweep_cluster`); rows are identical either way.
    """
    from rich.progress import (
        BarColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    out_dir.mkdir(parents=True, exist_ok=True)
    rows_path = out_dir / ROWS_FILE
    found = _load_rows(rows_path)
    ids = {c.id for c in spec.conditions}
    done = {key: row for key, row in found.items() if key in ids}
    if len(found) > len(done):  # the folder held another sweep (or this one before an edit)
        log.warning(
            "%s holds %d finished rows of another sweep file or an edited grid or base: this sweep "
            "ignores them (they stay in the file); use a new --out, or delete %s, to start clean",
            rows_path,
            len(found) - len(done),
            out_dir,
        )
    todo = [c for c in spec.conditions if c.id not in done]
    cluster = None
    if scheduler is not None:
        if transport != "inproc" or jobs is not None:
            raise ConfigError(
                "--scheduler runs the rows in-process on the Dask workers: drop "
                "--transport zenoh and --jobs (the workers' --nworkers sets the parallelism)"
            )
        from telerehab.sweep_cluster import ClusterRunner

        cluster = ClusterRunner.connect(scheduler, **(cluster_options or {})) if todo else None
        jobs = cluster.n_workers() if cluster else 0
    jobs = jobs or (1 if transport == "zenoh" else (os.cpu_count() or 1))
    log.info(
        "sweep %s: %d runs, %d already done, %d jobs",
        spec.name,
        len(spec.conditions),
        len(done),
        jobs,
    )
    interrupted = False
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    with (
        rows_path.open("a", encoding="utf-8") as sink,
        Progress(*columns, disable=not progress) as bar,
    ):
        task = bar.add_task(spec.name, total=len(spec.conditions), completed=len(done))

        def record(row: dict[str, Any]) -> None:
            if row["id"] in done:  # a row computed twice (a cluster's retry) is kept once
                return
            done[row["id"]] = row
            sink.write(json.dumps(row, default=str) + "\n")
            sink.flush()
            bar.advance(task)

        try:
            if cluster is not None:
                cluster.run(spec.base, todo, record)
            elif transport == "zenoh":
                for cond in todo:
                    record(run_condition_zenoh(spec.base, cond, out_dir))
            else:
                with ProcessPoolExecutor(max_workers=jobs) as pool:
                    pending: set[Future[dict[str, Any]]] = {
                        pool.submit(run_condition_inproc, spec.base, c) for c in todo
                    }
                    try:
                        while pending:
                            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                            for fut in finished:
                                record(fut.result())
                    except KeyboardInterrupt:
                        for fut in pending:
                            fut.cancel()
                        raise
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if cluster is not None:
                cluster.close()
    rows = [done[c.id] for c in spec.conditions if c.id in done]
    write_results(rows, out_dir, spec.name)
    if interrupted:
        raise KeyboardInterrupt
    return rows


def write_results(rows: list[dict[str, Any]], out_dir: Path, name: str) -> None:
    """results.csv, results.parquet, plots/ and summary.md from the finished rows."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    if not rows:
        return
    keys: list[str] = []
    for row in rows:
        for key in row:
            if key not in keys:
                keys.append(key)
    table = pa.table({k: [_cell(r.get(k)) for r in rows] for k in keys})
    pq.write_table(table, out_dir / "results.parquet")
    pacsv.write_csv(table, out_dir / "results.csv")
    from telerehab.sweep_report import make_plots, write_summary

    plots = make_plots(rows, out_dir / "plots")
    write_summary(rows, out_dir / "summary.md", name, plots)


def _cell(value: Any) -> Any:
    if isinstance(value, float) and math.isinf(value):
        return None
    return value


def conditions_table(conditions: Iterable[Condition]) -> list[dict[str, Any]]:
    """The conditions as plain dicts (for --dry-run)."""
    return [{"id": c.id, **c.as_dict()} for c in conditions]
