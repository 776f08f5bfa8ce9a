"""`telerehab viz`: the viewer bridge. It subscribes to the telemetry the sites and the relay
publish (batches of trace rows, events, link statistics; docs/PROTOCOL.md) and logs it into one
Rerun recording, so that no Rerun call ever runs in a control process.

It can run on any host that reaches the session's Zenoh network. `telerehab run` starts one by
default (saving OUT/run.rrd); on two hosts, start it wherever the viewer is:

    telerehab viz --session clinic1 -e tcp/10.0.0.2:7447 --config run.toml --rerun spawn
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np
import zenoh

from common.config import Config
from common.errors import ProtocolError
from common.protocol import (
    DIRECTIONS,
    Keys,
    SeqWindow,
    Telemetry,
    decode,
    decode_sync_query,
    encode_sync_reply,
)
from common.trajectory import patient_rest_point
from telerehab.viz.spill import SpillQueue
from telerehab_runtime.files import load_trajectory
from telerehab_runtime.lockstep import StopFlag
from telerehab_runtime.session import Member
from telerehab_runtime.transport import ZenohOptions

if TYPE_CHECKING:
    from telerehab.viz.logger import RerunSpec

log = logging.getLogger(__name__)

# after a stop request, how long to wait for every sender's final batch [s]
FINAL_WAIT_S = 3.0
# with no stop request: how long after every sender has left the bridge keeps going [s]
LINGER_S = 1.0
# rows are logged in blocks of at least this many per sender, or at least this often [s]: a
# Rerun send per 10-row batch would cost more than the rows
LOG_ROWS = 100
LOG_PERIOD_S = 0.1
# into a file (--rerun save), in blocks of 1 s: a viewer can follow the file as it grows,
# and the bigger chunks make it a third smaller than 0.1 s blocks (0.84 instead of 1.29 MB
# per second of run) and quicker to load
SAVE_LOG_ROWS = 1000
SAVE_LOG_PERIOD_S = 1.0
SITES = ("master", "slave")
# the most batches waiting in memory to be logged, showing a viewer: ~10 s of both sites'
# telemetry (5.6-6.9 kB a batch decoded, ~13 MB). A bridge short of CPU falls behind (on a VM
# running at a third of its speed: 5 700 batches in the first 30 s of a run, 8 000 and more in
# a 10-minute one, until it caught up); past this it drops the oldest, so that what it shows
# stays current. Saving a recording, it keeps at most MAX_QUEUE_SAVING in memory and the newer
# ones in temporary files beside it, up to MAX_SPILL_BYTES, and logs them in order once it has
# caught up, so that the file holds the whole run (nobody watches it live: its memory may as
# well stay small). Both count what they do ("behind", "spilled"); the sites' trace files hold
# every row anyway.
MAX_QUEUE = 2048
MAX_QUEUE_SAVING = 256
# the most waiting on disk [bytes]: ~20 minutes of both sites' telemetry (3.3-4.2 kB a batch)
MAX_SPILL_BYTES = 1 << 30
# rejected payloads described in the summary (key, size, reason; the first ones)
MAX_REJECTED_EXAMPLES = 5
# how the bridge's last line, its summary as JSON, starts
SUMMARY_PREFIX = "telerehab-viz summary: "


class Bridge:
    """Telemetry in, Rerun out."""

    def __init__(
        self,
        cfg: Config,
        spec: RerunSpec,
        *,
        session: str,
        zenoh_opts: ZenohOptions,
        run_id: str,
        relay: bool = True,
        stop: threading.Event | None = None,
    ) -> None:
        self.cfg = cfg
        self.keys = Keys(session)
        self.zenoh_opts = zenoh_opts
        self._stop = StopFlag(stop)
        self._viewer = (spec, session, run_id, relay)
        saved = spec.mode == "save"
        self.log_rows = SAVE_LOG_ROWS if saved else LOG_ROWS
        self.log_period_s = SAVE_LOG_PERIOD_S if saved else LOG_PERIOD_S
        # the recording, opened once the bridge listens (`_open_recording`)
        self.viz: Any = None
        self._energy: Any = None
        self._last_row_t: dict[str, float] = {}
        self._last_safety: float | None = None
        # (a Condition's wait, as in queue.Queue: CPython 3.11's SimpleQueue.get(timeout=...)
        # waits forever once a signal handler has run past its deadline)
        self._queue: SpillQueue[Telemetry] = SpillQueue(
            MAX_QUEUE_SAVING if saved else MAX_QUEUE,
            load=lambda payload: decode(payload, Telemetry),
            spill_dir=spec.path.parent if saved and spec.path is not None else None,
            max_spill_bytes=MAX_SPILL_BYTES,
        )
        # which batches are held (queued or logged) per (sender, boot): duplicates are
        # dropped, and telemetry_sync tells a leaving site what to send again
        self._held: dict[tuple[str, int], SeqWindow] = {}
        self._seq_lock = threading.Lock()
        self.batches: Counter[str] = Counter()
        self.rows: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        # the first rejected payloads: where they came from and why (for a bug report)
        self.rejected_examples: list[dict[str, Any]] = []
        self.finals: set[str] = set()
        self._settings: dict[str, str] = {}
        self.duplicates: Counter[str] = Counter()
        # rows waiting to be logged, per sender: (columns, rows, wall_ns or None) blocks
        self._pending: dict[str, list[tuple[tuple[str, ...], np.ndarray, np.ndarray | None]]] = {}
        # the rows in each sender's pending blocks (kept, not summed per batch: a bridge that
        # catches up 1 000-row blocks of 10-row batches would add 100 lengths a batch)
        self._pending_rows: Counter[str] = Counter()
        # when each sender's rows were last logged [s, monotonic]
        self._last_log: dict[str, float] = {}
        # the longest the queue of batches waiting to be logged got (falling behind shows here)
        self.max_queue = 0
        # per sender: batches dropped unlogged while the queue was full (with a viewer, the
        # oldest; saving, those the disk would not take: past MAX_SPILL_BYTES, or full)
        self.behind: Counter[str] = Counter()
        # per sender: batches that waited in the spill files (logged, later)
        self.spilled: Counter[str] = Counter()
        self._count_lock = threading.Lock()

    def _open_recording(self) -> None:
        """The Rerun side, once the bridge has joined the session: Rerun takes ~1 s of CPU to
        import and open, and a process that joins while the sites tick holds their link up
        (the relay, a Zenoh router, takes it in); the launcher starts the bridge first, so
        it joins while the others start up. What arrives meanwhile waits in the queue."""
        from telerehab.viz.logger import ChannelEnergyMeter, RerunLogger, RunKind

        spec, session, run_id, relay = self._viewer
        cfg = self.cfg
        kind = RunKind.from_config(cfg, network=relay, live=True)
        # the link's energy needs both sites' rows, paired tick by tick as they come
        self._energy = ChannelEnergyMeter(cfg.run.dt_s) if kind.coupled else None
        self.viz = RerunLogger(
            spec,
            role="viz",
            session=session,
            run_id=run_id,
            wall_clock=True,
            H_true_kg=cfg.slave.H_true_kg,
            link_lengths_m=(cfg.arm.r1_m, cfg.arm.r2_m),
            rest_point_m=patient_rest_point(cfg, load_trajectory(cfg)),
            split_files=False,
            kind=kind,
            # the safety lane and its events from the slave's `safety` column, one per change
            safety_events_from_rows=True,
            # no RRD footer: it indexes every chunk, and the file sink holds that index in
            # memory until the end (~2.5 kB a chunk; in 0.1 s blocks the bridge grew by
            # 0.65 MB/s). The file is a whole RRD stream; `rerun rrd optimize` adds one.
            footer=False,
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            batch = decode(payload, Telemetry)
        except ProtocolError as exc:
            self._reject(str(sample.key_expr), payload, exc)
            return
        with self._seq_lock:
            key = (batch.role, batch.boot)
            window = self._held.get(key)
            if window is None:
                self._held[key] = SeqWindow(batch.seq)
            elif not window.take(batch.seq):
                self.duplicates[batch.role] += 1  # sent again at the sync, yet not lost
                return
        spilled, left_out = self._queue.put(batch, payload)
        with self._count_lock:  # (the callbacks may run on several threads at once)
            if spilled:
                if not self.spilled:
                    log.info(
                        "telerehab-viz: %d batches behind; the newer ones wait on disk beside "
                        "the recording (logged once the bridge has caught up)",
                        MAX_QUEUE_SAVING,
                    )
                self.spilled[batch.role] += 1
            if left_out is not None:
                if not self.behind:
                    log.warning(
                        "telerehab-viz: %d batches behind; dropping %s unlogged (the sites' "
                        "trace files are complete)",
                        self._queue.qsize(),
                        "the newest: the disk takes no more" if left_out is batch else "the oldest",
                    )
                self.behind[left_out.role] += 1
            self.max_queue = max(self.max_queue, self._queue.qsize())

    def _reject(self, key: str, payload: bytes, exc: ProtocolError) -> None:
        """Count a payload that is not a valid batch (dropped, never logged); describe the
        first ones, and warn once per reason."""
        if not self.rejected[exc.reason]:
            log.warning(
                "telerehab-viz: dropped a telemetry payload on %s (%d bytes): %s",
                key, len(payload), exc,
            )  # fmt: skip
        self.rejected[exc.reason] += 1
        if len(self.rejected_examples) < MAX_REJECTED_EXAMPLES:
            self.rejected_examples.append(
                {"key": key, "bytes": len(payload), "reason": exc.reason, "detail": exc.detail}
            )

    def _on_sync(self, query: zenoh.Query) -> None:
        """A sender asks which of its batches the bridge holds: the newest seq (-1: none)
        and the older ones, from `since` on, that it lacks."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            role, boot, since = decode_sync_query(payload)
        except ProtocolError as exc:
            query.reply_err(msgpack.packb(exc.detail))
            return
        with self._seq_lock:
            window = self._held.get((role, boot))
            newest, missing = window.lacking(since) if window is not None else (-1, ())
        query.reply(query.key_expr, encode_sync_reply(newest, missing))

    def run(self) -> dict[str, Any]:
        """Log what arrives until stopped (or until every sender has left); a summary."""
        self._stop.install()
        with Member.join(self.zenoh_opts, self.keys, "viz") as member:
            member.session.declare_subscriber(self.keys.telemetry("*"), self._on_sample)
            member.session.declare_queryable(self.keys.telemetry_sync, self._on_sync)
            member.ready(connect=",".join(self.zenoh_opts.connect) or "-")
            self._open_recording()
            seen: set[str] = set()
            gone_since: float | None = None
            while True:
                self._drain(timeout_s=0.05)
                self._log_due(time.monotonic())
                for role in (*SITES, "netem"):
                    if member.alive(role):
                        seen.add(role)
                if self._stop.is_set():
                    self._finish(seen)
                    break
                if seen and not any(member.alive(r) for r in seen):
                    gone_since = gone_since or time.monotonic()
                    if time.monotonic() - gone_since > LINGER_S:
                        self._drain(timeout_s=0.0)
                        self._log_all()
                        break
                else:
                    gone_since = None
            member.leave()
        if self.viz is not None:
            self.viz.close()
        self._queue.close()
        summary = {
            "batches": dict(self.batches),
            "rows": dict(self.rows),
            "rejected": dict(self.rejected),
            "rejected_examples": self.rejected_examples,
            # batches lost on the way (DROP congestion control) and never sent again
            "gaps": self.gaps(),
            "duplicates": dict(self.duplicates),
            "max_queue": self.max_queue,
            # batches dropped unlogged: showing a viewer, because the bridge was MAX_QUEUE
            # batches behind; saving, because the disk took no more
            "behind": dict(self.behind),
            # batches that waited on disk because it was behind, logged later, and the most
            # bytes that waited there at once
            "spilled": dict(self.spilled),
            "spill_max_bytes": self._queue.max_spill_bytes_used,
            # rows left out of the live E(t): their other site's batch never came
            "energy_unpaired": self._energy.unpaired if self._energy is not None else 0,
        }
        # one JSON line (the launcher reads it back from the bridge's output)
        print(f"{SUMMARY_PREFIX}{json.dumps(summary)}", flush=True)
        return summary

    def gaps(self) -> dict[str, int]:
        """Per sender: the batches it sent that the bridge does not hold (lost on the way)."""
        gaps: Counter[str] = Counter()
        with self._seq_lock:
            for (role, _), window in self._held.items():
                if window.missing:
                    gaps[role] += len(window.missing)
        return dict(gaps)

    def _finish(self, seen: set[str]) -> None:
        """Stopping: wait (bounded) for the final batch of every sender seen."""
        deadline = time.monotonic() + FINAL_WAIT_S
        wanted = seen & set(SITES)
        while not wanted <= self.finals and time.monotonic() < deadline:
            self._drain(timeout_s=0.05)
        self._drain(timeout_s=0.0)
        self._log_all()

    def _drain(self, timeout_s: float) -> None:
        try:
            payload = self._queue.get(timeout=timeout_s) if timeout_s else self._queue.get_nowait()
        except queue.Empty:
            return
        while True:
            self._handle(payload)
            try:
                payload = self._queue.get_nowait()
            except queue.Empty:
                return

    def _handle(self, batch: Telemetry) -> None:
        role = batch.role
        self.batches[role] += 1
        data = np.frombuffer(batch.rows, dtype="<f8").reshape(-1, len(batch.columns))
        self.rows[role] += len(data)
        if role == "netem":
            self._netem_settings(batch, data)
        if len(data):
            if role == "netem":  # the relay's rows carry no wall clock: when they came
                wall = np.full(len(data), time.time_ns(), dtype=np.int64)
            else:
                wall = None if batch.wall_ns is None else np.frombuffer(batch.wall_ns, dtype="<i8")
            self._pending.setdefault(role, []).append((batch.columns, data, wall))
            self._pending_rows[role] += len(data)
            if self._pending_rows[role] >= self.log_rows:
                self._log_pending(role)
        if len(data) and "t_s" in batch.columns:
            self._last_row_t[role] = float(data[-1, batch.columns.index("t_s")])
            if role == "slave" and "safety" in batch.columns:
                self._last_safety = float(data[-1, batch.columns.index("safety")])
        if role != "slave":  # the slave's events are its safety changes: read from its rows
            for t_s, text, level in batch.events or ():
                self.viz.log_event(f"{role}: {text}", level, sim_time_s=t_s)
        if batch.final:
            self.finals.add(role)
            if role == "slave":
                self._end_lane()

    def _log_pending(self, role: str) -> None:
        """One Rerun batch of a site's pending rows (blocks with the same columns joined)."""
        blocks = self._pending.pop(role, [])
        self._pending_rows[role] = 0
        while blocks:
            columns = blocks[0][0]
            same = [b for b in blocks if b[0] == columns]
            blocks = [b for b in blocks if b[0] != columns]
            data = np.concatenate([d for _, d, _ in same])
            cols: dict[str, Any] = {c: data[:, i] for i, c in enumerate(columns)}
            walls = [w for _, _, w in same]
            if all(w is not None for w in walls):
                cols["wall_ns"] = np.concatenate(walls)  # type: ignore[arg-type]
            if role == "netem":
                self._log_netem(cols)
                continue
            self.viz.log_rows(role, cols)
            if self._energy is not None:
                link = self._energy.update(**{role: cols})
                if len(link["t_s"]):
                    self.viz.log_rows("link", link)
        self._last_log[role] = time.monotonic()

    def _end_lane(self) -> None:
        """The slave always brakes at the end (STOPPED); at a normal end no row shows it."""
        from common.protocol import SAFETY_STATES

        self._log_pending("slave")
        last = self._last_safety
        if last is None or SAFETY_STATES[int(last)] == "STOPPED":
            return
        t_end = self._last_row_t.get("slave", 0.0) + self.cfg.run.dt_s
        self.viz.log_safety_transition(t_end, SAFETY_STATES[int(last)], "STOPPED", "end of run")

    def _log_due(self, now: float) -> None:
        """Log the rows of every sender that has waited log_period_s (the relay's 10 rows a
        second, say, while the sites' rows fill their blocks)."""
        for role in list(self._pending):
            if now - self._last_log.setdefault(role, now) >= self.log_period_s:
                self._log_pending(role)

    def _log_all(self) -> None:
        for role in list(self._pending):
            self._log_pending(role)

    def _log_netem(self, cols: dict[str, Any]) -> None:
        t = cols["t_s"]
        for d in DIRECTIONS:
            self.viz.log_network(
                d,
                t,
                cols[f"{d}_latency_p50_ms"],
                cols[f"{d}_delivered"],
                cols[f"{d}_dropped"],
                cols[f"{d}_in_flight"],
                wall_ns=cols["wall_ns"],
            )

    def _netem_settings(self, batch: Telemetry, data: np.ndarray) -> None:
        """The link's settings, when they change (a reconfiguration shows as an event)."""
        t_now = float(data[-1, batch.columns.index("t_s")]) if len(data) else None
        for d, text in batch.settings or ():
            if self._settings.get(d) != text:
                self._settings[d] = text
                self.viz.log_netem_settings(d, text or "(none)", sim_time_s=t_now)


def bridge_from_args(
    args: argparse.Namespace, stop: threading.Event | None = None
) -> Callable[[], dict[str, Any]]:
    """The bridge of a parsed `telerehab viz` command line."""
    from common.errors import ConfigError
    from telerehab.viz.spec import no_display_reason, parse_rerun_spec
    from telerehab_runtime.options import resolve_config

    if not args.connect and not args.listen:
        raise ConfigError("viz: give the session's endpoint with -e, e.g. -e tcp/127.0.0.1:7447")
    spec = parse_rerun_spec(args.rerun)
    if not spec.enabled:
        raise ConfigError("viz: --rerun off records nothing; use spawn, connect, serve or save")
    if spec.mode == "spawn" and (reason := no_display_reason()):
        raise ConfigError(
            f"viz: --rerun spawn: {reason}, so no viewer can open; use --rerun save=PATH.rrd, "
            "or --rerun serve and connect a viewer from another host"
        )
    cfg = resolve_config(args)
    bridge = Bridge(
        cfg,
        spec,
        session=args.session,
        # never on the low-latency transport: a bridge that falls behind must not hold up
        # the relay (ZenohOptions.observer)
        zenoh_opts=ZenohOptions.observer(
            mode="peer" if args.listen else "client",
            listen=tuple(args.listen),
            connect=tuple(args.connect),
            connect_timeout_s=args.peer_timeout,
        ),
        run_id=args.run_id or f"{args.session}-{time.strftime('%Y%m%dT%H%M%S')}",
        relay=not args.direct,
        stop=stop,
    )
    return bridge.run
