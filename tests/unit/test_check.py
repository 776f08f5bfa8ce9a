"""`telerehab check`: the verdicts from measurements, the measurements themselves, the
command; and the warning a realtime run ends with when its loops missed their deadlines."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from telerehab.check import (
    MARGINAL,
    NO,
    OK,
    bare_loop,
    fifo_error,
    judge_cpus,
    judge_engine,
    judge_fifo,
    judge_loop,
    judge_wakeup,
    overall,
)
from telerehab.cli import timing_warning
from telerehab_runtime.realtime import missed_deadlines_warning

ROOT = os.geteuid() == 0


def loop_summary(ticks: int, misses: int, late_p99_us: float = 9.0) -> dict:
    return {
        "ticks": ticks,
        "deadline_misses": misses,
        "deadline_miss_rate": misses / ticks,
        "period_jitter_us": {"p50": 1.0, "p99": 998.0, "max": 3700.0},
        "wake_lateness_us": {"p50": 1.0, "p99": late_p99_us, "max": 13_700.0},
    }


@pytest.mark.parametrize(
    ("us", "verdict"),
    # the quiet VM, the thirteenth session's, the slow VM of the eighth and ninth sessions,
    # the 4.5x slower one
    [(42.5, OK), (60.0, OK), (60.1, MARGINAL), (80.0, MARGINAL), (107.0, MARGINAL),
     (160.0, MARGINAL), (193.0, NO)],
)  # fmt: skip
def test_engine_speed_verdicts(us: float, verdict: str) -> None:
    f = judge_engine(us)
    assert f.verdict == verdict
    assert f"{us:.0f} µs per tick" in f.measured
    assert (f.advice == "") == (verdict == OK)


@pytest.mark.parametrize(
    ("misses", "verdict"), [(0, OK), (3, OK), (4, MARGINAL), (30, MARGINAL), (31, NO), (105, NO)]
)
def test_bare_loop_verdicts(misses: int, verdict: str) -> None:
    f = judge_loop(loop_summary(3000, misses, 990.0), fifo=True)
    assert f.verdict == verdict
    assert f.measured.startswith(f"3000 ticks in SCHED_FIFO: {misses} missed ")
    assert f"({100 * misses / 3000:.2f} %)" in f.measured
    # the wake-up lateness misses are made of, in µs below 10 ms (a 990 µs p99 is no "1.0 ms")
    assert "late by 990 µs at p99, 13.7 ms at worst" in f.measured


def test_a_loop_without_sched_fifo_points_at_the_refusal() -> None:
    f = judge_loop(loop_summary(3000, 60), fifo=False)
    assert f.measured.startswith("3000 ticks: 60 missed")
    assert "ran without SCHED_FIFO: see above" in f.advice
    assert "see above" not in judge_loop(loop_summary(3000, 60), fifo=True).advice


def test_permission_verdicts_say_what_to_do() -> None:
    assert judge_fifo(10, None).verdict == OK
    refused = judge_fifo(10, "Operation not permitted")
    assert refused.verdict == MARGINAL and "CAP_SYS_NICE" in refused.advice
    assert "Operation not permitted" in refused.measured
    assert judge_fifo(0, None).verdict == MARGINAL  # the normal scheduler, asked for
    assert judge_wakeup(True).verdict == OK and judge_wakeup(None).verdict == OK
    assert judge_wakeup(False).verdict == MARGINAL
    assert judge_cpus(2, 2).verdict == OK and judge_cpus(4, 8).measured == "4 usable of 8"
    assert judge_cpus(1, 8).verdict == MARGINAL and "two hosts" in judge_cpus(1, 8).advice


def test_overall_is_the_worst_finding() -> None:
    ok, marginal, no = judge_cpus(2, 2), judge_cpus(1, 1), judge_engine(500.0)
    assert overall([ok, ok]) == OK
    assert overall([ok, marginal, ok]) == MARGINAL
    assert overall([no, marginal, ok]) == NO
    assert overall([]) == OK


@pytest.mark.skipif(not ROOT, reason="SCHED_FIFO needs root or CAP_SYS_NICE")
def test_fifo_probe_tells_permitted_from_refused() -> None:
    assert fifo_error(10) is None
    # the kernel refuses a priority out of 1-99 whoever asks: the probe must say so
    assert fifo_error(200)
    assert fifo_error(0) is None  # not asked
    # the probe ran on a thread of its own: this one is still under the normal scheduler
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_bare_loop_runs_its_ticks_under_the_normal_scheduler() -> None:
    summary, fifo, awake = bare_loop(0.2, rt_priority=0)
    assert summary["ticks"] == 200
    assert fifo is False and awake is None
    assert summary["deadline_miss_rate"] is not None


@pytest.mark.skipif(not ROOT, reason="SCHED_FIFO and /dev/cpu_dma_latency need root")
def test_bare_loop_runs_as_a_site_does_where_permitted() -> None:
    summary, fifo, awake = bare_loop(0.1, rt_priority=10)
    assert summary["ticks"] == 100 and fifo is True
    assert awake is os.path.exists("/dev/cpu_dma_latency")
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_check_command_reports_every_finding_as_json() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "check", "--seconds", "1", "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode in (0, 1), done.stderr
    report = json.loads(done.stdout)
    names = [f["name"] for f in report["findings"]]
    assert names == ["CPUs", "realtime scheduling", "CPU wake-up latency", "CPU speed",
                     "1 kHz loop"]  # fmt: skip
    assert report["loop"]["ticks"] == 1000 and report["seconds"] == 1.0
    assert report["cpus"]["usable"] == len(os.sched_getaffinity(0))
    assert report["engine_us_per_tick"] > 1.0
    # the exit code follows the verdict, the verdict the worst finding
    rank = {OK: 0, MARGINAL: 1, NO: 2}
    assert report["verdict"] == max((f["verdict"] for f in report["findings"]), key=rank.get)
    assert done.returncode == (1 if report["verdict"] == NO else 0)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seconds", "0.5"], "--seconds must be 1 or more (got 0.5)"),
        (["--rt-priority", "100"], "must be 0 (off) or a SCHED_FIFO priority 1-99, not 100"),
        (["--rt-priority", "-3"], "must be 0 (off) or a SCHED_FIFO priority 1-99, not -3"),
    ],
)
def test_check_refuses_what_it_cannot_judge(args: list[str], message: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "check", *args],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    assert message in done.stderr


def test_run_and_the_sites_refuse_a_priority_out_of_range() -> None:
    for cmd in (["telerehab.cli", "run"], ["master_site"]):
        done = subprocess.run(
            [sys.executable, "-m", *cmd, "--rt-priority", "100"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert done.returncode == 2, cmd
        assert "SCHED_FIFO priority 1-99, not 100" in done.stderr, cmd


def test_missed_deadlines_warning_only_past_its_rate() -> None:
    assert missed_deadlines_warning(None, {}) == ""  # lockstep: no deadlines
    assert missed_deadlines_warning(0.0009, {"master": 150.0}) == ""
    assert missed_deadlines_warning(0.01, {"master": 150.0}) == ""
    line = missed_deadlines_warning(0.19, {"master": 731.2, "slave": 1455.6})
    assert line.startswith("warning: the worse control loop missed 19.00 % of its deadlines")
    assert "master 731 µs, slave 1456 µs" in line and "telerehab check" in line


def test_a_run_ends_with_the_warning_from_its_merged_timing() -> None:
    # the shape of a merged metrics.json's timing (telerehab run, a slow VM)
    timing = {
        "wall_s": 10.8,
        "deadline_miss_rate": 0.19,
        "control_work_us": {
            "master": {"p50": 139.0, "p99": 731.2, "max": 4105.3},
            "slave": {"p50": 164.0, "p99": 1455.6, "max": 8693.4},
        },
    }
    assert "(work per tick p99: master 731 µs, slave 1456 µs)" in timing_warning(timing)
    assert timing_warning({**timing, "deadline_miss_rate": 0.0004}) == ""
    assert timing_warning({"wall_s": 3.0}) == ""  # lockstep
