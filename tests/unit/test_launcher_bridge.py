"""`telerehab run` ends even when its viewer bridge does not: SIGTERM, then SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from common.config import Config
from telerehab import launcher
from telerehab.launcher import VIZ, Launch, LaunchOptions, Proc

# a bridge that ignores SIGTERM (as one stuck in a wait would), ready once it does
DEAF = (
    "import signal, sys, time\n"
    "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    "print('deaf', flush=True)\n"
    "time.sleep(120)\n"
)


def _proc(role: str, code: str, log: Path) -> Proc:
    popen = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True
    )  # the test reads its one line
    return Proc(role, popen, log)


def _wait_with(run: Launch, bridge_code: str, tmp_path: Path, limit_s: float) -> dict[str, int]:
    """The exit codes `run.wait()` gives with a master that has ended and this bridge (which
    prints "deaf" once it ignores SIGTERM); fails if it still waits after `limit_s`."""
    bridge = _proc(VIZ, bridge_code, tmp_path / "viz.log")
    run.procs = {"master": _proc("master", "pass", tmp_path / "m.log"), VIZ: bridge}
    try:
        assert bridge.popen.stdout is not None
        assert bridge.popen.stdout.readline().strip() == "deaf"
        codes: dict[str, int] = {}
        waiter = threading.Thread(target=lambda: codes.update(run.wait()), daemon=True)
        waiter.start()
        waiter.join(limit_s)
        assert not waiter.is_alive(), "the launcher still waits for a bridge that hangs"
        return codes
    finally:
        for p in run.procs.values():
            p.popen.kill()
            p.popen.wait()


def test_a_bridge_deaf_to_sigterm_is_killed_and_the_run_ends(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(launcher, "BRIDGE_GRACE_S", 0.1)
    monkeypatch.setattr(launcher, "BRIDGE_STOP_S", 0.5)
    run = Launch(Config(), LaunchOptions(out_dir=tmp_path, show_status=False))
    assert _wait_with(run, DEAF, tmp_path, 20) == {"master": 0, VIZ: -signal.SIGKILL}


def test_a_bridge_whose_recording_still_grows_is_given_the_time_it_needs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Deaf to SIGTERM, it appends to the recording for 3 s, three times the stop limit, then
    hangs: the launcher waits as long as the file grows, and kills it once it does not."""
    monkeypatch.setattr(launcher, "BRIDGE_GRACE_S", 0.1)
    monkeypatch.setattr(launcher, "BRIDGE_STOP_S", 1.0)
    run = Launch(Config(), LaunchOptions(out_dir=tmp_path, show_status=False))
    assert run.rerun.path == tmp_path / "run.rrd"
    slow = DEAF.replace(
        "time.sleep(120)\n",
        f"for i in range(30):\n"
        f"    open({str(run.rerun.path)!r}, 'a').write('x')\n"
        f"    time.sleep(0.1)\n"
        "time.sleep(120)\n",
    )
    assert _wait_with(run, slow, tmp_path, 30) == {"master": 0, VIZ: -signal.SIGKILL}
    assert run.rerun.path.read_text() == "x" * 30  # it was let write all it had


def test_the_bridge_logs_plain_text_unless_told_otherwise(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.delenv("RUST_LOG", raising=False)
    launch = Launch(Config(), LaunchOptions(out_dir=tmp_path))
    env = launch.child_env(VIZ)
    assert env["NO_COLOR"] == "1" and env["RUST_LOG"] == launcher.RERUN_LOG_FILTER
    assert "RUST_LOG" not in launch.child_env("master")
    monkeypatch.setenv("RUST_LOG", "debug")  # the user's choice wins
    assert launch.child_env(VIZ)["RUST_LOG"] == "debug"
