"""Our Zenoh sessions, as configured by `telerehab_runtime.transport`, over real loopback."""

from __future__ import annotations

import queue
import time
from pathlib import Path

import pytest

from telerehab_runtime.transport import ZenohOptions, open_session
from tests.support import free_port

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
