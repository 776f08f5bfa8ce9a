"""The realtime pacer and the tick timing, on a fake clock: sleeping to absolute deadlines,
spinning the last stretch, and counting misses, stalls, jitter and catch-up."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest

from telerehab_runtime import clock
from telerehab_runtime.clock import Pacer, TickTiming, timing_summary

MS = 1_000_000


class FakeClock:
    """A monotonic clock in ns that moves only when slept on or read."""

    def __init__(self, now_ns: int = 0, tick_ns: int = 1_000) -> None:
        self.now = now_ns
        self.tick = tick_ns  # each reading costs this much (a spin makes progress)
        self.sleeps: list[float] = []

    def __call__(self) -> int:
        self.now += self.tick
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += round(seconds * 1e9)


def test_pacer_sleeps_to_the_deadline_minus_the_spin_then_spins() -> None:
    clock = FakeClock()
    pacer = Pacer(MS, 10 * MS, spin_ns=300_000, clock=clock, sleep=clock.sleep)
    woke = pacer.wait(0)
    assert woke >= 10 * MS and woke - 10 * MS <= clock.tick  # on time, to a clock reading
    # one sleep to 300 µs before the deadline (less the reading it took), then spinning
    assert clock.sleeps == [pytest.approx((10 * MS - 300_000 - 1_000) * 1e-9)]
    woke = pacer.wait(5)
    assert 15 * MS <= woke <= 15 * MS + clock.tick  # absolute deadlines: no drift


def test_pacer_does_not_sleep_when_late() -> None:
    clock = FakeClock(now_ns=50 * MS)
    pacer = Pacer(MS, 0, clock=clock, sleep=clock.sleep)
    assert pacer.wait(3) >= 50 * MS
    assert clock.sleeps == []  # a late tick runs at once (catching up)


def test_a_late_tick_0_starts_the_grid_where_it_woke() -> None:
    """A tick 0 2.4 ms late does not catch up: tick 1 comes a period after it woke."""
    clock = FakeClock(now_ns=12_400_000)
    pacer = Pacer(MS, 10 * MS, spin_ns=0, clock=clock, sleep=clock.sleep)
    woke = pacer.wait(0)
    assert pacer.start_ns == woke
    assert pacer.wait(1) >= woke + MS and clock.sleeps  # slept to its deadline
    # less than a period late: the grid stays (tick 1 on its own deadline)
    clock = FakeClock(now_ns=10_600_000)
    pacer = Pacer(MS, 10 * MS, spin_ns=0, clock=clock, sleep=clock.sleep)
    pacer.wait(0)
    assert pacer.start_ns == 10 * MS
    assert 11 * MS <= pacer.wait(1) <= 11 * MS + clock.tick


def ticks(starts: list[int], works: list[int], period: int = MS) -> TickTiming:
    timing = TickTiming(Pacer(period, 0))
    for s, w in zip(starts, works, strict=True):
        timing.record(s, s + w)
    return timing


def test_on_time_ticks_miss_nothing() -> None:
    t = ticks([k * MS for k in range(100)], [100_000] * 100).summary()
    assert t["ticks"] == 100 and t["deadline_misses"] == 0 and t["deadline_miss_rate"] == 0.0
    assert t["period_jitter_us"]["p99"] == 0.0 and t["stall_count"] == 0
    assert t["work_us"]["p50"] == pytest.approx(100.0)


def test_a_tick_that_overruns_the_next_deadline_is_a_miss() -> None:
    works = [100_000] * 10
    works[4] = MS + 1  # ends after tick 5 is due
    t = ticks([k * MS for k in range(10)], works).summary()
    assert t["deadline_misses"] == 1 and t["deadline_miss_rate"] == pytest.approx(0.1)


def test_a_stall_and_the_catch_up_after_it() -> None:
    # tick 10 wakes 12 ms late; the loop then runs the late ticks back to back (100 µs each)
    starts = [k * MS for k in range(10)]
    t0 = 22 * MS
    starts += [t0 + i * 100_000 for i in range(13)]  # ticks 10-22 catch up
    starts += [k * MS for k in range(23, 40)]
    t = ticks(starts, [100_000] * len(starts)).summary()
    assert t["stall_count"] == 1
    assert t["stalls"][0]["tick"] == 10 and t["stalls"][0]["late_ms"] == pytest.approx(12.0)
    assert t["wake_lateness_us"]["max"] == pytest.approx(12_000.0)
    assert t["period_jitter_us"]["max"] == pytest.approx(12_000.0)  # the gap before the stall
    # the ticks that woke late and ended after the next deadline are the misses
    late_end = np.array(starts) + 100_000 > np.arange(len(starts)) * MS + MS
    assert t["deadline_misses"] == int(late_end.sum()) > 0


def test_draining_keeps_every_tick_once() -> None:
    starts = [k * MS + (k % 7) * 10_000 for k in range(50)]
    timing = ticks(starts, [50_000] * 50)
    whole = timing.summary()
    parts = [timing.drain()]
    for k in range(50, 80):
        timing.record(k * MS, k * MS + 50_000)
        if k % 10 == 9:
            parts.append(timing.drain())
    assert len(timing) == 80 and timing.arrays()["start_ns"].size == 0  # none kept
    merged = {n: np.concatenate([p[n] for p in parts]) for n in parts[0]}
    assert np.array_equal(merged["deadline_ns"], np.arange(80) * MS)
    first = {n: v[:50] for n, v in merged.items()}
    assert timing_summary(first, MS) == whole
    # what the drained blocks came to is what all the ticks in one block come to
    assert timing.summary() == timing_summary(merged, MS) and timing.summary()["ticks"] == 80


@pytest.mark.parametrize("fold", [1, 1000], ids=["digested-block-by-block", "queued"])
def test_a_stall_across_drained_blocks_is_one_stall(monkeypatch: pytest.MonkeyPatch, fold: int):
    """The blocks a long run drains cut a stall in two, and the jitter between them."""
    monkeypatch.setattr(clock, "FOLD_TICKS", fold)
    late = {k: 8 * MS for k in range(28, 35)}  # ticks 28-34 wake 8 ms late, 35 4 ms
    late[35] = 4 * MS
    starts = [k * MS + late.get(k, 0) for k in range(60)]
    timing = ticks(starts[:28], [100_000] * 28)
    for k in range(28, 60):
        if k in (28, 31, 45):  # the stall's first gap, and the stall, across drains
            timing.drain()
        timing.record(starts[k], starts[k] + 100_000)
    t = timing.summary()
    assert t["stall_count"] == 1 and t["stalls"] == [{"tick": 28, "late_ms": 8.0}]
    assert t["period_jitter_us"]["max"] == 8_000.0  # only the gap into the stall is 8 ms
    assert t == timing_summary({n: np.array(v) for n, v in _times(starts).items()}, MS)


def _times(starts: list[int]) -> dict[str, list[int]]:
    return {
        "start_ns": starts,
        "end_ns": [s + 100_000 for s in starts],
        "deadline_ns": [k * MS for k in range(len(starts))],
    }


def test_cpus_awake_holds_a_zero_latency_request_while_in_the_block(tmp_path: Path) -> None:
    """The PM QoS request is a 32-bit 0 written to the device and held open; where it cannot
    be opened the block runs anyway, told so."""
    from telerehab_runtime.realtime import cpus_awake

    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"\xff" * 4)
    with cpus_awake(True, str(device)) as held:
        assert held and device.read_bytes() == struct.pack("i", 0)
        opened = {os.readlink(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")
                  if os.path.exists(f"/proc/self/fd/{fd}")}  # fmt: skip
        assert str(device) in opened
    assert str(device) not in {
        os.readlink(f"/proc/self/fd/{fd}")
        for fd in os.listdir("/proc/self/fd")
        if os.path.exists(f"/proc/self/fd/{fd}")
    }
    with cpus_awake(True, str(tmp_path / "missing")) as held:
        assert not held
    with cpus_awake(False, str(device)) as held:
        assert not held
