"""The host probe beside the realtime timing tests: when a failure is the host's, and the
hooks that turn only such a failure into a skip (tests/conftest.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.host_probe import host_excuse

pytest_plugins = ["pytester"]

TESTS = Path(__file__).resolve().parents[1]
REPO = TESTS.parent


def report(ticks: int = 10_000, late: int = 0, max_late_ms: float = 0.4, fifo: bool = True):
    return {"fifo": fifo, "ticks": ticks, "late_ticks": late, "stall_count": 1 if late else 0,
            "stalls_ms": [], "max_late_ms": max_late_ms}  # fmt: skip


def test_a_failure_is_the_hosts_only_when_the_probe_stalled_alone_and_beside_it() -> None:
    starved, quiet = report(late=530, max_late_ms=5.5), report(late=50, max_late_ms=4.0)
    assert host_excuse(None, None) is None  # no probe: the failure stands
    assert host_excuse(starved, None) is None and host_excuse(None, starved) is None
    assert host_excuse(report(ticks=0), starved) is None
    assert host_excuse(quiet, quiet) is None  # 0.5 %: a quiet VM's share
    assert host_excuse(report(late=99, max_late_ms=19.9), starved) is None
    # stalled beside the test only: the test's own processes may have done it (RT throttling)
    assert host_excuse(quiet, report(late=5000, max_late_ms=70.0)) is None
    # stalled alone only: the failure is not explained by stalls during the test
    assert host_excuse(starved, quiet) is None
    excuse = host_excuse(starved, report(late=2500, max_late_ms=24.0))
    assert excuse is not None
    assert "alone before the test 5.3 % of 10000 ticks late" in excuse
    assert "beside it 25.0 % of 10000 ticks late" in excuse and "the worst 24.0 ms" in excuse
    long_stall = report(late=25, max_late_ms=24.0)  # 0.25 %, but one 24 ms stall
    assert host_excuse(long_stall, long_stall) is not None
    # under the normal scheduler the test's own realtime processes delay the probe as well
    assert host_excuse(report(late=530, fifo=False), report(late=530, fifo=False)) is None


def test_the_probe_reports_each_window_on_its_signal() -> None:
    probe = subprocess.Popen(
        [sys.executable, str(TESTS / "host_probe.py")], stdout=subprocess.PIPE, text=True
    )
    assert probe.stdout is not None
    assert probe.stdout.readline().strip() == "probe-ready"
    t = time.monotonic()
    while time.monotonic() - t < 0.1:  # busy waits here, not sleeps: this test's clock
        pass
    probe.send_signal(signal.SIGUSR1)
    first = json.loads(probe.stdout.readline())
    # a stall the probe must see in its second window: stopped for 30 ms
    os.kill(probe.pid, signal.SIGSTOP)
    t = time.monotonic()
    while time.monotonic() - t < 0.03:
        pass
    os.kill(probe.pid, signal.SIGCONT)
    while time.monotonic() - t < 0.25:
        pass
    probe.send_signal(signal.SIGTERM)
    out, _ = probe.communicate(timeout=10)
    second = json.loads(out.strip().splitlines()[-1])
    assert first["ticks"] >= 50 and second["ticks"] >= 150
    assert second["max_late_ms"] >= 25.0 and second["stall_count"] >= 1
    assert second["late_ticks"] >= 25  # each tick of the stall counts, as the sites count misses
    assert second["fifo"] is (os.geteuid() == 0)


FAKE_PROBE = """
import json, signal
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1, signal.SIGTERM})
print("probe-ready", flush=True)
for _ in range(2):  # the window alone, then the one beside the test
    signal.sigwait({signal.SIGUSR1, signal.SIGTERM})
    print(json.dumps({REPORT}), flush=True)
"""

INNER = """
import pytest
from tests.host_probe import host_assert

@pytest.mark.host_timing
def test_marked_fails():
    host_assert(1 == 2, "the link gap was 130 ms")

@pytest.mark.host_timing
def test_marked_fails_a_safety_check():
    assert 31.0 <= 30.0, "contact force above the limit"

@pytest.mark.host_timing
def test_marked_passes():
    pass

def test_unmarked_fails():
    assert 1 == 2

@pytest.mark.host_timing
def test_marked_skips():
    pytest.skip("no netns here")
"""


def run_inner(
    pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch, probe_report: dict
) -> pytest.RunResult:
    """INNER under this suite's conftest, with a fake probe that reports `probe_report`."""
    fake = pytester.path / "fake_probe.py"
    fake.write_text(FAKE_PROBE.replace("{REPORT}", repr(probe_report)))
    pytester.makeconftest((TESTS / "conftest.py").read_text())
    pytester.makeini("[pytest]\nmarkers = host_timing: judges realtime timing\n")
    pytester.makepyfile(test_inner=INNER)
    monkeypatch.setenv("TELEREHAB_HOST_PROBE", str(fake))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return pytester.runpytest_subprocess("-ra", "--strict-markers")


def test_a_stalled_host_turns_only_a_marked_timing_failure_into_a_skip(
    pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch
) -> None:
    result = run_inner(pytester, monkeypatch, report(late=700, max_late_ms=70.0))
    result.assert_outcomes(passed=1, failed=2, skipped=2)
    out = result.stdout.str()
    assert "FAILED test_inner.py::test_unmarked_fails" in out
    # a plain assert in a host_timing test (a safety check) stands whatever the host did
    assert "FAILED test_inner.py::test_marked_fails_a_safety_check" in out
    assert "the host stalls a bare 1 kHz loop in SCHED_FIFO: alone before the test" in out
    assert "the failure: the link gap was 130 ms" in out


def test_a_quiet_host_leaves_the_failure_a_failure(
    pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch
) -> None:
    result = run_inner(pytester, monkeypatch, report(late=3, max_late_ms=1.2))
    result.assert_outcomes(passed=1, failed=3, skipped=1)
    assert "FAILED test_inner.py::test_marked_fails" in result.stdout.str()
