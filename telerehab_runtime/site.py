"""The site runner: a site core wired to Zenoh, a clock, files and Rerun.

The runner knows a site only through the `SiteCore` protocol: the pure cores of
`master_site` and `slave_site` do the physics and control, this shell moves their messages,
paces their ticks and writes what they recorded. Each tick is the same three calls as in the
in-process engine: `outgoing` (publish the state at t_k), deliver the peer's samples due by
t_k (`receive`), `step`. What "due by t_k" means depends on the clock:

- lockstep via the relay: the relay grants tick k once it has both sites' tick-k states;
  the grant carries the states its channel model delivers to this site at t_k (one message
  per site per tick), which the site applies before it steps.
- lockstep direct: a perfect link; each site waits for the peer's tick-k state.
- realtime: tick k runs at epoch + k·dt on the wall clock; whatever has arrived is applied.

The control thread does control only: in realtime every other chore (trace, timing and
latency to disk, telemetry for viewers, status) runs on a second thread, woken every
TELEMETRY_EVERY ticks right after a tick's work, so that it runs in the slack before the next
deadline. Nothing accumulates in memory: rows, tick times and latency samples are streamed to
files and the site's figures are computed from them at the end.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import msgpack
import numpy as np
import zenoh

from common.config import Config, config_to_dict
from common.errors import ConfigError, ProtocolError, TransportError
from common.protocol import (
    Grant,
    Inbox,
    Keys,
    Start,
    Telemetry,
    decode,
    decode_sync_reply,
    encode,
    encode_sync_query,
    lacking_batches,
)
from common.quantiles import Quantiles
from common.traces import TraceBuffer
from common.trajectory import Trajectory
from telerehab_runtime.clock import Pacer, TickTiming
from telerehab_runtime.control_auth import SiteAuth
from telerehab_runtime.files import load_trajectory, write_metrics
from telerehab_runtime.lockstep import LockstepWait, StopFlag, Stopped
from telerehab_runtime.options import ProcessOptions
from telerehab_runtime.realtime import (
    FIFO_SPIN_NS,
    SPIN_NS,
    cpus_awake,
    helper_priority,
    make_helper_realtime,
    make_realtime,
    missed_deadlines_warning,
    promote_threads,
    set_helpers_priority,
)
from telerehab_runtime.session import Member
from telerehab_runtime.tracefile import ColumnStream, TraceFile
from telerehab_runtime.transport import wait_matching

log = logging.getLogger(__name__)

# the longest a site winds down after a stop request before it exits anyway [s]
WIND_DOWN_S = 2.0
# samples arrived before the rejection check says anything (a wrong key is otherwise silent)
WARN_AFTER_SAMPLES = 100
# the chores run every this many ticks, and a telemetry batch holds this many rows (more are
# split: TELEMETRY_MAX_ROWS)
TELEMETRY_EVERY = 10
# every this many chores passes (1 s), threads started since are put in SCHED_FIFO too
PROMOTE_EVERY = 100
# the most rows in one telemetry batch: a chores thread starved for a while, or the wind-down,
# has more rows at once; they go in batches of at most this many (~30 kB: well under the
# protocol's MAX_TELEMETRY_ROWS, and one Zenoh batch, never fragments) [rows]
TELEMETRY_MAX_ROWS = 100
# telemetry batches held while no viewer listens yet (sent once one does) [batches]
MAX_TELEMETRY_BACKLOG = 3000
# held batches sent per chores pass once a viewer listens (the new one included): 4 catch up
# 3x faster than they are made
BACKLOG_BATCHES_PER_PASS = 4
# before leaving, how long a site waits for the viewer bridge to hold its last batch [s]
SYNC_TIMEOUT_S = 5.0
# the batches last sent, kept to send again at the sync if the bridge lacks them: telemetry
# goes with DROP congestion control, and a bridge short of CPU loses the big final batch
# (the wind-down's 200 rows) at the router [batches]
RESEND_BATCHES = 64
# at the sync, a batch the bridge still lacks this long after its put is put again, then
# after twice as long each time (a bridge that is merely slow is not flooded) [s]
RESEND_AFTER_S = 0.25
# the sender skips a state record with more than this many queued behind it (a sender
# starved that long, 100 ms at 1 kHz, sends the newest next; the queue stays bounded)
MAX_SENDER_BEHIND = 100
# the GIL is handed between threads at least this often [s] (CPython's default is 5 ms, a
# whole control tick longer than the chores need)
SWITCH_INTERVAL_S = 0.0002


class SiteCore(Protocol):
    """What the runner needs of a site's pure core (`MasterCore`, `SlaveCore`)."""

    # "master" or "slave", and the role of the site it talks to
    role: str
    peer: str
    boot_ns: int
    # the current tick; `t` is its simulation time [s]
    k: int
    inbox: Inbox
    trace: TraceBuffer
    # state messages sent so far
    sent: int

    @property
    def t(self) -> float: ...

    def outgoing(self, send_ns: int) -> bytes:
        """The state at t_k as a payload."""
        ...

    def state_record(self, send_ns: int) -> Any:
        """The state at t_k as a record (what `outgoing` encodes)."""
        ...

    def receive(self, payload: bytes, now_ns: int, attachment: bytes | None = None) -> None:
        """Offer one delivered payload of the peer."""
        ...

    def receive_record(self, msg: Any, now_ns: int) -> None:
        """Offer one payload of the peer already checked (`Inbox.check`)."""
        ...

    def step(self) -> None:
        """Control law at t_k, integrate to t_(k+1), one trace row."""
        ...

    def status(self) -> dict[str, Any]:
        """The role's fields of the low-rate status message."""
        ...

    def report(self) -> dict[str, Any]:
        """The role's section of the site report (metrics.json parts)."""
        ...

    def finish(self, stop_requested: bool) -> None:
        """The run is over (True: stopped early, by a signal or a lost link)."""
        ...

    @property
    def winding_down(self) -> bool:
        """Whether the core still needs ticks, without the link, before it may exit."""
        ...

    def events_since(self, cursor: int) -> tuple[list[tuple[float, str, str]], int]:
        """(t_s, text, level) of what happened after `cursor`, and the new cursor."""
        ...


CoreFactory = Callable[[Config, Trajectory, int], SiteCore]


@dataclass(frozen=True, slots=True, kw_only=True)
class SiteOptions(ProcessOptions):
    """How a site runs, beyond what every process shares."""

    # talk to the peer directly instead of through the netem relay
    direct: bool = False
    # pre-shared session key for end-to-end message authentication (None: off)
    key: bytes | None = None
    # realtime: this site announces tick 0 (the master); the other adopts it
    announce_start: bool = False
    # a viewer bridge records the session: before leaving, the site waits until the bridge
    # holds its last telemetry batch (it never waits for it before tick 0: a bridge that is
    # late gets the batches held for it)
    expect_viewer: bool = False
    # realtime: lead time between the start announcement and tick 0 [s] (the announcement
    # crosses one hop; the follower needs a few ms)
    start_lead_s: float = 0.1
    # status publication period [ticks]
    status_every: int = 100
    # trace flush period [ticks] (a killed site loses at most this many rows); small
    # batches keep each flush (~0.3 ms) well inside one 1 ms tick
    flush_every: int = 250


@dataclass
class SiteReport:
    """What a finished site hands back (and writes to <role>.json)."""

    role: str
    ticks: int
    completed: bool
    metrics: dict[str, Any]


class Site:
    """One running site: Zenoh entities, the core, the clock loop and the outputs."""

    def __init__(
        self,
        cfg: Config,
        opts: SiteOptions,
        make_core: CoreFactory,
        stop: threading.Event | None = None,
    ) -> None:
        self.cfg = cfg
        self.opts = opts
        self.boot_ns = time.time_ns()
        self.trajectory = load_trajectory(cfg)
        self.core = core = make_core(cfg, self.trajectory, self.boot_ns)
        self.role, self.peer = core.role, core.peer
        self.keys = Keys(opts.session)
        self._stop = StopFlag(stop)
        # from the Zenoh threads: (the peer's sample checked (`Inbox.check`: its record or
        # why it is dropped), arrival wall clock [ns]), taken by the control thread
        self._inbox: queue.SimpleQueue[tuple[Any, int]] = queue.SimpleQueue()
        # the start announcements, waited for on the main thread: a queue.Queue, because
        # CPython 3.11's SimpleQueue.get(timeout=...) waits forever once a signal handler
        # has run past its deadline (a SIGTERM then never ends the wait)
        self._starts: queue.Queue[bytes] = queue.Queue()
        self._out_key = self.keys.outbound(self.role)
        self._in_key = self.keys.inbound(self.role, opts.direct)
        # keys, the start handshake and every control-plane check (control_auth.py)
        self._auth = SiteAuth(
            opts.key,
            self.role,
            self.peer,
            self.keys,
            direct=opts.direct,
            boot=self.boot_ns,
            run=(cfg.run.n_ticks, cfg.run.dt_ns),
        )
        self._signer = self._auth.state_signer()
        verify = self._auth.state_verify(self._in_key)
        if verify is not None:
            core.inbox.set_verifier(verify)
        self.received = 0
        self.timing: TickTiming | None = None
        self.states_skipped = 0  # by the realtime sender (MAX_SENDER_BEHIND)
        # the latency of every sample taken from the inbox [ns] (`_Chores`)
        self.latency = Quantiles()
        self.files: _Files | None = None
        self.chores: _Chores | None = None
        self._status_extra: dict[str, Any] = {}
        self._lockstep: _Lockstep | None = None
        self._warned = False
        self._made_dirs: list[Path] = []

    # -- Zenoh callbacks (Zenoh threads) -----------------------------------------------------

    def _on_data(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        payload = sample.payload.to_bytes()
        attachment = att.to_bytes() if att is not None else None
        if self._lockstep is not None:
            self._lockstep.on_data(payload, attachment)
            return
        # stamped on arrival: the latency is the link's, not the wait for the next tick
        arrived = time.time_ns()
        make_helper_realtime()
        # authenticated and decoded here, off the control thread, which only takes it
        self._inbox.put((self.core.inbox.check(payload, attachment), arrived))

    def _on_grant(self, sample: zenoh.Sample) -> None:
        if self._lockstep is not None:
            att = sample.attachment
            self._lockstep.on_grant(
                sample.payload.to_bytes(), att.to_bytes() if att is not None else None
            )

    def _on_start(self, sample: zenoh.Sample) -> None:
        make_helper_realtime()
        att = sample.attachment
        payload = sample.payload.to_bytes()
        # a forged, replayed or malformed start is counted and dropped here
        if self._auth.check_start(payload, att.to_bytes() if att is not None else None):
            self._starts.put(payload)

    # -- what a tick does besides the core's three calls -------------------------------------

    def state_message(self, record: Any) -> tuple[bytes, bytes | None]:
        """A state record of the core as a payload, and its signature (None without a
        session key)."""
        payload = encode(record)
        if self._signer is None:
            return payload, None
        return payload, self._signer.attachment(self._out_key, record.boot, record.seq, payload)

    def publish_state(self, pub: zenoh.Publisher, send_ns: int) -> None:
        """Put the core's state of this tick, signed when the session has a key."""
        payload, attachment = self.state_message(self.core.state_record(send_ns))
        pub.put(payload, attachment=attachment)

    def publish_status(self, pub: zenoh.Publisher, **extra: Any) -> None:
        """The low-rate status message (docs/PROTOCOL.md)."""
        self._warn_rejections()
        core = self.core
        status = {
            "v": 1,
            "kind": "status",
            "role": self.role,
            "tick": core.k,
            "t_sim_s": core.t,
            "received": core.inbox.accepted,
            "rejected": sum(core.inbox.drops.values()),
            **self._status_extra,
            **extra,
            **core.status(),
        }
        pub.put(msgpack.packb(status))

    def flush_trace(self) -> None:
        """Run the chores now (lockstep: inline, between ticks)."""
        if self.chores is not None:
            self.chores.run_pass(flush=True)

    def _warn_rejections(self) -> None:
        """Say it once when nearly everything the peer sends is rejected for one reason:
        a wrong key or a missing one is otherwise silent (every sample just dropped)."""
        inbox = self.core.inbox
        if self._warned or inbox.arrived < WARN_AFTER_SAMPLES:
            return
        if inbox.accepted * 10 > inbox.arrived:
            return
        reason, count = max(inbox.drops.items(), key=lambda kv: kv[1], default=("", 0))
        hints = {
            "auth_bad_mac": "the two sites hold different session keys",
            "auth_missing": f"the {self.peer} does not sign its samples (give it the same key)",
            "auth_replay": "someone replays old samples",
            "too_old": "the clocks of the two hosts differ by more than safety.max_sample_age_s",
        }
        log.warning(
            "%s: %d of %d samples from the %s rejected as %s: %s",
            self.role,
            count,
            inbox.arrived,
            self.peer,
            reason,
            hints.get(reason, "see network.*.rejected in metrics.json"),
        )
        self._warned = True

    # -- the run ----------------------------------------------------------------------------

    def run(self) -> SiteReport:
        """Join the session, run every tick, write the outputs; returns the site report."""
        try:
            return self._run()
        except BaseException:
            if self.core.k == 0 and self.files is not None:
                # nothing ran: leave no empty trace (nor a folder made for it) behind
                self.files.discard()
                for folder in self._made_dirs:
                    with contextlib.suppress(OSError):
                        folder.rmdir()
            raise

    def _run(self) -> SiteReport:
        self._stop.install()
        # pyarrow's default pool (mimalloc) makes about one trace flush in 30 take 6-9 ms of
        # kernel time; the system allocator does not (docs/BENCHMARKS.md)
        import pyarrow as pa

        pa.set_memory_pool(pa.system_memory_pool())
        opts = self.opts
        if opts.out_dir is not None:
            # the folders this run makes, leaf first (removed again if it never starts)
            self._made_dirs = [d for d in (opts.out_dir, *opts.out_dir.parents) if not d.exists()]
            opts.out_dir.mkdir(parents=True, exist_ok=True)
            self.files = _Files(opts.out_dir, self.role, self.core.trace.columns)
        n_ticks = self.cfg.run.n_ticks
        completed = False
        error: str | None = None
        wall_start = time.perf_counter()
        lockstep = opts.clock == "lockstep"
        relay = not opts.direct
        with Member.join(opts.zenoh, self.keys, self.role, self._auth.hello) as member:
            session = member.session
            # lockstep must not lose a sample; a realtime loop never waits for the network
            congestion = zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP
            out_pub = session.declare_publisher(self._out_key, congestion_control=congestion)
            status_pub = session.declare_publisher(self.keys.status(self.role))
            # viewers get batches of the trace live; lockstep runs are recorded from the files
            telemetry_pub = None
            if not lockstep:
                # express: each batch leaves at once, so the last one is out before the session
                # closes (a batched put may still wait in the queue)
                telemetry_pub = session.declare_publisher(
                    self.keys.telemetry(self.role),
                    congestion_control=zenoh.CongestionControl.DROP,
                    express=True,
                )
            self.chores = _Chores(self, status_pub, telemetry_pub)
            if lockstep:
                self._lockstep = _Lockstep(self, out_pub, status_pub, n_ticks, relay)
            if lockstep and relay:
                # the relay hands the states over inside its grants
                session.declare_subscriber(self.keys.grant(self.role), self._on_grant)
            else:
                session.declare_subscriber(self._in_key, self._on_data)
            start_pub = None
            if not lockstep:
                if opts.announce_start:
                    start_pub = session.declare_publisher(self.keys.start)
                else:
                    session.declare_subscriber(self.keys.start, self._on_start)
            peers = [self.peer, *(["netem"] if relay else [])]
            member.ready(
                clock=opts.clock,
                direct=opts.direct,
                listen=",".join(opts.zenoh.listen) or "-",
                connect=",".join(opts.zenoh.connect) or "-",
                out=str(opts.out_dir) if opts.out_dir else "-",
                **self._auth.ready_fields(),
            )
            # then the start handshake: KeyMismatch here when the keys do not match
            member.wait_for(peers, [out_pub], opts.peer_timeout_s, self._stop.event)
            log.info(
                "%s: peers %s alive, %d ticks, clock %s, authentication %s",
                self.role, peers, n_ticks, opts.clock, self._auth.ring.describe(),
            )  # fmt: skip
            try:
                if self._lockstep is not None:
                    self._lockstep.run(self._stop, opts.peer_timeout_s)
                else:
                    # the CPUs poll while idle (where permitted): an idle vCPU wakes late
                    with cpus_awake(opts.cpus_awake and opts.rt_priority > 0) as awake:
                        self._status_extra["cpus_awake"] = awake
                        self._run_realtime(out_pub, start_pub, n_ticks)
                completed = self.core.k >= n_ticks
            except Stopped:
                log.warning("%s: stopped by %s at tick %d", self.role, self._stop.name, self.core.k)
            except TransportError as exc:
                error = str(exc)
                log.error("%s", exc)
            self._wind_down()
            self.chores.run_pass(flush=True, final=True)
            self.publish_status(status_pub, done=True, completed=completed)
            if telemetry_pub is not None and opts.expect_viewer:
                self.chores.sync(session)
            member.leave()
        wall_s = time.perf_counter() - wall_start
        report = self._write_outputs(completed, wall_s, error)
        if error is not None and not self._stop.is_set():
            raise TransportError(error)
        return report

    def _wind_down(self) -> None:
        """The core decides what the end of a run means for it; after a stop request the
        slave holds, ramps the force down and brakes, ticking on its own clock without the
        link, up to WIND_DOWN_S."""
        core = self.core
        stopped = self._stop.is_set()
        core.finish(stopped)
        realtime = self.opts.clock == "realtime"
        limit = core.k + int(WIND_DOWN_S / self.cfg.run.dt_s)
        ticks = 0
        while core.winding_down and core.k < limit:
            core.step()
            ticks += 1
            if realtime:
                time.sleep(self.cfg.run.dt_s)
        if stopped:
            log.info("%s: wound down in %d ticks, at tick %d", self.role, ticks, core.k)

    def _wait_start(self, start_pub: zenoh.Publisher | None, n_ticks: int) -> int:
        """Agree on tick 0: one site announces a wall-clock epoch, the other adopts it.

        Returns tick 0's time on this host's monotonic clock. Two hosts whose clocks differ
        start up to that difference apart; the follower then takes the announcement's arrival
        plus the lead instead of an epoch already in its past.
        """
        lead_ns = int(self.opts.start_lead_s * 1e9)
        offset = time.time_ns() - time.monotonic_ns()
        timeout_s, stop = self.opts.peer_timeout_s, self._stop.event
        if start_pub is not None:
            wait_matching([start_pub], timeout_s, "start announcement", stop)
            epoch = time.time_ns() + lead_ns
            payload = encode(Start(epoch, self.cfg.run.dt_ns, n_ticks))
            start_pub.put(payload, attachment=self._auth.start_attachment(payload))
            return epoch - offset
        deadline = time.monotonic() + timeout_s
        while True:
            if self._stop.is_set():
                raise Stopped
            try:
                payload = self._starts.get(timeout=0.1)
                break
            except queue.Empty:
                if time.monotonic() > deadline:
                    raise TransportError(
                        f"{self.role}: the {self.peer}'s start did not come within {timeout_s:g} s"
                    ) from None
        start = decode(payload, Start)
        dt_ns = self.cfg.run.dt_ns
        if (start.dt_ns, start.n_ticks) != (dt_ns, n_ticks):
            raise ConfigError(
                f"{self.role}: the {self.peer} runs {start.n_ticks} ticks of "
                f"{start.dt_ns / 1e6:g} ms, this {self.role} {n_ticks} ticks of "
                f"{dt_ns / 1e6:g} ms: give both sites the same run.duration_s and run.dt_s "
                "(the same config file)"
            )
        local = start.epoch_ns - offset
        now = time.monotonic_ns()
        if not now <= local <= now + 10 * lead_ns:
            log.warning(
                "start epoch is %.1f ms off this host's clock; starting %d ms from now",
                (local - now - lead_ns) / 1e6,
                lead_ns // 1_000_000,
            )
            local = now + lead_ns
        return local

    def _run_realtime(
        self, out_pub: zenoh.Publisher, start_pub: zenoh.Publisher | None, n_ticks: int
    ) -> None:
        """The control thread: wait for the tick, publish, apply what arrived, step; the
        chores thread is woken every TELEMETRY_EVERY ticks, after the tick's work."""
        core = self.core
        start_mono = self._wait_start(start_pub, n_ticks)
        fifo = self._status_extra["sched_fifo"] = make_realtime(self.opts.rt_priority)
        set_helpers_priority(helper_priority(self.opts.rt_priority) if fifo else 0)
        promote_threads()
        pacer = Pacer(self.cfg.run.dt_ns, start_mono, spin_ns=FIFO_SPIN_NS if fifo else SPIN_NS)
        self.timing = timing = TickTiming(pacer)
        chores = self.chores
        assert chores is not None
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        chores.start_thread()
        sender = _Sender(out_pub, self.role, self.state_message)
        send = sender.send
        state_record = core.state_record
        inbox = self._inbox
        stop = self._stop.event
        every = TELEMETRY_EVERY
        wake = chores.wake
        clock = time.monotonic_ns
        wall = time.time_ns
        try:
            for k in range(n_ticks):
                if stop.is_set():
                    raise Stopped
                begin = pacer.wait(k)
                send(state_record(wall()))
                while True:
                    try:
                        item, arrived = inbox.get_nowait()
                    except queue.Empty:
                        break
                    core.receive_record(item, arrived)
                    self.received += 1
                core.step()
                timing.record(begin, clock())
                if (k + 1) % every == 0:
                    wake.set()
        finally:
            sender.stop()
            self.states_skipped = sender.skipped
            chores.stop_thread()

    # -- outputs ----------------------------------------------------------------------------

    def site_metrics(self, completed: bool, wall_s: float, error: str | None) -> dict[str, Any]:
        """This site's half of the results contract (merged by the launcher)."""
        core = self.core
        inbox = core.inbox
        timing: dict[str, Any] = {"wall_s": wall_s}
        if self.timing is not None:
            timing.update(self.timing.summary())
            # when tick 0 was due on this host's monotonic clock [ns]
            timing["tick0_mono_ns"] = self.timing.pacer.start_ns
        latency = self.latency.copy()  # and the samples no chores pass took yet
        latency.add(_ns(inbox.latency_ms))
        return {
            "schema": "telerehab.site/1",
            "role": self.role,
            "session": self.opts.session,
            "clock": self.opts.clock,
            "direct": self.opts.direct,
            "boot_ns": self.boot_ns,
            "ticks": core.k,
            "completed": completed,
            "error": error,
            "sent": core.sent,
            # state records the sender thread skipped, starved with newer ones queued
            "states_skipped": self.states_skipped,
            "inbox": {**inbox.counters(), "latency_ms": latency.summary(1e6)},
            "auth": self._auth.report(),
            "telemetry": self.chores.report() if self.chores is not None else None,
            "timing": timing,
            "config": config_to_dict(self.cfg),
            **core.report(),
        }

    def _write_outputs(self, completed: bool, wall_s: float, error: str | None) -> SiteReport:
        files = self.files
        if files is not None:
            files.finish()
        metrics = self.site_metrics(completed, wall_s, error)
        out_dir = self.opts.out_dir if files is not None else None
        if out_dir is not None:
            write_metrics(out_dir / f"{self.role}.json", metrics)
        log.info(
            "%s: done, %d ticks (%s)%s",
            self.role, self.core.k, "completed" if completed else error or "stopped early",
            "" if out_dir is None else f"; outputs in {out_dir}/",
        )  # fmt: skip
        timing = metrics["timing"]
        warning = missed_deadlines_warning(
            timing.get("deadline_miss_rate"),
            {self.role: timing["work_us"]["p99"]} if timing.get("work_us") else {},
            loop="its control loop",
        )
        if warning:
            log.warning("%s: %s", self.role, warning.removeprefix("warning: "))
        return SiteReport(self.role, self.core.k, completed, metrics)


class _Files:
    """What a site streams to disk: its trace, the times of its ticks (realtime) and the
    latency of every sample it received; Parquet at the end."""

    def __init__(self, out_dir: Path, role: str, columns: Sequence[str]) -> None:
        import pyarrow as pa

        self.trace = TraceFile(out_dir / role, columns)
        self.timing = ColumnStream(
            out_dir / f"{role}_timing",
            pa.schema([(c, pa.int64()) for c in ("start_ns", "end_ns", "deadline_ns")]),
        )
        self.latency_stream = ColumnStream(
            out_dir / f"{role}_latency", pa.schema([("latency_ms", pa.float64())])
        )
        self._finished = False

    def write(
        self, rows: np.ndarray | None, timing: dict[str, np.ndarray] | None, latency: Any
    ) -> None:
        if rows is not None:
            self.trace.write_array(rows)
        if timing is not None:
            self.timing.write_columns(timing)
        if len(latency):
            self.latency_stream.write_columns({"latency_ms": np.array(latency, dtype=np.float64)})

    def finish(self) -> None:
        self.trace.finish()
        self.latency_stream.finish()
        if self.timing.rows:
            self.timing.finish()
        else:
            self.timing.discard()  # lockstep: no tick times
        self._finished = True

    def discard(self) -> None:
        for stream in (self.trace, self.timing, self.latency_stream):
            stream.discard()


def _ns(latency_ms: Any) -> np.ndarray:
    """Latency samples [ms] as whole ns, for `Quantiles`."""
    return np.rint(np.asarray(latency_ms, dtype=np.float64) * 1e6).astype(np.int64)


class _Sender:
    """Encodes, signs and puts the control thread's state records from a thread of its own.

    A put writes to the socket in the caller's thread (Zenoh's low-latency transport) and
    costs 30-200 µs on this kind of VM, mostly the loopback's receive path; it also lets go
    of the GIL, which another thread may then hold for up to a switch interval before the
    control thread gets it back. Handed over here, the tick never lets go of the GIL, and
    the state leaves as soon as the tick's work is done (or after SWITCH_INTERVAL_S)."""

    def __init__(
        self,
        pub: Any,
        role: str,
        message: Callable[[Any], tuple[bytes, bytes | None]],
        max_behind: int = MAX_SENDER_BEHIND,
    ) -> None:
        self._pub = pub  # a zenoh.Publisher, or anything with its put(payload, attachment=)
        self._message = message
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._max_behind = max_behind
        # records not put because newer ones were queued behind them (counted, as a loss)
        self.skipped = 0
        self.send = self._queue.put
        self._thread = threading.Thread(target=self._loop, name=f"{role}-sender", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        make_helper_realtime()
        pub, get, message = self._pub, self._queue.get, self._message
        behind, max_behind = self._queue.qsize, self._max_behind
        while (record := get()) is not None:
            if behind() > max_behind:
                # starved this long, the newer records supersede it at the peer (its inbox
                # keeps the newest), and a queue kept whole would grow with the stall
                self.skipped += 1
                continue
            payload, attachment = message(record)
            pub.put(payload, attachment=attachment)

    def stop(self) -> None:
        """Send what is queued, then end the thread."""
        self._queue.put(None)
        self._thread.join()


class _Chores:
    """Everything a tick is not: the trace, tick times and latency samples to disk, telemetry
    batches for viewers, the status message. Realtime: on its own thread, woken after every
    TELEMETRY_EVERY ticks; lockstep: called between ticks."""

    def __init__(
        self, site: Site, status_pub: zenoh.Publisher, telemetry_pub: zenoh.Publisher | None
    ) -> None:
        self.site = site
        self.core = site.core
        self.status_pub = status_pub
        self.telemetry_pub = telemetry_pub
        self.wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._lock = threading.Lock()
        self._pending: list[np.ndarray] = []
        self._pending_timing: list[dict[str, np.ndarray]] = []
        self._pending_latency: list[Any] = []
        self._rows_done = 0  # rows taken from the core so far
        self._rows_flushed = 0
        self._next_status = site.opts.status_every
        self._seq = 0
        self._events_cursor = 0
        # (seq, payload) of the batches not sent yet (no viewer yet) and of the last ones sent
        self._backlog: list[tuple[int, bytes]] = []
        self._sent: collections.deque[tuple[int, bytes]] = collections.deque(maxlen=RESEND_BATCHES)
        self.resent = 0  # batches put again at the sync
        self.synced: bool | None = None  # whether the bridge confirmed the last batch
        self._columns = tuple(self.core.trace.columns)
        self._wall_offset_ns = time.time_ns() - time.monotonic_ns()

    def start_thread(self) -> None:
        self._thread = threading.Thread(
            target=self._loop, name=f"{self.site.role}-chores", daemon=True
        )
        self._thread.start()

    def stop_thread(self) -> None:
        if self._thread is not None:
            self._stopping = True
            self.wake.set()
            self._thread.join()
            self._thread = None

    def _loop(self) -> None:
        make_helper_realtime()
        passes = 0
        while True:
            self.wake.wait()
            self.wake.clear()
            if self._stopping:
                return
            self.run_pass()
            passes += 1
            if passes % PROMOTE_EVERY == 0:
                promote_threads()  # threads Zenoh started since

    def run_pass(self, *, flush: bool = False, final: bool = False) -> None:
        """Take what the control thread produced since the last pass and deal with it."""
        with self._lock:
            self._run_pass(flush, final)

    def _run_pass(self, flush: bool, final: bool) -> None:
        site, core = self.site, self.core
        rows = core.trace.drain()
        data = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(self._columns))
        first = self._rows_done
        self._rows_done += len(rows)
        timing = site.timing.drain() if site.timing is not None else None
        latency = core.inbox.drain_latency()
        site.latency.add(_ns(latency))
        files = site.files
        if files is not None:
            self._pending.append(data)
            if timing is not None:
                self._pending_timing.append(timing)
            self._pending_latency.append(latency)
        if self.telemetry_pub is not None:
            self._send_telemetry(first, data, timing, final)
        every = site.opts.flush_every
        if files is not None and (flush or self._rows_done - self._rows_flushed >= every):
            self._flush(files)
        if core.k >= self._next_status:
            site.publish_status(self.status_pub)
            self._next_status = core.k + site.opts.status_every

    def _flush(self, files: _Files) -> None:
        rows = np.concatenate(self._pending) if self._pending else None
        timing = None
        if self._pending_timing:
            timing = {
                n: np.concatenate([t[n] for t in self._pending_timing])
                for n in self._pending_timing[0]
            }
        latency = [x for chunk in self._pending_latency for x in chunk]
        files.write(rows, timing, latency)
        self._pending, self._pending_timing, self._pending_latency = [], [], []
        self._rows_flushed = self._rows_done

    def report(self) -> dict[str, Any] | None:
        """The telemetry part of the site report (None: no viewer telemetry)."""
        if self.telemetry_pub is None:
            return None
        return {"batches": self._seq, "resent": self.resent, "synced": self.synced}

    def sync(self, session: zenoh.Session, timeout_s: float = SYNC_TIMEOUT_S) -> bool:
        """Before leaving: until the viewer bridge holds this site's last batch (a put still
        queued when the session closes is lost), at most timeout_s; a bridge that only now
        listens first gets the batches held for it. A kept batch the bridge still lacks
        RESEND_AFTER_S after its put (dropped on the way) is put again, with the wait doubled
        each time. The outcome is kept in `synced` for the site report."""
        self.synced = self._sync(session, timeout_s)
        return self.synced

    def _sync(self, session: zenoh.Session, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        pub = self.telemetry_pub
        assert pub is not None
        while self._backlog and time.monotonic() < deadline:
            if pub.matching_status.matching:
                self._flush_backlog()
            else:
                time.sleep(0.01)  # a poll of the match, bounded by the deadline
        kept = dict(self._sent)
        # when each kept batch may be put again
        due = dict.fromkeys(kept, time.monotonic() + RESEND_AFTER_S)
        wait = dict.fromkeys(kept, RESEND_AFTER_S)
        since = min(kept, default=self._seq)
        ask = encode_sync_query(self.site.role, self.core.boot_ns, since)
        key = self.site.keys.telemetry_sync
        while time.monotonic() < deadline:
            for reply in session.get(
                key, payload=ask, timeout=max(0.05, deadline - time.monotonic())
            ):
                if reply.ok is None:
                    continue
                try:
                    newest, missing = decode_sync_reply(reply.ok.payload.to_bytes())
                except ProtocolError:
                    continue
                lacking = lacking_batches(kept, newest, missing)
                if not lacking:
                    return True
                now = time.monotonic()
                for seq in lacking:
                    if now >= due[seq]:
                        pub.put(kept[seq])
                        wait[seq] *= 2
                        due[seq] = now + wait[seq]
                        self.resent += 1
            time.sleep(0.01)
        log.warning(
            "%s: the viewer bridge did not confirm the last telemetry batch", self.site.role
        )
        return False

    def _send_telemetry(
        self, first: int, data: np.ndarray, timing: dict[str, np.ndarray] | None, final: bool
    ) -> None:
        """The rows and events in batches of at most TELEMETRY_MAX_ROWS rows (the events with
        the first, `final` on the last); held back (bounded) while nobody listens."""
        events, self._events_cursor = self.core.events_since(self._events_cursor)
        wall = None
        if timing is not None and len(timing["start_ns"]) == len(data):
            wall = (timing["start_ns"] + self._wall_offset_ns).astype("<i8")
        if not len(data) and not events and not final:
            return
        rows = data.astype("<f8")
        starts = range(0, max(len(rows), 1), TELEMETRY_MAX_ROWS)
        for i in starts:
            last = i == starts[-1]
            chunk = slice(i, i + TELEMETRY_MAX_ROWS)
            batch = Telemetry(
                self.site.role, self.core.boot_ns, self._seq, first + i, self._columns,
                rows[chunk].tobytes(), None if wall is None else wall[chunk].tobytes(),
                (tuple(events) or None) if i == 0 else None, None, (final and last) or None,
            )  # fmt: skip
            self._backlog.append((self._seq, encode(batch)))
            self._seq += 1
        pub = self.telemetry_pub
        assert pub is not None
        if not pub.matching_status.matching:
            del self._backlog[:-MAX_TELEMETRY_BACKLOG]
            return
        # a bridge that just came gets the held batches a few at a time: all at once, they
        # queue on the link ahead of the state samples (a 20-60 ms gap at the slave)
        self._flush_backlog(BACKLOG_BATCHES_PER_PASS)

    def _flush_backlog(self, limit: int | None = None) -> None:
        """Put the held batches, oldest first: at most `limit` of them (None: all)."""
        pub = self.telemetry_pub
        assert pub is not None
        n = len(self._backlog) if limit is None else min(limit, len(self._backlog))
        for seq, payload in self._backlog[:n]:
            pub.put(payload)
            self._sent.append((seq, payload))
        del self._backlog[:n]


class _Lockstep:
    """Lockstep ticks driven from the Zenoh callbacks, with no thread hand-off per tick.

    Tick k: publish the state at t_k; then, via the relay, wait for the grant of tick k and
    apply the states it carries (its running count must match); direct, wait for the peer's
    tick-k state; then step. Every message is applied at t_k = k·dt, as the in-process engine
    does. The callbacks take one lock, so the core is never entered twice.
    """

    def __init__(
        self,
        site: Site,
        out_pub: zenoh.Publisher,
        status_pub: zenoh.Publisher,
        n_ticks: int,
        relay: bool,
    ) -> None:
        self.site = site
        self.core = site.core
        self.out_pub = out_pub
        self.status_pub = status_pub
        self.n_ticks = n_ticks
        self.relay = relay
        self.dt_ns = site.cfg.run.dt_ns
        self.wait = LockstepWait()
        self.started = False
        self.granted: int | None = None  # delivered count of the current tick's grant
        self._backlog: list[tuple[bytes, bytes | None]] = []

    def on_data(self, payload: bytes, attachment: bytes | None) -> None:
        with self.wait.lock:
            if self.wait.done.is_set():
                return
            if not self.started:
                self._backlog.append((payload, attachment))
                return
            self.core.receive(payload, self.core.k * self.dt_ns, attachment)
            self.site.received += 1
            self._advance()

    def on_grant(self, payload: bytes, attachment: bytes | None = None) -> None:
        with self.wait.lock:
            if self.wait.done.is_set():
                return
            # with keys, a grant not signed by the session's relay is counted and dropped
            if not self.site._auth.check_grant(payload, attachment):
                return
            try:
                grant = decode(payload, Grant)
            except ProtocolError as exc:
                self.wait.fail(f"{self.site.role}: undecodable grant ({exc})")
                return
            if grant.tick != self.core.k:
                self.wait.fail(
                    f"{self.site.role}: grant of tick {grant.tick} in tick {self.core.k}"
                )
                return
            now = self.core.k * self.dt_ns
            for state, attachment in grant.states or ():
                self.core.receive(state, now, attachment)
                self.site.received += 1
            self.granted = grant.delivered
            self._advance()

    def _ready(self) -> bool:
        if self.relay:
            return self.granted is not None and self.site.received >= self.granted
        latest = self.core.inbox.latest
        return latest is not None and latest.seq >= self.core.k

    def _advance(self) -> None:
        """Step every tick that is complete (at most one per message, normally)."""
        core, site = self.core, self.site
        chores = site.chores
        assert chores is not None
        while self._ready():
            core.step()
            self.granted = None
            self.wait.progress()
            k = core.k
            if k % TELEMETRY_EVERY == 0:
                chores.run_pass()
            if k >= self.n_ticks:
                self.wait.done.set()
                return
            site.publish_state(self.out_pub, k * self.dt_ns)

    def run(self, stop: StopFlag, timeout_s: float) -> None:
        """Publish tick 0, then wait (signals stay responsive) until the last tick is done."""
        with self.wait.lock:
            self.started = True
            self.site.publish_state(self.out_pub, 0)
            backlog, self._backlog = self._backlog, []
            for payload, attachment in backlog:
                self.core.receive(payload, 0, attachment)
                self.site.received += 1
            self._advance()
        what = "grant" if self.relay else f"{self.site.peer} state"
        self.wait.wait(
            stop,
            timeout_s,
            lambda: f"{self.site.role}: no {what} for tick {self.core.k} within {timeout_s:g} s",
        )


def run_site(
    cfg: Config, opts: SiteOptions, make_core: CoreFactory, stop: threading.Event | None = None
) -> SiteReport:
    """Run one site to completion (or until stopped); the entry point tests can call."""
    return Site(cfg, opts, make_core, stop).run()


def build_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """The command line of a site program."""
    from telerehab_runtime.options import add_config_args, add_run_args, add_zenoh_args

    p = argparse.ArgumentParser(prog=prog, description=description)
    add_config_args(p)
    add_zenoh_args(p, "auto (peer when listening, client otherwise)")
    add_run_args(p, site=True)
    return p


def site_main(
    role: str,
    make_core: CoreFactory,
    description: str,
    argv: list[str] | None = None,
    *,
    announce_start: bool = False,
) -> int:
    """A site program's `main`: parse its command line, build its core, run it."""
    from telerehab_runtime.options import (
        process_options,
        resolve_config,
        run_process_main,
        session_key,
    )

    prog = f"telerehab-{role}"

    def build(args: argparse.Namespace) -> Callable[[], Any]:
        cfg = resolve_config(args)
        opts = SiteOptions(
            **process_options(args, role, "auto"),
            direct=args.direct,
            key=session_key(args),
            announce_start=announce_start,
            expect_viewer=args.expect_viewer,
        )
        return lambda: run_site(cfg, opts, make_core)

    return run_process_main(prog, argv, build_parser(prog, description), build)
