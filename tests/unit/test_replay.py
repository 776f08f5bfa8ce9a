"""Replaying arrivals through the pure cores (`telerehab.engine.replay_arrivals`) and a run
folder against its traces (`telerehab.replay`): the cores fed the samples a trace says each
site held give that trace back, bit for bit; a trace that differs is found where it differs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from common.config import config_to_dict
from common.protocol import SAFETY_STATES
from telerehab.cli import main as cli_main
from telerehab.engine import replay_arrivals, run_inproc
from telerehab.replay import replay_run
from telerehab_runtime.files import load_config, load_trajectory

HOLD = SAFETY_STATES.index("HOLD")

CASES = {
    "ideal": ["run.duration_s=2"],
    # late, lost, duplicated and reordered samples, and outages of ~100 messages: holds
    "impaired": [
        "run.duration_s=6",
        "network.m2s=delay 20ms 8ms distribution normal loss 5% duplicate 2% reorder 10%",
        "network.s2m=delay 10ms loss gemodel 1% 1%",
    ],
    "outages": ["run.duration_s=6", "network.m2s=loss gemodel 0.5% 1%"],
    "tdpa": ["run.duration_s=2", "bilateral.mode=tdpa", "network.m2s=delay 30ms",
             "network.s2m=delay 30ms 5ms"],
    "wave": ["run.duration_s=2", "bilateral.mode=wave", "network.m2s=delay 20ms loss 5%",
             "network.s2m=delay 20ms"],
}  # fmt: skip


def held(core) -> tuple[list[int], str]:
    """The seq of the peer sample a core held at each tick, from its trace."""
    column = "master_seq" if core.role == "slave" else "fb_seq"
    return core.trace.columns_dict()[column].astype(int).tolist(), column


@pytest.mark.parametrize("case", CASES)
def test_the_arrivals_of_an_inproc_run_give_its_traces_back(case: str) -> None:
    cfg = load_config(None, CASES[case])
    run = run_inproc(cfg)
    slave_gets, _ = held(run.slave)
    master_gets, _ = held(run.master)
    again = replay_arrivals(cfg, load_trajectory(cfg), slave_gets, master_gets)
    assert again.cut == {"master": None, "slave": None}
    for a, b in ((run.master, again.master), (run.slave, again.slave)):
        assert a.trace.array().tobytes() == b.trace.array().tobytes(), a.role
    if case == "outages":  # the case reaches the hold and the glide back
        safety = run.slave.trace.columns_dict()["safety"]
        assert np.sum(np.diff((safety == HOLD).astype(int)) == 1) >= 2


def test_ideal_arrivals_are_the_inproc_engine_over_a_perfect_link() -> None:
    cfg = load_config(None, ["run.duration_s=2"])
    n = cfg.run.n_ticks
    ideal = replay_arrivals(cfg, load_trajectory(cfg), list(range(n)), list(range(n)))
    run = run_inproc(cfg)
    assert ideal.slave.trace.array().tobytes() == run.slave.trace.array().tobytes()
    assert ideal.master.trace.array().tobytes() == run.master.trace.array().tobytes()


def test_a_sample_from_ahead_of_the_slave_is_made_first() -> None:
    """A live slave that stalled applies at its tick k a sample the master sent at k + 3:
    the replay runs the master ahead to make it."""
    cfg = load_config(None, ["run.duration_s=0.5"])
    n = cfg.run.n_ticks
    # the slave's tick 200 came 13 ms late: it applied the master's newest, from tick 212,
    # held it while catching up, and then ran 3 ticks behind the master
    gets = [k - 1 for k in range(200)] + [212] * 10 + [k + 3 for k in range(210, n - 3)]
    gets += [n - 1] * 3
    # meanwhile the master held the slave's last sample, then got them 4 ticks old
    fb = [k - 1 for k in range(200)] + [199] * 13 + [k - 4 for k in range(213, n)]
    again = replay_arrivals(cfg, load_trajectory(cfg), gets, fb)
    assert again.cut == {"master": None, "slave": None}
    assert held(again.slave)[0] == gets and held(again.master)[0] == fb
    # a sample from further ahead than the peer could have sent, given what the peer held:
    # each waits for the other
    fb[205] = 206
    stuck = replay_arrivals(cfg, load_trajectory(cfg), gets, fb)
    assert stuck.cut["master"] == "at tick 205 each site waited for the other"


def test_a_replay_stops_where_its_peer_cannot_make_the_sample() -> None:
    cfg = load_config(None, ["run.duration_s=0.5"])
    trajectory = load_trajectory(cfg)
    n = cfg.run.n_ticks
    # the master restarted: its ticks count from 0 again
    restarted = [k - 1 for k in range(300)] + list(range(n - 300))
    again = replay_arrivals(cfg, trajectory, restarted, list(range(-1, n - 1)))
    assert again.cut["slave"] == "at tick 300 it held master sample 0 after 298"
    assert again.ticks == {"master": 302, "slave": 300}
    assert again.cut["master"] == (
        "at tick 302 it held slave sample 301, past the slave's replay, which stopped"
    )
    # the master's trace ends early (killed): the slave held samples the trace lacks
    short = replay_arrivals(cfg, trajectory, list(range(-1, n - 1)), list(range(-1, 199)))
    assert short.cut["slave"] == "at tick 201 it held master sample 200, past the master's trace"
    assert short.ticks == {"master": 200, "slave": 201}


def write_run(tmp: Path, overrides: list[str]) -> Path:
    """An in-process run written as the sites write theirs: traces and site reports."""
    cfg = load_config(None, overrides)
    run = run_inproc(cfg)
    for role, core in (("master", run.master), ("slave", run.slave)):
        (tmp / role).mkdir(parents=True)
        pq.write_table(core.trace.table(), tmp / role / f"{role}.parquet")
        report = {"role": role, "config": config_to_dict(cfg)}
        if role == "slave":
            report.update(run.slave.report())
        (tmp / role / f"{role}.json").write_text(json.dumps(report))
    return tmp


def test_a_run_folder_replays_identical_and_the_cli_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = write_run(tmp_path, ["run.duration_s=3", *CASES["impaired"][1:]])
    report = replay_run(out)
    assert report.identical
    assert report.compared == report.recorded == {"master": 3000, "slave": 3000}
    assert report.H_hat["run"] == report.H_hat["replayed"]
    assert report.H_hat["ideal link"] != report.H_hat["run"]  # the impaired link shows
    assert report.slave_irregular_ticks > 500
    assert cli_main(["replay", str(out), "--no-ideal"]) == 0
    printed = capsys.readouterr().out
    assert "slave: identical, bit for bit, over all 3000 ticks" in printed
    assert "master: identical, bit for bit, over all 3000 ticks" in printed


def test_a_trace_that_differs_is_found_where_it_differs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = write_run(tmp_path, CASES["ideal"])
    path = out / "slave" / "slave.parquet"
    table = pq.read_table(path)
    force = table.column("fe_y_N").to_numpy().copy()
    force[1234] = np.nextafter(force[1234], np.inf)  # one bit of one cell
    i = table.column_names.index("fe_y_N")
    pq.write_table(table.set_column(i, "fe_y_N", pa.array(force)), path)
    report = replay_run(out, ideal=False)
    assert not report.identical
    assert report.differences["master"] is None
    diff = report.differences["slave"]
    assert diff is not None and (diff.tick, diff.column) == (1234, "fe_y_N")
    assert cli_main(["replay", str(out), "--no-ideal"]) == 1
    assert "slave: DIFFERS at tick 1234 (t = 1.234 s), column fe_y_N" in capsys.readouterr().out


def test_a_folder_without_the_sites_is_one_clear_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli_main(["replay", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "needs the sites' folders master/ and slave/" in err
    # an in-process run's folder: said to be one, not a folder that lacks something
    (tmp_path / "metrics.json").write_text('{"run": {"transport": "inproc"}}')
    assert cli_main(["replay", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "is an in-process run (--transport inproc)" in err and "needs" not in err


def test_a_replay_that_stops_early_says_where_and_exits_3(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A killed master's trace ends before the samples the slave held: no difference, but
    not the whole run (exit 3, not 0 and not 1)."""
    out = write_run(tmp_path, CASES["ideal"])
    path = out / "master" / "master.parquet"
    pq.write_table(pq.read_table(path).slice(0, 1200), path)
    report = replay_run(out, ideal=False)
    assert report.differences == {"master": None, "slave": None}
    assert report.compared == {"master": 1200, "slave": 1200}
    assert report.exit_status == 3
    assert cli_main(["replay", str(out), "--no-ideal"]) == 3
    printed = capsys.readouterr().out
    assert (
        "slave: identical over 1200 of 2000 ticks; its replay stopped at tick 1200: at tick "
        "1200 it held master sample 1200, past the master's trace"
    ) in printed


def test_a_trace_that_cannot_be_read_is_one_clear_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = write_run(tmp_path, CASES["ideal"])
    path = out / "slave" / "slave.parquet"
    path.write_bytes(b"not parquet at all")
    assert cli_main(["replay", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"replay: cannot read {path}" in err and "Traceback" not in err
    path.unlink()
    assert cli_main(["replay", str(out)]) == 2
    assert "replay: no slave trace in" in capsys.readouterr().err


def test_configs_that_differ_between_the_sites_are_said(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = write_run(tmp_path, CASES["ideal"])
    report_path = out / "slave" / "slave.json"
    report = json.loads(report_path.read_text())
    report["config"]["slave"]["gamma_H"] = 4.0
    report_path.write_text(json.dumps(report))
    assert cli_main(["replay", str(out), "--no-ideal"]) == 0  # the master's config is the run's
    assert "warning: the two site reports hold different configs" in capsys.readouterr().out
