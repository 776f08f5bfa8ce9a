"""What the command line prints: netem times need a unit, `run` shows each direction as
parsed, and tables written to a pipe or a log are not cut to 80 columns."""

from __future__ import annotations

from typing import Any

import pytest

from telerehab import cli
from telerehab.engine import run_inproc
from telerehab.reproduce import make_console, print_network
from telerehab_runtime.files import load_config


@pytest.fixture
def no_columns(monkeypatch: pytest.MonkeyPatch) -> None:
    # a $COLUMNS from the shell running the tests would set the width itself
    monkeypatch.delenv("COLUMNS", raising=False)


@pytest.mark.parametrize("spec", ["delay 50", "delay 50ms 5", "loss 2% delay 1.5"])
def test_a_bare_netem_time_is_refused_naming_the_units(
    spec: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["run", "--m2s", spec, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "has no unit" in err and "s, ms, us or ns" in err


def test_run_prints_each_direction_as_parsed_and_whole_tables(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], no_columns: None
) -> None:
    seen: dict[str, Any] = {}

    def launch_run(cfg: Any, opts: Any, info: Any) -> dict[str, Any]:
        seen["out"] = capsys.readouterr().out  # printed before anything starts
        run = run_inproc(load_config(None, ["run.duration_s=0.05"]))
        metrics = run.metrics(info)
        metrics["network"]["m2s"]["latency_ms"]["p99"] = 1935.613
        return metrics

    monkeypatch.setattr("telerehab.launcher.launch_run", launch_run)
    code = cli.main(["run", "--m2s", "delay 50ms loss 2%", "--quiet", "--rerun", "off"])
    assert code == 0
    assert seen["out"].splitlines() == [
        "network m2s: delay 50ms loss random 2%",  # as parsed: canonical tc words
        "network s2m: (perfect link)",
    ]
    tables = capsys.readouterr().out
    assert "…" not in tables
    assert "direction" in tables and "late/reordered" in tables and "1935.613" in tables
    assert "[rad]" in tables and "[kg]" in tables  # units are text, not rich markup


def test_tables_to_a_pipe_use_a_wide_console(
    capsys: pytest.CaptureFixture[str], no_columns: None
) -> None:
    console = make_console()
    assert not console.is_terminal and console.width >= 150
    metrics = run_inproc(load_config(None, ["run.duration_s=0.05"])).metrics()
    print_network(metrics, console)
    header = next(line for line in capsys.readouterr().out.splitlines() if "direction" in line)
    for column in ("sent", "delivered", "dropped", "late/reordered", "other rejected", "p99 ms"):
        assert column in header


def test_columns_from_the_environment_win(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    assert make_console().width == 100


def test_version_is_looked_up_when_asked(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as done:
        cli.main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f"telerehab {version('telerehab')}"
