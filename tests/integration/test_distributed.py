"""The three processes over real Zenoh on loopback: lockstep equals in-process, delay, loss,
live reconfiguration, session isolation, realtime pacing, bad input on the command line."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from telerehab.engine import run_inproc
from telerehab_runtime.files import load_config
from tests.host_probe import host_assert
from tests.support import (
    Processes,
    assert_same_as_inproc,
    common_args,
    free_port,
    run_three,
    site_table,
)

# multiprocess runs of a few seconds each
pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_lockstep_over_zenoh_is_bit_identical_to_inproc(procs: Processes, tmp_path: Path) -> None:
    overrides = ["run.duration_s=1.0"]
    run_three(procs, tmp_path, free_port(), config_args=tuple(f"--set={o}" for o in overrides))
    assert_same_as_inproc(tmp_path, overrides)


def test_lockstep_with_impairments_is_bit_identical_to_inproc(
    procs: Processes, tmp_path: Path
) -> None:
    overrides = [
        "run.duration_s=1.0",
        "run.seed=3",
        "network.m2s=delay 20ms 5ms distribution normal loss 5% duplicate 2%",
        "network.s2m=delay 10ms loss gemodel 2% 30%",
    ]
    run_three(procs, tmp_path, free_port(), config_args=tuple(f"--set={o}" for o in overrides))
    assert_same_as_inproc(tmp_path, overrides)


def test_50ms_delay_makes_the_slave_lag_by_50ms(procs: Processes, tmp_path: Path) -> None:
    run_three(
        procs,
        tmp_path,
        free_port(),
        config_args=("--duration", "1.0"),
        relay_args=("--m2s", "delay 50ms"),
    )
    s, m = site_table(tmp_path, "slave"), site_table(tmp_path, "master")
    arrived = s["master_seq"] >= 0
    first = int(np.argmax(arrived))
    assert abs(first - 50) <= 1  # the first sample arrives 50 ticks in
    lag_ms = s["t_s"][arrived] * 1e3 - m["t_s"][s["master_seq"][arrived].astype(int)] * 1e3
    assert np.all(np.abs(lag_ms - 50.0) <= 1.0)
    # and what the slave applied is the master's trajectory 50 ms before
    assert np.allclose(s["xM_x_m"][first:], m["x_m"][: len(m["x_m"]) - first])


def test_10_percent_loss_delivers_90_percent(procs: Processes, tmp_path: Path) -> None:
    run_three(
        procs,
        tmp_path,
        free_port(),
        config_args=("--duration", "2.0", "--seed", "11"),
        relay_args=("--m2s", "loss 10%"),
    )
    master = json.loads((tmp_path / "master" / "master.json").read_text())
    slave = json.loads((tmp_path / "slave" / "slave.json").read_text())
    netem = json.loads((tmp_path / "netem" / "netem.json").read_text())
    sent, delivered = master["sent"], slave["inbox"]["arrived"]
    fraction = delivered / sent
    sigma = np.sqrt(0.9 * 0.1 / sent)
    assert abs(fraction - 0.9) < 3 * sigma
    assert netem["stats"]["m2s"]["dropped"] == sent - delivered


def test_live_reconfiguration_takes_effect(
    procs: Processes, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from telerehab.cli import main

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # lockstep ran these 5 000 ticks in ~4 s on a slow VM, faster elsewhere; the two CLI calls
    # below, made in this process, take a fraction of a second (as programs, ~1 s each there)
    duration = ["--duration", "5"]
    relay = procs.start("netem", "netem", "-l", endpoint, *common_args("live", tmp_path, "netem"),
                        *duration)  # fmt: skip
    relay.wait_ready()
    sites = [
        procs.start(r, f"{r}_site", "-e", endpoint, *common_args("live", tmp_path, r), *duration)
        for r in ("master", "slave")
    ]
    for p in sites:
        p.wait_ready()
    where = ["--session", "live", "-e", endpoint]
    # reconfigure while it runs; the relay applies it at the tick it is at
    assert main(["netem", "set", *where, "--m2s", "delay 30ms"]) == 0
    assert json.loads(capsys.readouterr().out)["m2s"] == "delay 30ms"
    assert main(["netem", "stats", *where, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["m2s"]["netem"] == "delay 30ms"
    for p in [*sites, relay]:
        assert p.wait(90) == 0, p.output
    events = json.loads((tmp_path / "netem" / "netem.json").read_text())["events"]
    assert len(events) == 1
    tick = events[0]["tick"]
    s = site_table(tmp_path, "slave")
    age = s["master_age_ms"]
    assert len(age) - tick > 1000, f"reconfigured at tick {tick} of {len(age)}: too late to judge"
    assert np.all(age[:tick] == 0.0)  # a perfect link before
    assert np.allclose(age[tick + 31 :], 30.0)  # 30 ms late once the first delayed one is in


def test_bad_live_reconfiguration_is_refused_with_the_reason(
    procs: Processes, tmp_path: Path
) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    relay = procs.start("netem", "netem", "-l", endpoint, *common_args("bad", tmp_path, "netem"))
    relay.wait_ready()
    cmd = [
        sys.executable,
        "-m",
        "telerehab.cli",
        "netem",
        "set",
        "--session",
        "bad",
        "-e",
        endpoint,
        "--m2s",
        "delay fast",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert "delay" in out.stderr and "fast" in out.stderr and "Traceback" not in out.stderr


def test_two_sessions_on_one_network_do_not_see_each_other(
    procs: Processes, tmp_path: Path
) -> None:
    """Pair A and pair B share one Zenoh network (one router); each stays its own run."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = procs.start("router", "telerehab.cli", "router", "-l", endpoint, "--duration", "120")
    router.wait_ready()
    configs = {
        "pairA": ["run.duration_s=1.0"],
        "pairB": [
            "run.duration_s=1.0",
            "trajectory.amplitude_rad=[0.5, 0.8]",
            "run.seed=5",
            "network.m2s=delay 3ms",
        ],
    }
    relays, sites = [], []
    for session, overrides in configs.items():
        sets = [f"--set={o}" for o in overrides]
        out = tmp_path / session
        relays.append(
            procs.start(
                f"netem-{session}",
                "netem",
                "-e",
                endpoint,
                *common_args(session, out, "netem"),
                *sets,
            )
        )
        relays[-1].wait_ready()
        for role in ("master", "slave"):
            sites.append(
                procs.start(
                    f"{role}-{session}",
                    f"{role}_site",
                    "-e",
                    endpoint,
                    *common_args(session, out, role),
                    *sets,
                )
            )
    for p in [*sites, *relays]:
        assert p.wait(90) == 0, p.output
    for session, overrides in configs.items():
        assert_same_as_inproc(tmp_path / session, overrides)
        slave = json.loads((tmp_path / session / "slave" / "slave.json").read_text())
        alone = run_inproc(load_config(None, overrides)).slave.inbox
        assert slave["inbox"]["rejected"] == {}  # nothing foreign arrived
        assert slave["inbox"]["arrived"] == alone.arrived


@pytest.mark.host_timing
def test_realtime_run_paces_at_1_kHz_and_reports_timing(procs: Processes, tmp_path: Path) -> None:
    run_three(procs, tmp_path, free_port(), clock="realtime", config_args=("--duration", "1.0"))
    for role in ("master", "slave"):
        site = json.loads((tmp_path / role / f"{role}.json").read_text())
        timing = site["timing"]
        assert site["ticks"] == 1000 and site["completed"]
        assert timing["ticks"] == 1000
        host_assert(
            timing["period_jitter_us"]["p50"] < 1000, f"jitter {timing['period_jitter_us']}"
        )
        # the tick times on disk, an independent record: the deadlines 1 ms apart, no tick
        # starts before its deadline, and 1000 ticks span about a second of wall time:
        # neither a free-running loop (far less) nor a 100 Hz one (ten times more). Tick 0
        # itself may start late (1.4 ms seen on a slow VM), which shortens the span
        ticks = pq.read_table(tmp_path / role / f"{role}_timing.parquet")
        start = ticks.column("start_ns").to_numpy()
        deadline = ticks.column("deadline_ns").to_numpy()
        assert np.all(np.diff(deadline) == 1_000_000)
        assert np.all(start >= deadline)
        span_s = (start[-1] - start[0]) * 1e-9
        host_assert(0.99 <= span_s <= 1.2, f"1000 ticks in {span_s} s")
        missed = ticks.column("end_ns").to_numpy() > ticks.column("deadline_ns").to_numpy() + 1e6
        assert timing["deadline_misses"] == int(missed.sum())
    # the master's samples flow: the first within the first half of the run (101 ms after
    # tick 0 seen on a slow VM), then a new one in most ticks (a link that stopped after its
    # first samples would give a handful)
    slave_seq = site_table(tmp_path, "slave")["master_seq"]
    got = np.flatnonzero(slave_seq >= 0)
    host_assert(got.size and got[0] < 500, f"first master sample at tick {got[:1]}")
    seq = slave_seq[got[0] :]
    samples = np.unique(seq).size
    host_assert(samples > 0.5 * seq.size, f"{samples} samples in {seq.size}")


def test_direct_lockstep_without_relay_is_bit_identical(procs: Processes, tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    slave = procs.start(
        "slave",
        "slave_site",
        "-l",
        endpoint,
        "--direct",
        *common_args("d", tmp_path, "slave"),
        "--duration",
        "1",
        "--log-level",
        "INFO",
    )
    slave.wait_ready()
    master = procs.start(
        "master",
        "master_site",
        "-e",
        endpoint,
        "--direct",
        *common_args("d", tmp_path, "master"),
        "--duration",
        "1",
        "--log-level",
        "INFO",
    )
    assert master.wait(60) == 0, master.output
    assert slave.wait(60) == 0, slave.output
    # a program started by hand says where it ended and where its outputs are
    for p, role in ((master, "master"), (slave, "slave")):
        assert f"{role}: done, 1000 ticks (completed); outputs in {tmp_path / role}/" in p.output
    assert_same_as_inproc(tmp_path, ["run.duration_s=1.0"])


def test_both_sites_refuse_a_run_of_another_length(procs: Processes, tmp_path: Path) -> None:
    # two hosts with different config files: the master runs 1 s, the slave 2 s; neither
    # ticks (the master used to run alone and end "completed", exit 0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["--direct", "--rt-priority", "0"]
    slave = procs.start("slave", "slave_site", "-l", endpoint, *args, "--duration", "2",
                        *common_args("len", tmp_path, "slave", "realtime"))  # fmt: skip
    slave.wait_ready()
    master = procs.start("master", "master_site", "-e", endpoint, *args, "--duration", "1",
                         *common_args("len", tmp_path, "master", "realtime"))  # fmt: skip
    assert slave.wait(60) == 2, slave.output
    assert master.wait(60) == 2, master.output
    assert "the master runs 1000 ticks of 1 ms, this slave 2000 ticks of 1 ms" in slave.output
    assert "the slave runs 2000 ticks of 1 ms, this master 1000 ticks of 1 ms" in master.output
    for p, role in ((master, "master"), (slave, "slave")):
        assert "the same config file" in p.output
        assert not (tmp_path / role / f"{role}.parquet").exists()  # it never ticked


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["netem", "--m2s", "delay fast"], "delay"),
        (["master_site", "--set", "master.gama=1"], "unknown config key 'master.gama'"),
        (["slave_site", "--session", "a/b"], "session name"),
        (["netem", "-l", "tcp/127.0.0.1:notaport"], "cannot open a Zenoh session"),
    ],
    ids=["bad-netem-spec", "bad-config-key", "bad-session", "bad-endpoint"],
)
def test_bad_process_input_is_one_clear_line(args: list[str], message: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", *args, "--peer-timeout", "1"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2, out.stderr
    assert message in out.stderr
    assert "Traceback" not in out.stderr


def test_process_waits_for_its_peers_then_gives_up_clearly(tmp_path: Path) -> None:
    start = time.monotonic()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "master_site",
            "-l",
            f"tcp/127.0.0.1:{free_port()}",
            "--direct",
            "--peer-timeout",
            "1.5",
            "--clock",
            "lockstep",
        ],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2
    assert "waiting for its peers" in out.stderr
    assert time.monotonic() - start < 20


@pytest.mark.parametrize("mode", ["wave", "tdpa"])
def test_a_sweep_row_gives_the_same_metrics_in_process_and_over_zenoh(
    tmp_path: Path, mode: str
) -> None:
    """One bilateral condition with delay and loss, once in-process and once as three
    processes in lockstep: every metric of the row agrees, except the wall time (tdpa: the
    energy reports travel in the states, so this also checks their encoding)."""
    from telerehab.sweep import parse_sweep, run_condition_inproc, run_condition_zenoh

    spec = parse_sweep(
        '[sweep]\nbase = { "run.duration_s" = 1.0, "safety.enabled" = false }\n'
        f'[[sweep.runs]]\n"bilateral.mode" = "{mode}"\n"network.delay_ms" = 30\n'
        '"network.loss_percent" = 10\nseed = 4\n'
    )
    cond = spec.conditions[0]
    inproc = run_condition_inproc(spec.base, cond)
    zenoh = run_condition_zenoh(spec.base, cond, tmp_path)
    inproc.pop("wall_s")
    zenoh.pop("wall_s")
    assert zenoh == inproc


@pytest.mark.parametrize("slave_mode", ["task", "joint"])
def test_reproduce_over_zenoh_gives_the_metrics_of_inproc(tmp_path: Path, slave_mode: str) -> None:
    """The acceptance check of the main job, on a short run: `telerehab reproduce` (three
    processes, lockstep) and `--transport inproc` write the same metrics and traces, with the
    task-space slave and with the joint-space one."""
    outs = {}
    for transport in ("zenoh", "inproc"):
        out = tmp_path / transport
        done = subprocess.run(
            [sys.executable, "-m", "telerehab.cli", "reproduce", "--transport", transport,
             "--duration", "2", "--no-figures", "--no-ablation", "--rerun", "off",
             "--set", f"slave.mode={slave_mode}", "--out", str(out)],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        outs[transport] = json.loads((out / "metrics.json").read_text())
    for section in ("master", "slave", "network", "coupling", "config"):
        assert outs["zenoh"][section] == outs["inproc"][section], section
    assert outs["zenoh"]["run"]["transport"] == "zenoh"
    a = pq.read_table(tmp_path / "zenoh" / "traces.parquet")
    b = pq.read_table(tmp_path / "inproc" / "traces.parquet")
    # NaN-aware (Table.equals is not): a task-space slave's joint columns are NaN
    assert a.schema == b.schema
    for name in a.column_names:
        x, y = a.column(name).to_numpy(), b.column(name).to_numpy()
        assert np.array_equal(x, y, equal_nan=True), name
