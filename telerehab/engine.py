"""In-process engine: master → channel → slave → channel → master, tick by tick, in one process.

Per tick k at t_k = k·dt (integer nanoseconds for every channel time):
    1. each site sends its state at t_k (`outgoing`) into its direction's channel;
    2. each channel delivers what is due by t_k (`pop_due`) to the other site (`receive`);
    3. each site computes its control law and integrates to t_(k+1) (`step`).
The Zenoh runtime in lockstep performs exactly these calls in this order, with the same
channel model and seeds, so its traces are bit-identical to this engine's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from common.config import Config
from common.metrics import compute_metrics, link_metrics, percentiles_ms
from common.trajectory import Trajectory
from master_site.core import MasterCore
from netem.pair import ChannelPair
from slave_site.core import SlaveCore
from telerehab_runtime.files import load_trajectory


def make_channels(cfg: Config) -> ChannelPair:
    """Both directions' channels of a config, seeded from run.seed."""
    return ChannelPair(cfg.network.m2s, cfg.network.s2m, cfg.run.seed)


@dataclass
class RunResult:
    """The two sites and the link after a run, and how long it took."""

    cfg: Config
    master: MasterCore
    slave: SlaveCore
    channels: ChannelPair
    wall_s: float

    def network_metrics(self) -> dict[str, Any]:
        """network.m2s and network.s2m of the results contract."""
        stats = self.channels.stats()
        return {
            "m2s": link_metrics(
                self.master.sent,
                self.slave.inbox.counters(),
                percentiles_ms(self.slave.inbox.latency_ms),
                stats["m2s"],
            ),
            "s2m": link_metrics(
                self.slave.sent,
                self.master.inbox.counters(),
                percentiles_ms(self.master.inbox.latency_ms),
                stats["s2m"],
            ),
        }

    def metrics(self, run_info: dict[str, Any] | None = None) -> dict[str, Any]:
        """The whole metrics.json document of this run."""
        timing = {
            "wall_s": self.wall_s,
            "real_time_factor": self.cfg.run.duration_s / self.wall_s if self.wall_s else None,
            "deadline_miss_rate": None,
        }
        return compute_metrics(
            self.cfg,
            self.master.trace.columns_dict(),
            self.slave.trace.columns_dict(),
            self.network_metrics(),
            timing,
            {"transport": "inproc", "clock": "virtual", **(run_info or {})},
            self.slave.supervisor.summary()["events"],
            self.master.feedback_report(),
        )


# how often (ticks) the engine checks that the states are still finite: a check per tick
# would cost more than it saves
DIVERGENCE_CHECK_EVERY = 500


def _finite(state: tuple[float, ...]) -> bool:
    return math.isfinite(sum(state))


def _ticks_bytes(
    cfg: Config, master: MasterCore, slave: SlaveCore, channels: ChannelPair, dt_ns: int
) -> None:
    """The ticks with every message encoded, framed and decoded, as on a wire."""
    push, pop_due = channels.push, channels.pop_due
    for k in range(cfg.run.n_ticks):
        now = k * dt_ns
        if k % DIVERGENCE_CHECK_EVERY == 0 and not (_finite(master.state) and _finite(slave.state)):
            break  # diverged: nothing after this is physics (the metrics flag it unstable)
        push("m2s", master.outgoing(now), None, now)
        push("s2m", slave.outgoing(now), None, now)
        for payload, attachment in pop_due("m2s", now):
            slave.receive(payload, now, attachment)
        for payload, attachment in pop_due("s2m", now):
            master.receive(payload, now, attachment)
        master.step()
        slave.step()


def _ticks_records(
    cfg: Config, master: MasterCore, slave: SlaveCore, channels: ChannelPair, dt_ns: int
) -> None:
    """The same ticks with the records passed as they are: when the channels need no bytes
    (no `rate`, no `corrupt`), msgpack's float64 round trip is exact and nothing can fail to
    decode, so the sites see the same values and count the same arrivals (a test checks
    that both paths give bit-identical traces and metrics)."""
    push, pop_due = channels.push_record, channels.pop_due_records
    for k in range(cfg.run.n_ticks):
        now = k * dt_ns
        if k % DIVERGENCE_CHECK_EVERY == 0 and not (_finite(master.state) and _finite(slave.state)):
            break
        push("m2s", master.state_record(now), now)
        push("s2m", slave.state_record(now), now)
        for msg in pop_due("m2s", now):
            slave.receive_record(msg, now)
        for msg in pop_due("s2m", now):
            master.receive_record(msg, now)
        master.step()
        slave.step()


def run_inproc(
    cfg: Config, trajectory: Trajectory | None = None, *, wire: bool = False
) -> RunResult:
    """Run master, channels and slave for cfg.run.duration_s of virtual time; `wire`
    encodes every message even where the channels could carry the records as they are."""
    trajectory = trajectory if trajectory is not None else load_trajectory(cfg)
    master = MasterCore(cfg, trajectory)
    slave = SlaveCore(cfg, trajectory)
    channels = make_channels(cfg)
    dt_ns = cfg.run.dt_ns
    start = time.perf_counter()
    if channels.carries_records and not wire:
        _ticks_records(cfg, master, slave, channels, dt_ns)
    else:
        _ticks_bytes(cfg, master, slave, channels, dt_ns)
    # the end of a run: the slave brakes where it is, as the slave site does
    master.finish(False)
    slave.finish(False)
    return RunResult(cfg, master, slave, channels, time.perf_counter() - start)


# `replay_arrivals` hands its sink the trace rows every this many ticks of a site
SINK_EVERY = 1000


@dataclass
class ArrivalReplay:
    """The two cores after `replay_arrivals`, and how far each got."""

    master: MasterCore
    slave: SlaveCore
    # ticks stepped per site (the length of its replayed trace)
    ticks: dict[str, int]
    # why a site's replay ended before its recorded ticks (None: it replayed them all)
    cut: dict[str, str | None]


def replay_arrivals(
    cfg: Config,
    trajectory: Trajectory,
    slave_gets: Sequence[int],
    master_gets: Sequence[int],
    slave_stop_tick: int | None = None,
    sink: Callable[[str, list[tuple[float, ...]]], None] | None = None,
) -> ArrivalReplay:
    """Both cores in process, each fed at every tick the peer sample a run's trace says it
    held then: `slave_gets[k]` is the seq of the master sample the slave applied at its tick
    k (-1: none yet; the trace's `master_seq`), `master_gets[k]` the slave sample the master
    applied (`fb_seq`). A sample that became the newest at tick k is offered at tick k, as
    the site's control thread offers what arrived since its last tick; its send time is
    made its arrival time, so the age check the run already passed is not judged again on
    the replay's clock. `slave_stop_tick`: the tick at which the slave's supervisor saw a
    stop request (Ctrl-C). `sink(role, rows)`, if given, takes each site's trace rows as
    they are made, every SINK_EVERY ticks, and the cores' traces keep none of them (an hour's
    run replays in bounded memory).

    The two sites' ticks are not in step: a live site that stalled applies at its tick k a
    sample its peer sent at tick k + 3. So each site runs its next tick as soon as the
    sample it needs exists (a record depends only on its site's state, made as the tick
    before ends). A site replays as many ticks as its sequence lists, and stops early where
    it would need a sample its peer's replay cannot make: one from past the end of the
    peer's trace, or one older than the newest it holds (the peer restarted: a new boot
    counts from 0)."""
    cores: dict[str, MasterCore | SlaveCore] = {
        "master": MasterCore(cfg, trajectory),
        "slave": SlaveCore(cfg, trajectory),
    }
    gets = {"master": master_gets, "slave": slave_gets}
    peer = {"master": "slave", "slave": "master"}
    dt_ns = cfg.run.dt_ns
    # each site's records from seq `base[role]` on (older ones no longer needed: the peer
    # holds a newer one, and an older one would end its replay)
    sent: dict[str, list[Any]] = {role: [] for role in cores}
    base = {role: 0 for role in cores}
    cut: dict[str, str | None] = {role: None for role in cores}
    held = {role: -1 for role in cores}  # the seq of the peer sample each replay holds
    for role, core in cores.items():
        if len(gets[role]):
            sent[role].append(core.state_record(0))

    def runnable(role: str) -> bool:
        return cut[role] is None and cores[role].k < len(gets[role])

    while any(runnable(role) for role in cores):
        progressed = False
        for role, core in cores.items():
            if not runnable(role):
                continue
            k, other = core.k, peer[role]
            seq = int(gets[role][k])
            made = base[other] + len(sent[other])  # the peer's records made so far
            if seq != held[role] and seq >= made:
                if runnable(other) and seq < len(gets[other]):
                    continue  # the peer has not sent it yet: run the peer first
                where = "trace" if cut[other] is None else "replay, which stopped"
                cut[role] = f"at tick {k} it held {other} sample {seq}, past the {other}'s {where}"
                continue
            if seq < held[role]:
                cut[role] = f"at tick {k} it held {other} sample {seq} after {held[role]}"
                continue
            now = k * dt_ns
            if seq != held[role]:
                record = sent[other][seq - base[other]]
                core.receive_record(record._replace(t_send_ns=now), now)
                held[role] = seq
                if seq - base[other] > 1024:  # forget what neither site can need again
                    del sent[other][: seq - base[other]]
                    base[other] = seq
            if role == "slave" and k == slave_stop_tick:
                core.request_stop()
            core.step()
            if sink is not None and core.k % SINK_EVERY == 0:
                sink(role, core.trace.drain())
            if core.k < len(gets[role]):
                sent[role].append(core.state_record(core.k * dt_ns))
            progressed = True
        if not progressed:
            for role in cores:
                if runnable(role):
                    cut[role] = f"at tick {cores[role].k} each site waited for the other"
            break
    if sink is not None:
        for role, core in cores.items():
            sink(role, core.trace.drain())
    master, slave = cores["master"], cores["slave"]
    assert isinstance(master, MasterCore) and isinstance(slave, SlaveCore)
    return ArrivalReplay(master, slave, {"master": master.k, "slave": slave.k}, cut)
