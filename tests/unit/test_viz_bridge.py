"""The viewer bridge's blocks: what it logs and when, with a fake logger (no Zenoh, no Rerun)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from common.config import Config
from common.protocol import Telemetry
from netem.relay import NETEM_COLUMNS
from telerehab.viz import bridge as bridge_mod
from telerehab.viz.bridge import Bridge
from telerehab.viz.spec import parse_rerun_spec
from telerehab_runtime.transport import ZenohOptions

MASTER_COLUMNS = ("t_s", "q1_rad")


class FakeLogger:
    def __init__(self) -> None:
        self.rows: list[tuple[str, int, float]] = []  # (source, rows, when)
        self.network: list[tuple[str, int, float]] = []
        self.now = 0.0

    def log_rows(self, source: str, cols: dict[str, Any]) -> None:
        self.rows.append((source, len(cols["t_s"]), self.now))

    def log_network(self, direction: str, t: np.ndarray, *_: Any, **__: Any) -> None:
        self.network.append((direction, len(t), self.now))

    def log_netem_settings(self, *_: Any, **__: Any) -> None:
        pass

    def log_event(self, *_: Any, **__: Any) -> None:
        pass


def _bridge(spec: str, monkeypatch: pytest.MonkeyPatch, clock: list[float]) -> Bridge:
    b = Bridge(
        Config(),
        parse_rerun_spec(spec),
        session="s",
        zenoh_opts=ZenohOptions(mode="client", connect=("tcp/127.0.0.1:1",)),
        run_id="r",
    )
    b.viz = FakeLogger()
    monkeypatch.setattr(bridge_mod.time, "monotonic", lambda: clock[0])
    return b


def _batch(role: str, seq: int, first: int, columns: tuple[str, ...], n: int) -> Telemetry:
    rows = np.zeros((n, len(columns)))
    rows[:, 0] = (first + np.arange(n)) * 1e-3
    return Telemetry(role, 1, seq, first, columns, rows.astype("<f8").tobytes())


@pytest.mark.parametrize(
    ("spec", "block_s"), [("save=/tmp/x.rrd", 1.0), ("spawn", 0.1)], ids=["file", "viewer"]
)
def test_every_sender_is_logged_in_blocks_at_least_once_a_block(
    monkeypatch: pytest.MonkeyPatch, spec: str, block_s: float
) -> None:
    """3 s of a site's 10-row batches and the relay's one row per 100 ms, driven as the
    bridge's loop does: the site's rows go out in blocks of `block_s`, the relay's too,
    although its rows never fill a block and the site's blocks keep coming."""
    clock = [0.0]
    b = _bridge(spec, monkeypatch, clock)
    fake = b.viz
    for k in range(300):  # 10 ms steps
        clock[0] = fake.now = k * 0.01
        b._handle(_batch("master", k, 10 * k, MASTER_COLUMNS, 10))
        if k % 10 == 0:
            b._handle(_batch("netem", k // 10, k, NETEM_COLUMNS, 1))
        b._log_due(clock[0])
    b._log_all()
    sizes = [n for _, n, _ in fake.rows]
    assert sum(sizes) == 3000
    assert max(sizes) == round(block_s * 1000)  # blocks, not 10-row sends
    m2s = [(n, t) for d, n, t in fake.network if d == "m2s"]
    assert sum(n for n, _ in m2s) == 30
    times = [t for _, t in m2s]
    # the relay's rows wait a block at the most, however often the site's blocks go out
    assert max(np.diff([0.0, *times])) <= block_s + 0.02


def test_the_bridge_is_made_nice_from_outside_and_a_gone_one_is_no_error() -> None:
    import os
    import subprocess
    import sys

    from telerehab.viz.spec import VIZ_NICE, be_nice

    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"],
                             stdin=subprocess.PIPE)  # fmt: skip
    try:
        before = os.getpriority(os.PRIO_PROCESS, child.pid)
        be_nice(child.pid)
        assert os.getpriority(os.PRIO_PROCESS, child.pid) == max(before, VIZ_NICE)
    finally:
        child.communicate(b"")
    be_nice(child.pid)  # reaped: no such process any more
