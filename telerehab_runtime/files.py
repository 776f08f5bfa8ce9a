"""What the user names on disk, read where the text enters: config files, trajectory samples,
netem trace files; and the JSON documents the processes write."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common.config import Config, config_from_toml
from common.errors import ConfigError
from common.netem_spec import NetemSpec, parse_netem

if TYPE_CHECKING:
    from common.trajectory import Trajectory

# (the trajectory, the plant and the metrics are imported where they are used: they bring
# numpy, ~0.2 s of CPU on a slow VM, which `telerehab run` would otherwise spend loading its
# config before it starts any of its processes)


def read_text(path: str | Path) -> str:
    """A UTF-8 text file; an unreadable one is a ConfigError naming it."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read '{path}': {exc.strerror}") from exc


def load_config(
    path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> Config:
    """Read a TOML file (or the defaults), apply `--set` overrides, and validate everything."""
    if path is None:
        return config_from_toml("", overrides=overrides, read_file=read_text)
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file '{path}': {exc.strerror}") from exc
    return config_from_toml(
        text, str(path), overrides, read_file=read_text, base_dir=str(path.parent.resolve())
    )


def parse_netem_text(text: str, where: str) -> NetemSpec:
    """tc netem words given on a command line or over the wire, parsed once, with `trace FILE`
    read from disk; an error names where the text came from."""
    try:
        return parse_netem(text, read_file=read_text)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_trajectory(cfg: Config) -> Trajectory:
    """The configured trajectory; reads the CSV file when the config names one."""
    csv_text = ""
    if cfg.trajectory.kind == "csv":
        try:
            csv_text = read_text(cfg.trajectory.csv_path)
        except ConfigError as exc:
            raise ConfigError(f"trajectory.csv_path: {exc}") from None
    from common.plant import Arm
    from common.trajectory import make_trajectory

    return make_trajectory(cfg.trajectory, Arm.from_config(cfg.arm), cfg.arm.elbow, csv_text)


def write_metrics(path: Path, metrics: dict[str, Any]) -> None:
    """A JSON document (metrics.json, a process's report), with NaN and inf as null."""
    from common.metrics import json_safe

    path.write_text(json.dumps(json_safe(metrics), indent=2) + "\n", encoding="utf-8")
