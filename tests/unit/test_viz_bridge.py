"""The viewer bridge's blocks: what it logs and when, with a fake logger (no Zenoh, no Rerun)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.config import Config
from common.protocol import Telemetry, encode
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
    assert sizes == [round(block_s * 1000)] * round(3 / block_s)  # whole blocks, not 10-row sends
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


class FakeSample:
    def __init__(self, payload: bytes, key: str = "telerehab/s/telemetry/master") -> None:
        self.payload = self
        self._bytes = payload
        self.key_expr = key

    def to_bytes(self) -> bytes:
        return self._bytes


def test_a_bridge_that_falls_behind_drops_the_oldest_and_counts_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Nobody logs while 130 batches arrive at a queue of 50: it keeps the newest 50, counts
    the 80 dropped per sender, and what it then logs is the run's last rows in order."""
    monkeypatch.setattr(bridge_mod, "MAX_QUEUE", 50)
    clock = [0.0]
    b = _bridge("spawn", monkeypatch, clock)
    for k in range(130):
        role = "master" if k % 2 == 0 else "slave"
        batch = _batch(role, k // 2, 10 * (k // 2), MASTER_COLUMNS, 10)
        b._on_sample(FakeSample(encode(batch)))  # type: ignore[arg-type]
    assert b._queue.qsize() == 50
    assert b.max_queue == 50
    assert b.behind == {"master": 40, "slave": 40}
    assert b.spilled == {}
    logged: dict[str, list[float]] = {"master": [], "slave": []}
    b.viz.log_rows = lambda source, cols: logged[source].extend(cols["t_s"])
    b._drain(timeout_s=0.0)
    b._log_all()
    assert b.rows == {"master": 250, "slave": 250}
    for t in logged.values():  # batches 40-64 of each: ticks 400-649, in order
        assert np.allclose(t, np.arange(400, 650) * 1e-3)
    assert b.gaps() == {}  # they arrived: the sync does not ask for them again


def test_a_bridge_that_saves_and_falls_behind_spills_to_disk_and_logs_every_row_in_order(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The same 130 batches at a queue of 50, saving a recording: the 80 past the queue wait
    in a file beside it, none is dropped, and every row is logged, in the order it came."""
    monkeypatch.setattr(bridge_mod, "MAX_QUEUE_SAVING", 50)
    clock = [0.0]
    b = _bridge(f"save={tmp_path / 'run.rrd'}", monkeypatch, clock)
    for k in range(130):
        role = "master" if k % 2 == 0 else "slave"
        batch = _batch(role, k // 2, 10 * (k // 2), MASTER_COLUMNS, 10)
        b._on_sample(FakeSample(encode(batch)))  # type: ignore[arg-type]
    assert b._queue.qsize() == 130
    assert b._queue.on_disk == 80
    assert b.behind == {}
    assert b.spilled == {"master": 40, "slave": 40}
    # the file is unlinked: nothing of it shows beside the recording
    assert list(tmp_path.iterdir()) == []
    logged: dict[str, list[float]] = {"master": [], "slave": []}
    b.viz.log_rows = lambda source, cols: logged[source].extend(cols["t_s"])
    b._drain(timeout_s=0.0)
    b._log_all()
    assert b.rows == {"master": 650, "slave": 650}
    for t in logged.values():  # every batch of each: ticks 0-649, in order
        assert np.array_equal(t, np.arange(650) * 1e-3)


def test_a_payload_that_is_no_batch_is_dropped_counted_and_described(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    clock = [0.0]
    b = _bridge("spawn", monkeypatch, clock)
    good = encode(_batch("master", 0, 0, MASTER_COLUMNS, 10))
    for payload in (good[:-3], b"\xc1", good[:-3]):
        b._on_sample(FakeSample(payload, "telerehab/s/telemetry/slave"))  # type: ignore[arg-type]
    b._on_sample(FakeSample(good))  # type: ignore[arg-type]
    assert b.rejected == {"undecodable": 3}
    assert b._queue.qsize() == 1
    assert b.rejected_examples[0] == {
        "key": "telerehab/s/telemetry/slave",
        "bytes": len(good) - 3,
        "reason": "undecodable",
        "detail": "ValueError",
    }
    assert len(b.rejected_examples) == 3
    warned = [r.getMessage() for r in caplog.records if "dropped a telemetry" in r.getMessage()]
    assert len(warned) == 1 and "telemetry/slave" in warned[0]


def test_a_run_says_when_its_recording_lacks_batches_and_stays_quiet_when_it_holds_them() -> None:
    from telerehab.cli import recording_warning

    whole = {"batches": {"master": 1000}, "behind": {}, "gaps": {}, "spilled": {"master": 80}}
    assert recording_warning(whole) == ""
    assert recording_warning(None) == ""  # no bridge (lockstep, --rerun off)
    assert recording_warning({**whole, "behind": {"master": 0}}) == ""
    text = recording_warning({**whole, "behind": {"slave": 20, "master": 20}, "gaps": {"slave": 1}})
    assert "40 dropped by the bridge, which fell behind (master 20, slave 20)" in text
    assert "1 lost on the way (slave 1)" in text
    # a bridge killed before its summary line: said, not taken for a whole recording
    from telerehab.launcher import _bridge_info

    assert _bridge_info(False, None) is None
    assert "ended without its summary" in recording_warning(_bridge_info(True, None))
    assert _bridge_info(True, {**whole, "max_queue": 9})["spilled"] == {"master": 80}


def test_the_launcher_reads_the_bridge_summary_from_its_last_line() -> None:
    import json
    import subprocess

    from telerehab.launcher import VIZ, Launch, Proc
    from telerehab.viz.bridge import SUMMARY_PREFIX

    summary = {"batches": {"master": 3}, "behind": {"master": 1}}
    launch = Launch.__new__(Launch)
    popen = subprocess.Popen(["true"])
    popen.wait()
    proc = Proc(VIZ, popen, Path("viz.log"))
    launch.procs = {VIZ: proc}
    assert launch.bridge_summary() is None
    proc.lines += ["telerehab-ready role=viz", SUMMARY_PREFIX + json.dumps(summary), "bye"]
    assert launch.bridge_summary() == summary
    proc.lines.append(SUMMARY_PREFIX + "{not json")
    assert launch.bridge_summary() is None
