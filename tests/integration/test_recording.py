"""One Rerun recording for the three processes, complete after a normal end and after a
SIGTERM; and a clean shutdown that leaves every output readable."""

from __future__ import annotations

import collections
import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from common.protocol import SAFETY_STATES
from telerehab.replay import describe, replay_run
from telerehab.viz.logger import entity_paths
from telerehab_runtime.tracefile import read_trace

# multiprocess runs of a few seconds each
pytestmark = [pytest.mark.integration, pytest.mark.slow]


def counts(path: Path) -> collections.Counter[str]:
    c: collections.Counter[str] = collections.Counter()
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            c[chunk.entity_path.lstrip("/")] += chunk.num_rows
    return c


def test_a_lockstep_run_leaves_one_complete_recording(tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "run", "--clock", "lockstep", "--duration", "1",
         "--quiet", "--no-figures", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    rrd = out / "run.rrd"
    assert rrd.exists() and (out / "run.rbl").exists()
    assert not list(out.glob("run.*.rrd"))  # the parts were merged away
    [recording] = RrdReader(rrd).recordings()
    assert recording.application_id == "telerehab"
    c = counts(rrd)
    for source in ("master", "slave"):
        for entity in entity_paths(source):
            assert c[entity.lstrip("/")] == 1000, entity
    assert c["network/m2s/latency_ms"] == 10  # the relay, every 100 ticks
    assert c["arm/master/links"] > 0 and c["arm/slave/force"] > 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["run"]["recording"] == str(rrd)


def interrupted_run(
    out: Path, args: list[str], ready: Callable[[subprocess.Popen[str]], None], signum: int
) -> tuple[int, str]:
    """`telerehab run --duration 30 --quiet --no-figures ARGS --out OUT`, sent `signum` once
    `ready(proc)` returns; its exit code and output."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "telerehab.cli", "run", "--duration", "30", "--quiet",
         "--no-figures", *args, "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        ready(proc)
        proc.send_signal(signum)
        output, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, output


def test_sigterm_ends_the_run_cleanly_with_every_output_readable(tmp_path: Path) -> None:
    out = tmp_path / "run"

    def running(proc: subprocess.Popen[str]) -> None:
        # the slave's trace stream has rows on disk
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            stream = out / "slave" / "slave.arrows"
            if stream.exists() and stream.stat().st_size > 100_000:
                return
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            time.sleep(0.05)

    returncode, output = interrupted_run(out, ["--clock", "realtime"], running, signal.SIGTERM)
    assert returncode == 130, output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["run"]["interrupted"]
    assert pq.read_table(out / "traces.parquet").num_rows > 500
    slave = json.loads((out / "slave" / "slave.json").read_text())
    trace = read_trace(out / "slave" / "slave")
    assert trace.num_rows == slave["ticks"]
    states = trace.column("safety").to_numpy()
    assert SAFETY_STATES[int(states[-1])] == "STOPPED"  # held, ramped down, braked
    assert "HOLD" in {SAFETY_STATES[int(s)] for s in states[-300:]}
    # the merged traces keep the slave's wind-down after the master had stopped
    merged = pq.read_table(out / "traces.parquet")
    master_ticks = json.loads((out / "master" / "master.json").read_text())["ticks"]
    assert merged.num_rows == max(slave["ticks"], master_ticks)
    assert SAFETY_STATES[int(merged.column("slave.safety").to_numpy()[-1])] == "STOPPED"
    # the sites were the pure cores fed their arrivals, the stop request and wind-down too
    replay = replay_run(out, ideal=False)
    assert replay.identical, describe(replay)
    # the bridge's log is plain text, without Rerun's warning about the footer left out
    viz_log = (out / "viz.log").read_text()
    assert "\x1b[" not in viz_log and "write_footer" not in viz_log, viz_log
    c = counts(out / "run.rrd")
    for role in ("master", "slave"):
        report = json.loads((out / role / f"{role}.json").read_text())
        assert report["telemetry"]["synced"], report["telemetry"]  # the bridge holds it all
        assert c[f"{role}/position/{'joint1' if role == 'master' else 'x'}"] == report["ticks"]


def test_ctrl_c_during_the_start_up_ends_with_one_line(tmp_path: Path) -> None:
    """Ctrl-C before the sites tick (ready, waiting for tick 0): exit 130 and one line, no
    traceback (it was a KeyError, exit 1: no traces to merge)."""

    def ready(proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        # printed once the three programs are ready, ~100 ms before the master's tick 0
        for line in proc.stdout:
            if line.startswith("session "):
                return

    returncode, output = interrupted_run(tmp_path / "run", ["--rerun", "off"], ready, signal.SIGINT)
    assert returncode == 130, output
    assert "Traceback" not in output, output
    # the sites had not ticked yet, as a rule; where the signal comes after tick 0 (a slow
    # host), the run ends as any interrupted run does
    assert (
        "interrupted before the sites began: no results" in output
        or "interrupted: the processes were stopped cleanly" in output
    ), output
