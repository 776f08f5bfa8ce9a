"""Shared pytest fixtures and hooks: a default config; Ctrl-C reaches the children the tests
start; the host watched beside the realtime timing tests (`host_timing`)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from common.config import Config
from tests.host_probe import BASELINE_S, HostTimingError, host_excuse

# (another probe script: the tests of these hooks)
PROBE = Path(os.environ.get("TELEREHAB_HOST_PROBE") or Path(__file__).with_name("host_probe.py"))
# the probe's reports around a test: alone before it, beside it
PROBE_KEY = pytest.StashKey[tuple[dict[str, Any], dict[str, Any]]]()


def pytest_configure(config: pytest.Config) -> None:
    """A shell without job control starts a background command (`pytest &`) with SIGINT
    ignored, and every child it starts inherits that: the tests that end a process with
    Ctrl-C then see it run on. With a handler here, exec gives the children SIGINT's default
    back (Python's KeyboardInterrupt)."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Iterator[None]:
    """Around a `host_timing` test, the host probe (tests/host_probe.py): BASELINE_S alone
    first, then beside the test for its duration."""
    if item.get_closest_marker("host_timing") is None:
        yield
        return
    probe = subprocess.Popen([sys.executable, str(PROBE)], stdout=subprocess.PIPE, text=True)
    assert probe.stdout is not None
    alone = None
    if probe.stdout.readline().startswith("probe-ready"):
        time.sleep(BASELINE_S)  # the window the probe measures alone, not a synchronisation
        probe.send_signal(signal.SIGUSR1)
        alone = json.loads(probe.stdout.readline())
    try:
        yield
    finally:
        probe.send_signal(signal.SIGTERM)
        try:
            out, _ = probe.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            probe.kill()
            out, _ = probe.communicate()
        lines = out.strip().splitlines()
        if alone is not None and lines:
            item.stash[PROBE_KEY] = (alone, json.loads(lines[-1]))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """A `host_timing` test whose timing assertion (`host_assert`) failed while the host
    stalled its probe: a skip that says what the probe saw and what failed."""
    outcome = yield
    report = outcome.get_result()
    if call.when != "call" or not report.failed or call.excinfo is None:
        return
    if not call.excinfo.errisinstance(HostTimingError):
        return  # a safety, count or exit-code failure stands whatever the host did
    excuse = host_excuse(*item.stash.get(PROBE_KEY, (None, None)))
    if excuse is None:
        return
    first = str(call.excinfo.value).strip().splitlines()
    path, line, _ = item.location
    report.outcome = "skipped"
    report.longrepr = (
        str(path), (line or 0) + 1,
        f"Skipped: {excuse}; the failure: {first[0][:200] if first else call.excinfo.typename}",
    )  # fmt: skip


@pytest.fixture
def default_config() -> Config:
    return Config()
