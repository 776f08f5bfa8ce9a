"""The netem relay process: Zenoh in, the pure channel model, Zenoh out; nothing else.

It subscribes to what each site sends (`m2s/tx`, `s2m/tx`) and republishes what the other
site receives (`m2s/rx`, `s2m/rx`), forwarding payload and attachment bytes unchanged (it
holds no session key). Impairments come from `netem.pair.ChannelPair`, the same seeded model
the in-process engine uses.

With a relay key (`--key-file relay.key`) it takes part in the start handshake, drops (and
counts) state samples whose hop tag does not verify, signs its grants and the replies to its
queries, and obeys only queries signed with that key (telerehab_runtime/control_auth.py).

- realtime: each arriving message enters its channel at its arrival time (monotonic ns);
  what is due at once is forwarded from the Zenoh callback, the rest by a timer loop that
  sleeps to the next due time and spins its last 200 µs.
- lockstep: the relay is the clock. For tick k it waits for both sites' tick-k states, pushes
  them at t_k = k·dt, forwards what is due at t_k, then grants tick k to each site with the
  running count of messages forwarded to it.

Live reconfiguration and statistics are Zenoh queryables (`netem/config`, `netem/stats`);
`--no-live-config` refuses every change.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from common.config import Config, config_to_dict
from common.errors import AuthError, NetemSpecError, ProtocolError, TransportError
from common.protocol import (
    DIRECTIONS,
    Grant,
    Keys,
    MasterState,
    SlaveState,
    Telemetry,
    decode,
    encode,
)
from netem.pair import ChannelPair
from telerehab_runtime.control_auth import RelayAuth
from telerehab_runtime.files import parse_netem_text, write_metrics
from telerehab_runtime.lockstep import LockstepWait, StopFlag, Stopped
from telerehab_runtime.options import ProcessOptions
from telerehab_runtime.realtime import (
    cpus_awake,
    helper_priority,
    make_helper_realtime,
    make_realtime,
    promote_threads,
    set_helpers_priority,
)
from telerehab_runtime.session import Member

log = logging.getLogger(__name__)

# realtime timer loop: it spins (yielding the GIL) this long before a due time, sleeps at most
# MAX_SLEEP_NS at a time, and samples its statistics for Rerun every VIZ_PERIOD_NS [ns]
SPIN_NS = 200_000
MAX_SLEEP_NS = 10_000_000
VIZ_PERIOD_NS = 100_000_000
# lockstep: how often (ticks) it checks whether anyone subscribes to .../rx and samples its
# statistics for the recording
OBSERVE_EVERY = 100
# one statistics row for viewers (telemetry, and netem.json's samples in lockstep)
NETEM_COLUMNS = (
    "t_s",
    *(
        f"{d}_{q}"
        for d in DIRECTIONS
        for q in ("latency_p50_ms", "delivered", "dropped", "in_flight")
    ),
)

_SENDER = {"m2s": "master", "s2m": "slave"}
_RECEIVER = {"m2s": "slave", "s2m": "master"}
_RECORD = {"m2s": MasterState, "s2m": SlaveState}


@dataclass(frozen=True, slots=True, kw_only=True)
class RelayOptions(ProcessOptions):
    """How the relay runs, beyond what every process shares (its Zenoh session is normally a
    router: the sites reach each other through it)."""

    # realtime: how long to keep going after both sites have left [s]
    linger_s: float = 0.5
    # the relay key (None: no authentication); never the session key
    key: bytes | None = None
    # whether `netem/config` may change the settings while it runs
    live_config: bool = True


class Relay:
    """One relay: both channels, the Zenoh entities and the loop of its clock."""

    def __init__(self, cfg: Config, opts: RelayOptions, stop: threading.Event | None = None):
        self.cfg = cfg
        self.opts = opts
        self.keys = Keys(opts.session)
        self.pair = ChannelPair(cfg.network.m2s, cfg.network.s2m, cfg.run.seed)
        self.boot_ns = time.time_ns()
        self._auth = RelayAuth(opts.key, self.keys, boot=self.boot_ns, live_config=opts.live_config)
        self._stop = StopFlag(stop)
        self.stop = self._stop.event
        # lockstep steps under this lock; realtime forwards under it too
        self._wait = LockstepWait()
        self._lock = self._wait.lock
        self._wake = threading.Condition(self._lock)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.forwarded = {d: 0 for d in DIRECTIONS}
        self.foreign = {d: 0 for d in DIRECTIONS}
        self.events: list[dict[str, Any]] = []
        self.tick = 0
        self._events_pub: zenoh.Publisher | None = None
        # lockstep state, guarded by _lock
        self._have = {d: False for d in DIRECTIONS}
        self._delivered = {"master": 0, "slave": 0}
        self._grants: dict[str, zenoh.Publisher] = {}
        # statistics rows for viewers: telemetry in realtime, kept for the recording in lockstep
        self._telemetry_pub: zenoh.Publisher | None = None
        self._telemetry_seq = 0
        self.samples: list[list[float]] = []
        # per direction, the deliveries counted at the last statistics row
        self._sampled_count = {d: 0 for d in DIRECTIONS}
        # the due time the realtime timer loop sleeps towards (0 while it is awake)
        self._timer_target = 0
        # lockstep: whether anyone subscribes to each .../rx key
        self._observed = {d: True for d in DIRECTIONS}

    # -- forwarding -------------------------------------------------------------------------

    def _forward(self, direction: str, items: list[tuple[bytes, bytes | None]]) -> None:
        pub = self._pubs[direction]
        for payload, attachment in items:
            pub.put(payload, attachment=attachment)  # None: no attachment
        self.forwarded[direction] += len(items)

    def _on_realtime(self, direction: str) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            make_helper_realtime()
            att = sample.attachment
            payload = sample.payload.to_bytes()
            att_bytes = att.to_bytes() if att is not None else None
            with self._lock:
                if not self._auth.check_state(direction, payload, att_bytes):
                    return  # not from the site (no or bad hop tag, a replay): counted
                now = time.monotonic_ns()
                self.pair.push(direction, payload, att_bytes, now)
                due = self.pair.pop_due(direction, now)
                self._forward(direction, due)
                # wake the timer only when this message is due before what it sleeps towards:
                # waking it for every arrival costs the GIL and the lock for nothing
                nxt = self.pair.next_due_ns()
                if nxt is not None and nxt < self._timer_target:
                    self._wake.notify()

        return callback

    def _on_lockstep(self, direction: str) -> Callable[[zenoh.Sample], None]:
        """Lockstep runs in the Zenoh callbacks: the arrival that completes tick k pushes,
        forwards and grants, with no thread hand-off on the critical path."""

        def callback(sample: zenoh.Sample) -> None:
            att = sample.attachment
            payload = sample.payload.to_bytes()
            with self._lock:
                att_bytes = att.to_bytes() if att is not None else None
                if self._auth.check_state(direction, payload, att_bytes):
                    self._lockstep_arrival(direction, payload, att_bytes)

        return callback

    def _lockstep_arrival(self, direction: str, payload: bytes, attachment: bytes | None) -> None:
        if self._wait.done.is_set():
            return
        k = self.tick
        now = k * self.cfg.run.dt_ns
        self.pair.push(direction, payload, attachment, now)
        try:
            msg = decode(payload, _RECORD[direction])
        except ProtocolError:
            self.foreign[direction] += 1  # not a site's state: traffic, but no tick
            return
        if msg.seq != k:
            self._wait.fail(f"netem: {_SENDER[direction]} sent tick {msg.seq} during tick {k}")
            return
        self._have[direction] = True
        if not all(self._have.values()):
            return
        if k % OBSERVE_EVERY == 0:
            # observers of .../rx get the states too; nobody listening, no puts (checked
            # now and then: a put costs as much as the rest of a tick)
            self._observed = {d: pub.matching_status.matching for d, pub in self._pubs.items()}
            self._sample(now * 1e-9)
        grants = {}
        for d in DIRECTIONS:
            due = self.pair.pop_due(d, now)
            if self._observed[d]:
                self._forward(d, due)
            else:
                self.forwarded[d] += len(due)
            receiver = _RECEIVER[d]
            self._delivered[receiver] += len(due)
            grants[receiver] = due
        self._have = {d: False for d in DIRECTIONS}
        self._wait.progress()
        self.tick = k + 1
        # one message per site per tick: the grant carries the states delivered with it
        for role, pub in self._grants.items():
            grant = encode(Grant(k, self._delivered[role], tuple(grants[role])))
            pub.put(grant, attachment=self._auth.grant_attachment(role, k, grant))
        if self.tick >= self.cfg.run.n_ticks:
            self._wait.done.set()

    def _sample(self, sim_time_s: float) -> None:
        """One row of each direction's statistics for viewers (call with the lock held):
        realtime, a telemetry batch; lockstep, kept for the recording made after the run."""
        row = [sim_time_s]
        for d in DIRECTIONS:
            channel = self.pair.channels[d]
            s = channel.stats(samples=False)
            # the latency of what was delivered since the last row: a live figure, and cheap
            # (the whole run's percentiles sorted up to 2 x 2^21 samples under the lock every
            # 100 ms: the link's lag p99 crept from 2 to 17 ticks over 10 minutes)
            recent = channel.recent_latency_ns(s.latency_count - self._sampled_count[d])
            self._sampled_count[d] = s.latency_count
            p50 = np.median(np.frombuffer(recent, dtype=np.int64)) / 1e6 if recent else math.nan
            row += [float(p50), s.delivered, s.dropped, s.in_flight]
        if self._telemetry_pub is None:
            self.samples.append(row)
            return
        # a viewer logs the settings when they change (a reconfiguration shows there)
        batch = Telemetry(
            "netem", self.boot_ns, self._telemetry_seq, self.tick, NETEM_COLUMNS,
            np.asarray(row, dtype="<f8").tobytes(), None, None, tuple(self.settings().items()),
            None,
        )  # fmt: skip
        self._telemetry_seq += 1
        self._telemetry_pub.put(encode(batch))

    # -- control ----------------------------------------------------------------------------

    def settings(self) -> dict[str, Any]:
        """The current netem settings per direction."""
        return {d: self.pair.specs[d].to_text() for d in DIRECTIONS}

    def stats(self) -> dict[str, Any]:
        """Live statistics: per direction counters, latency and settings; the tick."""
        with self._lock:
            per_dir = self.pair.stats()
            for d in DIRECTIONS:
                per_dir[d]["forwarded"] = self.forwarded[d]
                per_dir[d]["foreign"] = self.foreign[d]
        return {
            "session": self.opts.session,
            "clock": self.opts.clock,
            "tick": self.tick,
            **per_dir,
            # authentication on, and the control messages accepted and rejected so far
            "auth": self._auth.report(),
        }

    def reconfigure(self, request: dict[str, Any]) -> dict[str, Any]:
        """Apply {"m2s": SPEC, "s2m": SPEC} (either may be absent); all or nothing."""
        unknown = set(request) - set(DIRECTIONS)
        if unknown:
            raise NetemSpecError(f"netem set: unknown direction(s) {sorted(unknown)}; use m2s, s2m")
        specs = {d: parse_netem_text(str(text), f"netem set --{d}") for d, text in request.items()}
        with self._lock:
            for d, spec in specs.items():
                self.pair.reconfigure(d, spec)
            event = {"tick": self.tick, "t_mono_ns": time.monotonic_ns(), **self.settings()}
            self.events.append(event)
        log.info("netem reconfigured at tick %d: %s", self.tick, self.settings())
        if self._events_pub is not None:
            self._events_pub.put(json.dumps({"role": "netem", "event": "reconfigured", **event}))
        return self.settings()

    def _serve_query(
        self, query: zenoh.Query, channel: str, key: str, answer: Callable[[bytes], Any]
    ) -> None:
        """Check a query (with keys: signed with the relay key, fresh), answer it; the reply
        is signed and bound to the request. A refused query is a reply error, counted."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        att = query.attachment.to_bytes() if query.attachment is not None else None
        try:
            ids = self._auth.check_query(channel, key, payload, att, time.time_ns())
        except AuthError as exc:
            log.warning("netem: %s query refused: %s", channel, exc.reason)
            query.reply_err(json.dumps({"error": exc.detail or exc.reason}))
            return
        try:
            body = answer(payload)
        except (NetemSpecError, ValueError) as exc:
            body = {"error": str(exc)}
            if ids is None:  # no keys: a reply error, as it always was
                query.reply_err(json.dumps(body))
                return
        text = json.dumps(body).encode()
        reply_att = self._auth.reply_attachment(key, ids, text)
        if reply_att is None:
            query.reply(key, text)
        else:
            query.reply(key, text, attachment=reply_att)

    def _config_answer(self, payload: bytes) -> dict[str, Any]:
        if not payload:
            return self.settings()
        if not self.opts.live_config:
            self._auth.tally.bad("netem/config", "live_config_off")
            raise NetemSpecError(
                "netem set: this relay was started with --no-live-config: its settings cannot "
                "change while it runs"
            )
        request = json.loads(payload)
        if not isinstance(request, dict):
            raise NetemSpecError('netem set: expected a JSON object like {"m2s": "delay 50ms"}')
        return self.reconfigure(request)

    def _on_config_query(self, query: zenoh.Query) -> None:
        self._serve_query(query, "netem/config", self.keys.netem_config, self._config_answer)

    def _on_stats_query(self, query: zenoh.Query) -> None:
        self._serve_query(query, "netem/stats", self.keys.netem_stats, lambda _p: self.stats())

    # -- the run ----------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Serve the session until the run ends; returns (and writes) the relay's metrics."""
        self._stop.install()
        opts = self.opts
        lockstep = opts.clock == "lockstep"
        started = time.perf_counter()
        error = None
        with Member.join(opts.zenoh, self.keys, "netem", self._auth.hello) as member:
            self._serve(member, lockstep)
            try:
                if lockstep:
                    self._wait.wait(self._stop, opts.peer_timeout_s, self._stalled)
                else:
                    self._run_realtime(member)
            except Stopped:
                log.warning("netem: stopped by %s at tick %d", self._stop.name, self.tick)
            except TransportError as exc:
                error = str(exc)
                log.error("%s", exc)
            member.leave()
        metrics = {
            "schema": "telerehab.netem/1",
            "role": "netem",
            "session": opts.session,
            "clock": opts.clock,
            "ticks": self.tick,
            "error": error,
            "wall_s": time.perf_counter() - started,
            "stats": self.stats(),
            "events": self.events,
            "samples": {"columns": NETEM_COLUMNS, "rows": self.samples},
            "auth": self._auth.report(),
            "config": config_to_dict(self.cfg),
        }
        if opts.out_dir is not None:
            opts.out_dir.mkdir(parents=True, exist_ok=True)
            write_metrics(opts.out_dir / "netem.json", metrics)
        if error is not None and not self.stop.is_set():
            raise TransportError(error)
        return metrics

    def _serve(self, member: Member, lockstep: bool) -> None:
        """Declare the relay's Zenoh entities, say ready, and wait for both sites."""
        session, opts = member.session, self.opts
        # lockstep must not lose a sample; in realtime a stalled peer must not stall us
        block = zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP
        self._pubs = {
            "m2s": session.declare_publisher(self.keys.m2s_rx, congestion_control=block),
            "s2m": session.declare_publisher(self.keys.s2m_rx, congestion_control=block),
        }
        self._events_pub = session.declare_publisher(self.keys.events)
        if not lockstep:
            self._telemetry_pub = session.declare_publisher(
                self.keys.telemetry("netem"), congestion_control=zenoh.CongestionControl.DROP
            )
        if lockstep:
            self._grants = {
                role: session.declare_publisher(self.keys.grant(role), congestion_control=block)
                for role in ("master", "slave")
            }
        on = self._on_lockstep if lockstep else self._on_realtime
        session.declare_subscriber(self.keys.m2s_tx, on("m2s"))
        session.declare_subscriber(self.keys.s2m_tx, on("s2m"))
        session.declare_queryable(self.keys.netem_config, self._on_config_query)
        session.declare_queryable(self.keys.netem_stats, self._on_stats_query)
        settings = self.settings()
        member.ready(
            clock=opts.clock,
            listen=",".join(opts.zenoh.listen) or "-",
            m2s=settings["m2s"] or "none",
            s2m=settings["s2m"] or "none",
            **self._auth.ready_fields(),
        )
        # lockstep hands the states over in the grants; realtime puts them on .../rx
        needed = self._grants.values() if lockstep else self._pubs.values()
        member.wait_for(("master", "slave"), needed, opts.peer_timeout_s, self.stop)

    def _stalled(self) -> str:
        """What a lockstep tick still waits for (called with the lock held)."""
        missing = [_SENDER[d] for d, ok in self._have.items() if not ok]
        return (
            f"netem: no tick-{self.tick} state from {missing} within {self.opts.peer_timeout_s:g} s"
        )

    def _run_realtime(self, member: Member) -> None:
        # the CPUs poll while idle (where permitted): an idle vCPU wakes late
        with cpus_awake(self.opts.cpus_awake and self.opts.rt_priority > 0):
            self._realtime_loop(member)

    def _realtime_loop(self, member: Member) -> None:
        if make_realtime(self.opts.rt_priority):
            # the threads running the callbacks forward what is due at once: helpers
            set_helpers_priority(helper_priority(self.opts.rt_priority))
            promote_threads()
        t0 = time.monotonic_ns()
        dt_ns = self.cfg.run.dt_ns
        gone_since: int | None = None
        next_viz = t0
        while not self.stop.is_set():
            with self._lock:
                now = time.monotonic_ns()
                for d in DIRECTIONS:
                    due = self.pair.pop_due(d, now)
                    if due:
                        self._forward(d, due)
                self.tick = (now - t0) // dt_ns
                if now >= next_viz:
                    self._sample((now - t0) * 1e-9)
                    next_viz = now + VIZ_PERIOD_NS
                    promote_threads()  # threads Zenoh started since (cheap: a /proc listing)
                nxt = self.pair.next_due_ns()
                wait_ns = MAX_SLEEP_NS if nxt is None else nxt - now - SPIN_NS
                if wait_ns > 0:
                    self._timer_target = 1 << 62 if nxt is None else nxt
                    self._wake.wait(timeout=min(wait_ns, MAX_SLEEP_NS) * 1e-9)
                    self._timer_target = 0
                    nxt = None  # woken early or near the due time: look again from the top
            if nxt is not None:
                # the last SPIN_NS: spin, yielding the GIL so the callbacks can stamp arrivals
                while time.monotonic_ns() < nxt:
                    time.sleep(0)
            if not (member.alive("master") or member.alive("slave")):
                gone_since = gone_since or time.monotonic_ns()
                if time.monotonic_ns() - gone_since > self.opts.linger_s * 1e9:
                    break
            else:
                gone_since = None


def build_parser() -> argparse.ArgumentParser:
    """The relay's command line."""
    from telerehab_runtime.options import add_config_args, add_run_args, add_zenoh_args

    p = argparse.ArgumentParser(
        prog="telerehab-netem",
        description="The netem relay of a telerehab session: forwards master -> slave and "
        "slave -> master samples through a seeded impairment model with tc netem's vocabulary.",
        epilog='Example: telerehab-netem -l tcp/0.0.0.0:7447 --m2s "delay 50ms 5ms '
        'distribution normal loss 2%" --s2m "delay 80ms"',
    )
    add_config_args(p)
    p.add_argument("--m2s", metavar="SPEC", help="master -> slave impairment (network.m2s)")
    p.add_argument("--s2m", metavar="SPEC", help="slave -> master impairment (network.s2m)")
    p.add_argument(
        "--no-live-config",
        action="store_true",
        help="refuse every `telerehab netem set` while it runs (the settings stay as started)",
    )
    add_zenoh_args(p, "router")
    add_run_args(p, site=False)
    return p


def relay_main(argv: list[str] | None = None) -> int:
    """`python -m netem`."""
    from telerehab_runtime.options import (
        process_options,
        relay_key,
        resolve_config,
        run_process_main,
        with_netem_args,
    )

    def build(args: argparse.Namespace) -> Callable[[], Any]:
        cfg = with_netem_args(resolve_config(args), args)
        opts = RelayOptions(
            **process_options(args, "netem", "router"),
            key=relay_key(args),
            live_config=not args.no_live_config,
        )
        relay = Relay(cfg, opts)
        return relay.run

    return run_process_main("telerehab-netem", argv, build_parser(), build)
