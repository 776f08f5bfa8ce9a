"""Timed waits on a main thread end after a signal whose handler runs past their deadline.

CPython 3.11's `queue.SimpleQueue.get(timeout=...)` then waits forever (it recomputes a
negative timeout, which means "block"): a viewer bridge SIGTERMed by `telerehab run` after
the sites had left hung that way, and so would a site SIGTERMed while it waits for the
start. Each wait runs in a child process (a hang there cannot be interrupted from Python);
a SIGUSR1 arrives 20 ms into a 50-100 ms wait, and its handler spins for 150 ms.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

PRELUDE = textwrap.dedent(
    """
    import os, signal, threading, time

    def slow_handler(signum, frame):
        end = time.monotonic() + 0.15
        while time.monotonic() < end:
            pass

    signal.signal(signal.SIGUSR1, slow_handler)

    def poke():
        time.sleep(0.02)  # into the wait below
        os.kill(os.getpid(), signal.SIGUSR1)

    threading.Thread(target=poke, daemon=True).start()
    """
)

BRIDGE = textwrap.dedent(
    """
    from common.config import Config
    from telerehab.viz.bridge import Bridge
    from telerehab.viz.spec import parse_rerun_spec
    from telerehab_runtime.transport import ZenohOptions

    bridge = Bridge(
        Config(), parse_rerun_spec("save=/tmp/unused.rrd"), session="s",
        zenoh_opts=ZenohOptions(mode="client", connect=("tcp/127.0.0.1:1",)), run_id="r",
    )
    """
)

SITE = textwrap.dedent(
    """
    from common.config import Config
    from slave_site.core import SlaveCore
    from common.errors import TransportError
    from telerehab_runtime.site import Site, SiteOptions

    site = Site(Config(), SiteOptions(peer_timeout_s=0.3), SlaveCore)
    """
)

CASES = {
    # the bridge's loop: one drain of an empty queue, then it looks at its stop flag
    "bridge drain": (BRIDGE, PRELUDE + "bridge._drain(timeout_s=0.05)\nprint('returned')"),
    # the follower's wait for the start: it gives up after its peer timeout
    "site start wait": (
        SITE,
        PRELUDE
        + "try:\n    site._wait_start(None, 10)\nexcept TransportError:\n    print('returned')",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_wait_ends_after_a_signal_handler_that_outlasts_its_deadline(case: str) -> None:
    setup, wait = CASES[case]
    try:
        done = subprocess.run(
            [sys.executable, "-c", setup + wait], capture_output=True, text=True, timeout=20
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"{case}: still waiting 20 s after a signal that interrupted its wait")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "returned"
