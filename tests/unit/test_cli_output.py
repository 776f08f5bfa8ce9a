"""What the command line prints: netem times need a unit, `run` shows each direction as
parsed, and tables written to a pipe or a log are not cut to 80 columns."""

from __future__ import annotations

from typing import Any

import pytest

from telerehab import cli
from telerehab.console import make_console
from telerehab.engine import run_inproc
from telerehab.reproduce import print_network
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
    assert "direction" in tables and "stale (late/reordered)" in tables and "1935.613" in tables
    assert "[rad]" in tables and "[kg]" in tables  # units are text, not rich markup


def test_tables_to_a_pipe_use_a_wide_console(
    capsys: pytest.CaptureFixture[str], no_columns: None
) -> None:
    console = make_console()
    assert not console.is_terminal and console.width >= 150
    metrics = run_inproc(load_config(None, ["run.duration_s=0.05"])).metrics()
    print_network(metrics, console)
    header = next(line for line in capsys.readouterr().out.splitlines() if "direction" in line)
    columns = ("sent", "delivered", "not received", "dropped", "stale (late/reordered)",
               "other rejected", "p99 ms")  # fmt: skip
    for column in columns:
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


@pytest.mark.slow  # two in-process reproductions
def test_reproduce_exits_1_when_a_check_fails(
    tmp_path, capsys: pytest.CaptureFixture[str], no_columns: None
) -> None:
    base = ["reproduce", "--transport", "inproc", "--no-figures", "--no-ablation", "--rerun", "off"]
    assert cli.main([*base, "--out", str(tmp_path / "default")]) == 0
    assert "FAIL" not in capsys.readouterr().out
    # without the RBF term the steady error is far above the paper's 1e-3 rad
    off = ["--set", "master.rbf_enabled=false", "--out", str(tmp_path / "off")]
    assert cli.main([*base, *off]) == 1
    out = capsys.readouterr().out
    assert "checks FAIL (exit code 1)" in out and "for its default experiment" in out


@pytest.mark.parametrize("no_figures", [False, True])
def test_merge_lists_the_figures_only_when_it_drew_them(
    tmp_path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], no_figures
) -> None:
    import telerehab.merge
    import telerehab.reproduce

    for role in ("master", "slave"):
        (tmp_path / role).mkdir()
    drawn = []
    monkeypatch.setattr(
        telerehab.merge, "merge_run", lambda *a, figures, **k: drawn.append(figures) or {}
    )
    monkeypatch.setattr(telerehab.reproduce, "print_control", lambda *a: None)
    monkeypatch.setattr(telerehab.reproduce, "print_network", lambda *a: None)
    assert cli.main(["merge", str(tmp_path), *(["--no-figures"] if no_figures else [])]) == 0
    assert drawn == [not no_figures]
    assert ("figures/" in capsys.readouterr().out) is not no_figures


def test_an_interrupted_run_names_the_window_of_its_tracking_rms(
    capsys: pytest.CaptureFixture[str], no_columns: None
) -> None:
    from telerehab.reproduce import print_control

    metrics = run_inproc(load_config(None, ["run.duration_s=0.4"])).metrics()
    print_control(metrics, make_console())
    assert "t >= T/2 = 0.2 s" in capsys.readouterr().out
    # stopped by Ctrl-C after 300 of its 400 ticks
    metrics["run"]["interrupted"] = True
    metrics.setdefault("timing", {}).setdefault("sites", {})["master"] = {"ticks": 300}
    print_control(metrics, make_console())
    assert "0.2 s <= t < 0.3 s (stopped)" in capsys.readouterr().out
    # stopped before T/2: the window stays T/2's, and the n/a says why
    metrics["timing"]["sites"]["master"] = {"ticks": 150}
    metrics["master"]["tracking_rms_tail_rad"] = None
    print_control(metrics, make_console())
    out = capsys.readouterr().out
    assert "t >= T/2 = 0.2 s" in out and "<= t <" not in out
    assert "n/a (stopped at 0.1 s, before T/2 = 0.2 s)" in out


def test_a_bad_rerun_spec_is_refused_before_anything_is_printed(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["run", "--rerun", "bogus", "--m2s", "delay 5ms"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "--rerun 'bogus'" in out.err
    # and a key file or an endpoint that cannot be used: before the network's banner
    for args, said in (
        (["--key-file", "/nonexistent/key"], "key file '/nonexistent/key' does not exist"),
        (["-l", "tcp/127.0.0.1:notaport"], "-l/--listen 'tcp/127.0.0.1:notaport'"),
    ):
        assert cli.main(["run", *args]) == 2
        out = capsys.readouterr()
        assert out.out == "" and said in out.err


@pytest.mark.parametrize("command", ["run", "reproduce"])
def test_an_out_folder_that_cannot_be_made_is_named_as_out(
    tmp_path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    (tmp_path / "a-file").write_text("", encoding="utf-8")
    out = tmp_path / "a-file" / "run"
    extra = (
        ["--transport", "inproc", "--no-figures", "--no-ablation"] if command == "reproduce" else []
    )
    args = [command, *extra, "--out", str(out), "--duration", "0.05", "--rerun", "off", "--quiet"]
    if command == "reproduce":
        args.remove("--quiet")
    assert cli.main(args) == 2
    assert f"--out {out}: cannot make the folder" in capsys.readouterr().err


def test_a_mistyped_option_is_named_with_its_commands_usage_and_the_option_meant(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main(["run", "--durtion", "3"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: telerehab run ")
    assert (
        "telerehab run: error: unrecognized arguments: --durtion 3 (did you mean --duration?)"
        in err
    )
    with pytest.raises(SystemExit):  # a nested command's own usage too; no hint for a stray word
        cli.main(["netem", "stats", "stray"])
    err = capsys.readouterr().err
    assert err.startswith("usage: telerehab netem stats ") and "did you mean" not in err


def test_a_stable_run_that_held_says_how_much_it_held(
    capsys: pytest.CaptureFixture[str], no_columns: None
) -> None:
    from telerehab.reproduce import print_control

    cfg = load_config(None, ["run.duration_s=0.2", "bilateral.mode=direct"])
    metrics = run_inproc(cfg).metrics()
    assert metrics["coupling"]["stable"]
    print_control(metrics, make_console())
    out = capsys.readouterr().out
    assert "stable (force < 100 N" in out and "in HOLD" not in out
    ticks = metrics["slave"]["safety"]["ticks"]
    ticks["HOLD"], ticks["RUN"] = 50, ticks["RUN"] - 50
    print_control(metrics, make_console())
    assert "yes, but 25.0 % of the ticks in HOLD" in capsys.readouterr().out
