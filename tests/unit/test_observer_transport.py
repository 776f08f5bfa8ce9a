"""The processes off the control path join a session as observers (ZenohOptions.observer):
never on the low-latency transport, whose router waits on a full socket (the integration
test `test_a_stopped_watcher_does_not_hold_up_the_sessions_traffic` shows what for)."""

from __future__ import annotations

import argparse
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

import telerehab_runtime.transport as transport
from telerehab.cli import _zenoh_client, build_parser
from telerehab.launcher import _status_watch
from telerehab.viz.bridge import bridge_from_args
from telerehab_runtime.transport import ZenohOptions

ENDPOINT = "tcp/127.0.0.1:7447"


class _Opened(Exception):
    """Raised by the stand-in for open_session once it has seen the options."""


@pytest.fixture
def opened(monkeypatch: pytest.MonkeyPatch) -> list[ZenohOptions]:
    """The options every open_session call got (the call then raises _Opened)."""
    seen: list[ZenohOptions] = []

    def fake_open(opts: ZenohOptions) -> Any:
        seen.append(opts)
        raise _Opened

    monkeypatch.setattr(transport, "open_session", fake_open)
    return seen


def test_observer_options_are_a_client_of_the_queued_transport() -> None:
    opts = ZenohOptions.observer(connect=(ENDPOINT,))
    assert (opts.mode, opts.connect, opts.low_latency) == ("client", (ENDPOINT,), False)
    assert ZenohOptions.observer(mode="peer", listen=(ENDPOINT,)).mode == "peer"
    with pytest.raises(TypeError):
        ZenohOptions.observer(low_latency=True)  # type: ignore[call-arg]
    # the sites and the relay keep the low-latency transport
    assert ZenohOptions().low_latency


def test_the_viewer_bridge_joins_as_an_observer(tmp_path: Path) -> None:
    args = build_parser().parse_args(
        ["viz", "-e", ENDPOINT, f"--rerun=save={tmp_path / 'run.rrd'}"]
    )
    bridge = bridge_from_args(args).__self__  # type: ignore[attr-defined]
    assert bridge.zenoh_opts.low_latency is False
    assert bridge.zenoh_opts.connect == (ENDPOINT,)


def test_netem_commands_join_as_observers(opened: list[ZenohOptions]) -> None:
    with pytest.raises(_Opened):
        _zenoh_client(argparse.Namespace(connect=[ENDPOINT], timeout=3.0))
    assert [o.low_latency for o in opened] == [False]
    assert opened[0].connect_timeout_s == 3.0


def test_the_launchers_status_table_joins_as_an_observer(opened: list[ZenohOptions]) -> None:
    launch = SimpleNamespace(opts=SimpleNamespace(session="default"), endpoint=ENDPOINT)
    with pytest.raises(_Opened):
        _status_watch(launch, threading.Event())  # type: ignore[arg-type]
    assert [(o.connect, o.low_latency) for o in opened] == [((ENDPOINT,), False)]
