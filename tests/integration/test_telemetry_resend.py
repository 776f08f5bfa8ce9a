"""A leaving site's telemetry sync over real Zenoh: the viewer bridge's queryable says what it
lacks, and the site puts again the batches lost on the way (telemetry goes with DROP
congestion control; a bridge short of CPU loses the big final batch at the router)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import zenoh

from common.config import Config
from common.protocol import Keys, Telemetry, decode
from telerehab.viz.bridge import Bridge
from telerehab.viz.spec import parse_rerun_spec
from telerehab_runtime import site as site_mod
from telerehab_runtime.site import _Chores
from telerehab_runtime.transport import ZenohOptions, open_session, wait_matching
from tests.support import free_port

pytestmark = pytest.mark.integration

SESSION = "sync"
COLUMNS = ("t_s", "x_m")


class LossyBridge:
    """The real bridge's receiving side (its subscriber callback and sync queryable) behind a
    link that loses the first `drop` arrivals of the final batch."""

    def __init__(self, session: zenoh.Session, drop: int) -> None:
        self.bridge = Bridge(
            Config(),
            parse_rerun_spec("save=/nonexistent.rrd"),
            session=SESSION,
            zenoh_opts=ZenohOptions(mode="peer"),
            run_id="r",
        )
        self.drop = drop
        self.lost = 0
        self._lock = threading.Lock()
        keys = Keys(SESSION)
        session.declare_subscriber(keys.telemetry("*"), self._on_sample)
        session.declare_queryable(keys.telemetry_sync, self.bridge._on_sync)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        batch = decode(sample.payload.to_bytes(), Telemetry)
        with self._lock:
            if batch.final and self.lost < self.drop:
                self.lost += 1
                return
        self.bridge._on_sample(sample)

    def seqs(self) -> list[int]:
        """The seqs of the batches queued for logging, in arrival order."""
        out = []
        while not self.bridge._queue.empty():
            out.append(self.bridge._queue.get_nowait().seq)
        return out


def fake_site() -> Any:
    """What _Chores reads of a site and its core, for sending telemetry and syncing."""
    core = SimpleNamespace(
        trace=SimpleNamespace(columns=COLUMNS),
        boot_ns=42,
        events_since=lambda cursor: ([], cursor),
    )
    return SimpleNamespace(
        core=core, role="slave", keys=Keys(SESSION), opts=SimpleNamespace(status_every=10**9)
    )


@pytest.fixture
def link() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge_side = open_session(ZenohOptions(mode="peer", listen=(endpoint,)))
    site_side = open_session(ZenohOptions(mode="peer", connect=(endpoint,)))
    try:
        yield bridge_side, site_side
    finally:
        site_side.close()
        bridge_side.close()


def send(chores: _Chores, n: int) -> None:
    """n passes of 10 rows, the last one final (the wind-down's 200 rows: two batches, the
    second final)."""
    for i in range(n):
        final = i == n - 1
        rows = np.zeros((200 if final else 10, len(COLUMNS)))
        chores._send_telemetry(10 * i, rows, None, final)


def chores_on(session: zenoh.Session) -> _Chores:
    pub = session.declare_publisher(
        Keys(SESSION).telemetry("slave"),
        congestion_control=zenoh.CongestionControl.DROP,
        express=True,
    )
    wait_matching([pub], 10, "telemetry")
    return _Chores(fake_site(), pub, pub)  # type: ignore[arg-type]


def test_the_final_batch_lost_on_the_way_is_put_again(link: Any) -> None:
    bridge_side, site_side = link
    bridge = LossyBridge(bridge_side, drop=1)
    chores = chores_on(site_side)
    send(chores, 6)
    assert chores.sync(site_side, timeout_s=5.0)
    assert (bridge.lost, chores.resent) == (1, 1)
    assert bridge.seqs() == [0, 1, 2, 3, 4, 5, 6]
    assert bridge.bridge.gaps() == {} and not bridge.bridge.duplicates
    assert chores.report() == {"batches": 7, "resent": 1, "synced": True}


def test_a_batch_that_never_arrives_ends_the_sync_unconfirmed(
    link: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(site_mod, "RESEND_AFTER_S", 0.2)
    bridge_side, site_side = link
    bridge = LossyBridge(bridge_side, drop=10**6)
    chores = chores_on(site_side)
    send(chores, 3)
    assert not chores.sync(site_side, timeout_s=2.0)
    # put again after 0.2, 0.4 and 0.8 s more (at 0.2, 0.6 and 1.4 s; the next at 3.0 s):
    # not in a busy loop, and not every 0.2 s (10 puts by 2 s)
    assert chores.resent == 3
    assert bridge.seqs() == [0, 1, 2]
    assert bridge.bridge.gaps() == {}  # the newest it holds is 2: nothing missing below it


def test_a_batch_that_arrives_twice_is_logged_once(link: Any) -> None:
    bridge_side, site_side = link
    bridge = LossyBridge(bridge_side, drop=0)
    chores = chores_on(site_side)
    send(chores, 2)
    assert chores.sync(site_side, timeout_s=5.0)
    chores._flush_backlog()
    for _, payload in chores._sent:  # as if the sync had put them again
        chores.telemetry_pub.put(payload)  # type: ignore[union-attr]
    assert chores.sync(site_side, timeout_s=5.0)
    # the duplicates may still be on the way: wait for them (bounded) by the counter
    deadline = threading.Event()
    for _ in range(200):
        if sum(bridge.bridge.duplicates.values()) == 3:
            break
        deadline.wait(0.01)
    assert bridge.bridge.duplicates == {"slave": 3}
    assert bridge.seqs() == [0, 1, 2]
