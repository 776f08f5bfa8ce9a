"""Our Zenoh sessions, as configured by `telerehab_runtime.transport`, over real loopback."""

from __future__ import annotations

import itertools
import queue
import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh

from telerehab_runtime.transport import ZenohOptions, open_session
from tests.support import Process, free_port

pytestmark = pytest.mark.integration

# over Zenoh's 3 kB threshold for its shared-memory transport, as a telemetry batch is
LARGE = 10_000
# how long puts go on: Zenoh makes its pool lazily, on a thread of its own, and carries the
# puts in it from then on (25 ms after the first put on this VM) [s]
WINDOW_S = 1.5
# where Zenoh's shared-memory segments live (POSIX shared memory: <name>.zenoh files)
SHM_DIR = Path("/dev/shm")


def first_in_shared_memory(**options: bool) -> float | None:
    """Put LARGE bytes between two of our sessions on one host, each put once the one before
    has arrived, for WINDOW_S: when the first arrived in a shared-memory buffer [s after the
    first put] (None: none did)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # Zenoh leaves its pool's segments behind (~18 MB of RAM in a tmpfs): ours are removed
    segments_before = set(SHM_DIR.glob("*.zenoh"))
    a = open_session(ZenohOptions(listen=(endpoint,), **options))
    b = open_session(ZenohOptions(connect=(endpoint,), **options))
    try:
        arrivals: queue.Queue[bool] = queue.Queue()
        b.declare_subscriber(
            "transport_test/large", lambda s: arrivals.put(s.payload.as_shm() is not None)
        )
        pub = a.declare_publisher("transport_test/large")
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching:
            assert time.monotonic() < deadline, "the subscriber never matched"
            time.sleep(0.01)  # a poll of the match, bounded by the deadline
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < WINDOW_S:
            pub.put(bytes(LARGE))
            if arrivals.get(timeout=10):
                return elapsed
        return None
    finally:
        b.close()
        a.close()
        for path in set(SHM_DIR.glob("*.zenoh")) - segments_before:
            path.unlink(missing_ok=True)


def test_large_messages_do_not_travel_in_shared_memory() -> None:
    # the shared-memory pool's first use costs each process 11-18 ms of CPU (transport.py)
    assert first_in_shared_memory() is None


def test_the_shared_memory_probe_sees_zenohs_default() -> None:
    # the check above would pass if as_shm() never saw a pool: with it on, it does
    assert first_in_shared_memory(shared_memory=True) is not None


# a watcher that never reads: it subscribes to the bulk key, says ready, and sleeps
WATCHER = """
import dataclasses, sys, threading
from telerehab_runtime.transport import READY_PREFIX, ZenohOptions, open_session
opts = ZenohOptions.observer(connect=(sys.argv[1],))
if sys.argv[2] == "low-latency":
    opts = dataclasses.replace(opts, low_latency=True)
session = open_session(opts)
session.declare_subscriber("transport_test/bulk", lambda sample: None)
print(READY_PREFIX, "role=watcher", flush=True)
threading.Event().wait()
"""
# per put beside each control sample: below a batch (64 kB), so Zenoh never fragments it
BULK = 32_000
# how long the watcher stays stopped: a few times what fills the sockets to it (~4 MB, 125
# puts of BULK, ~0.2 s here) [s]
STALL_S = 1.5


def control_gap_beside_a_stopped_watcher(transport: str) -> tuple[float, int]:
    """A sender and a receiver of a 1 kHz control key through a router, all three with our
    options; the sender also puts BULK bytes per tick on a key a watcher subscribes to, and
    the watcher is SIGSTOPped for STALL_S. The longest silence of the control key at the
    receiver while it was stopped [s], and the control samples that arrived meanwhile."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohOptions(mode="router", listen=(endpoint,)))
    watcher = Process("watcher", ["-c", WATCHER, endpoint, transport])
    sender = receiver = None
    try:
        sender = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        receiver = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        arrivals: list[float] = []
        receiver.declare_subscriber(
            "transport_test/control", lambda s: arrivals.append(time.monotonic())
        )
        drop = zenoh.CongestionControl.DROP
        control = sender.declare_publisher("transport_test/control", congestion_control=drop)
        bulk = sender.declare_publisher("transport_test/bulk", congestion_control=drop)
        watcher.wait_ready()
        deadline = time.monotonic() + 10
        while not (control.matching_status.matching and bulk.matching_status.matching):
            assert time.monotonic() < deadline, "the receiver or the watcher never matched"
            time.sleep(0.01)  # a poll of the match, bounded by the deadline
        watcher.signal(signal.SIGSTOP)
        stopped = time.monotonic()
        # the sender may block in a put (the router stopped reading): it goes on from here
        resume = threading.Timer(STALL_S, watcher.signal, args=(signal.SIGCONT,))
        resume.start()
        payload = bytes(BULK)
        while (now := time.monotonic()) < stopped + STALL_S:
            control.put(b"c")
            bulk.put(payload)
            time.sleep(max(0.0, 0.001 - (time.monotonic() - now)))
        resume.join()
        during = [t for t in arrivals if stopped <= t <= stopped + STALL_S]
        edges = [stopped, *during, stopped + STALL_S]
        return max(b - a for a, b in itertools.pairwise(edges)), len(during)
    finally:
        watcher.signal(signal.SIGCONT)
        watcher.kill()
        for session in (receiver, sender, router):
            if session is not None:
                session.close()


def test_a_stopped_watcher_does_not_hold_up_the_sessions_traffic() -> None:
    # the bridge, the launcher's status table and `telerehab netem` join with
    # ZenohOptions.observer: a router never waits on their sockets, so the control key
    # through it goes on while one of them stops reading (a low-latency link has no queue:
    # the router's read of the sender's link would wait there, the control samples too)
    gap, arrived = control_gap_beside_a_stopped_watcher("observer")
    assert gap < STALL_S / 3, f"the control key went silent for {gap:.3f} s"
    assert arrived > 0.3 * STALL_S * 1000


def test_a_low_latency_watcher_would_hold_it_up() -> None:
    # the case above, with the watcher on the low-latency transport the sites use: the
    # control key stops once the sockets to the stopped watcher are full
    gap, _ = control_gap_beside_a_stopped_watcher("low-latency")
    assert gap > STALL_S / 2, f"the control key went silent for only {gap:.3f} s"
