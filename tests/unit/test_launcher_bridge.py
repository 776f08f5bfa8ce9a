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


def test_a_bridge_deaf_to_sigterm_is_killed_and_the_run_ends(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(launcher, "BRIDGE_GRACE_S", 0.1)
    monkeypatch.setattr(launcher, "BRIDGE_STOP_S", 0.5)
    run = Launch(Config(), LaunchOptions(out_dir=tmp_path, show_status=False))
    bridge = _proc(VIZ, DEAF, tmp_path / "viz.log")
    run.procs = {"master": _proc("master", "pass", tmp_path / "m.log"), VIZ: bridge}
    try:
        assert bridge.popen.stdout is not None
        assert bridge.popen.stdout.readline().strip() == "deaf"
        codes: dict[str, int] = {}
        waiter = threading.Thread(target=lambda: codes.update(run.wait()), daemon=True)
        waiter.start()
        waiter.join(20)
        assert not waiter.is_alive(), "the launcher still waits for a bridge deaf to SIGTERM"
        assert codes == {"master": 0, VIZ: -signal.SIGKILL}
    finally:
        for p in run.procs.values():
            p.popen.kill()
            p.popen.wait()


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
