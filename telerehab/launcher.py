"""`telerehab run`: start master, slave and relay locally as one process group, watch them,
stop them all on exit or Ctrl-C, and merge their outputs into one run folder."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

from common.config import Config, config_to_toml
from common.errors import Interrupted, TelerehabError, TransportError
from common.protocol import Keys
from telerehab.viz.spec import be_nice, rerun_spec_for
from telerehab_runtime.auth import RELAY_ENV_VAR, derive_relay_key, load_key, relay_key_text
from telerehab_runtime.control_auth import KeyRing
from telerehab_runtime.options import make_out_dir
from telerehab_runtime.transport import READY_PREFIX, check_endpoint

log = logging.getLogger(__name__)

MODULES = {"netem": "netem", "master": "master_site", "slave": "slave_site"}
# the viewer bridge (`telerehab viz`) of a live run with Rerun on
VIZ = "viz"
# how long the bridge may take to end by itself after the sites and the relay have exited
# (its linger of 1 s, then the last batches logged and the recording closed) [s]
BRIDGE_GRACE_S = 5.0
# how long it may take after a SIGTERM (the final batches waited for, what it still holds
# logged) before it is killed [s]; saving, how long its recording may go without growing
# (a bridge that fell far behind logs what waited on disk for longer than this)
BRIDGE_STOP_S = 60.0
# how long the copy of an ended process's output may take to reach its end [s]
PUMP_JOIN_S = 5.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# the viewer bridge's RUST_LOG when the user sets none: warnings, but not the file sink's
# one about the footer it leaves out on purpose
RERUN_LOG_FILTER = "warn,re_log_encoding::rrd::file_sink=error"


def clear_outputs(out: Path) -> None:
    """Remove what an earlier run left in `out`, and only the files and folders a run writes:
    a run into a used folder (`run`, `reproduce`, distributed or in process) never leaves
    another run's files beside its own."""
    for role in (*MODULES, VIZ):
        shutil.rmtree(out / role, ignore_errors=True)
        (out / f"{role}.log").unlink(missing_ok=True)
        (out / f"run.{role}.rrd").unlink(missing_ok=True)
    for name in ("metrics.json", "traces.parquet", "run.rrd", "run.rbl", "config.toml"):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "figures", ignore_errors=True)


@dataclass(frozen=True, slots=True, kw_only=True)
class LaunchOptions:
    """What `telerehab run` starts and where its outputs go."""

    out_dir: Path
    session: str = "run"
    clock: Literal["realtime", "lockstep"] = "realtime"
    # master and slave talk directly, no relay
    direct: bool = False
    key_file: str | None = None
    # show a live status table (when stdout is a terminal)
    show_status: bool = True
    figures: bool = True
    ready_timeout_s: float = 60.0
    peer_timeout_s: float = 30.0
    # extra arguments per role, e.g. {"master": ["--log-level", "DEBUG"]}
    extra_args: dict[str, list[str]] = field(default_factory=dict)
    # Rerun: "save" (OUT/run.rrd, the default), off, spawn, connect[=URL], serve[=PORT],
    # save=PATH. Realtime: the viewer bridge (`telerehab viz`) logs the processes' telemetry
    # live; lockstep: the recording is made from the traces after the run
    rerun: str = "save"
    # shared by the processes; derived from the session and the start time when empty
    run_id: str = ""
    # realtime: SCHED_FIFO priority of each process's loop thread (0: off)
    rt_priority: int = 10
    # the endpoint the relay (or, direct, the slave) listens on; a free loopback port if None
    listen: str | None = None
    # say where to reach the run (endpoint, netem commands) when it starts
    announce: bool = False


@dataclass
class Proc:
    """One child process and what it printed."""

    role: str
    popen: subprocess.Popen[str]
    log_path: Path
    ready: threading.Event = field(default_factory=threading.Event)
    ready_line: str = ""
    lines: list[str] = field(default_factory=list)
    # the thread copying its output (done once the process has exited and its pipe closed)
    pump: threading.Thread | None = None


def _pump(proc: Proc, stream: IO[str], log_file: IO[str]) -> None:
    """Copy a child's output to its log file, noting its readiness line."""
    with log_file:
        for line in stream:
            log_file.write(line)
            log_file.flush()
            proc.lines.append(line.rstrip("\n"))
            if line.startswith(READY_PREFIX) and not proc.ready.is_set():
                proc.ready_line = line.strip()
                proc.ready.set()


def check_options(opts: LaunchOptions) -> bytes | None:
    """What the user typed fails here, in one line, before any process starts: the session
    name, the endpoint, the key file (or $TELEREHAB_KEY). Returns the session key."""
    Keys(opts.session)
    if opts.listen is not None:
        check_endpoint(opts.listen, "-l/--listen")
    return load_key(opts.key_file)


class Launch:
    """The three processes of one local run."""

    def __init__(self, cfg: Config, opts: LaunchOptions) -> None:
        self.session_key = check_options(opts)
        self.keys = KeyRing.for_site(self.session_key)
        self.cfg = cfg
        self.opts = opts
        self.procs: dict[str, Proc] = {}
        self.pgid: int | None = None
        self.endpoint = opts.listen or f"tcp/127.0.0.1:{free_port()}"
        self.run_id = opts.run_id or f"{opts.session}-{time.strftime('%Y%m%dT%H%M%S')}"
        self.rerun = rerun_spec_for(opts.rerun, opts.out_dir)
        # live runs are shown (and saved) by the bridge process
        self.bridge = self.rerun.enabled and opts.clock == "realtime"

    def command(self, role: str) -> list[str]:
        """The command line that starts one role."""
        o = self.opts
        config = str(o.out_dir / "config.toml")
        if role == VIZ:
            return [
                sys.executable, "-m", "telerehab.cli", "viz", "--config", config,
                "--session", o.session, "-e", self.endpoint, f"--rerun={self.rerun}",
                "--run-id", self.run_id, "--peer-timeout", str(o.peer_timeout_s),
                *(["--direct"] if o.direct else []),
            ]  # fmt: skip
        cmd = [sys.executable, "-m", MODULES[role], "--config", config]
        cmd += ["--session", o.session, "--clock", o.clock, "--out", str(o.out_dir / role)]
        cmd += ["--peer-timeout", str(o.peer_timeout_s)]
        if o.direct:
            cmd += ["-l", self.endpoint] if role == "slave" else ["-e", self.endpoint]
            cmd += ["--direct"]
        elif role == "netem":
            cmd += ["-l", self.endpoint]
        else:
            cmd += ["-e", self.endpoint]
        if o.key_file and role != "netem":
            cmd += ["--key-file", o.key_file]  # the relay gets its own key, in child_env
        if o.clock == "realtime" and o.rt_priority > 0:
            cmd += ["--rt-priority", str(o.rt_priority)]
        if self.bridge and role != "netem":
            cmd += ["--expect-viewer"]
        return cmd + o.extra_args.get(role, [])

    def child_env(self, role: str) -> dict[str, str]:
        """A child's environment: the relay never sees the session key, only its relay key
        (derived here); the sites read $TELEREHAB_KEY as the user set it."""
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if role == VIZ:
            # Rerun's own log lines go to viz.log: no colour codes, and not the warning that
            # the file has no footer, which is by design (docs/RERUN.md)
            env.setdefault("NO_COLOR", "1")
            env.setdefault("RUST_LOG", RERUN_LOG_FILTER)
        if role == "netem":
            env.pop("TELEREHAB_KEY", None)
            env.pop(RELAY_ENV_VAR, None)
            if self.session_key is not None:
                env[RELAY_ENV_VAR] = relay_key_text(derive_relay_key(self.session_key))
        return env

    def start(self) -> None:
        """Start every process in one process group and wait for each readiness line."""
        o = self.opts
        make_out_dir(o.out_dir)
        clear_outputs(o.out_dir)
        (o.out_dir / "config.toml").write_text(config_to_toml(self.cfg), encoding="utf-8")
        # all at once: the connecting processes keep trying (up to --peer-timeout) until the
        # listening one is up, so nobody waits for another's start-up (the sites hold their
        # telemetry until the bridge listens)
        roles = ["slave", "master"] if o.direct else ["netem", "master", "slave"]
        if self.bridge:
            # first: it joins the session before the sites tick, then opens its recording
            # (see Bridge._open_recording); the sites hold their telemetry until it listens
            roles.insert(0, VIZ)
        for role in roles:
            self._spawn(role)
        self._wait_ready(roles)
        if o.announce:
            print(f"session {o.session} on {self.endpoint}", flush=True)
            if self.keys.on:
                print(f"authentication on: {self.keys.describe()}", flush=True)
            else:
                print("authentication off: anyone on this network can drive it", flush=True)
            if not o.direct:
                where = f"--session {o.session} -e {self.endpoint}"
                if o.key_file:  # (with $TELEREHAB_KEY the commands read it too)
                    where += f" --key-file {o.key_file}"
                print(f"  telerehab netem stats {where} --watch 1", flush=True)
                print(f'  telerehab netem set {where} --m2s "delay 50ms"', flush=True)
            if self.rerun.mode == "serve":
                print(f"  rerun --connect {self.rerun.for_child().url}", flush=True)

    def _spawn(self, role: str) -> None:
        o = self.opts
        (o.out_dir / role).mkdir(parents=True, exist_ok=True)
        log_path = o.out_dir / f"{role}.log"
        log_file = open(log_path, "w", encoding="utf-8")  # noqa: SIM115 (the pump owns it)
        popen = subprocess.Popen(
            self.command(role),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=self.child_env(role),
            # one process group for all three, so a signal to the group reaches every one
            process_group=0 if self.pgid is None else self.pgid,
        )
        if self.pgid is None:
            self.pgid = popen.pid
        if role == VIZ:  # nice from its first import on, not once it has parsed its arguments
            be_nice(popen.pid)
        proc = Proc(role, popen, log_path)
        proc.pump = threading.Thread(target=_pump, args=(proc, popen.stdout, log_file), daemon=True)
        proc.pump.start()
        self.procs[role] = proc

    def _wait_ready(self, roles: list[str]) -> None:
        deadline = time.monotonic() + self.opts.ready_timeout_s
        for role in roles:
            proc = self.procs[role]
            while not proc.ready.wait(0.05):
                if proc.popen.poll() is not None:
                    raise TransportError(
                        f"{proc.role} exited with code {proc.popen.returncode} before it was "
                        f"ready:\n{self._tail(proc)}"
                    )
                if time.monotonic() > deadline:
                    raise TransportError(
                        f"{proc.role} was not ready within {self.opts.ready_timeout_s:g} s"
                    )

    @staticmethod
    def _tail(proc: Proc, n: int = 15) -> str:
        return "\n".join("    " + line for line in proc.lines[-n:])

    def wait(self, timeout_s: float | None = None) -> dict[str, int]:
        """Wait for every process to exit (the bridge is asked to, once the others have; a
        process that fails makes the launcher stop the others); returns their exit codes."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        procs = [p for r, p in self.procs.items() if r != VIZ]
        while any(p.popen.poll() is None for p in procs):
            if any(p.popen.returncode not in (None, 0) for p in procs):
                log.error("a process failed; stopping the others")
                self.stop()
                break
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired("telerehab run", timeout_s or 0.0)
            time.sleep(0.05)  # polling the children's exit, not a readiness wait
        codes = {r: p.popen.wait() for r, p in self.procs.items() if r != VIZ}
        bridge = self.procs.get(VIZ)
        if bridge is not None:
            # it ends by itself once the sites have left (its linger); asked only if it does not
            with contextlib.suppress(subprocess.TimeoutExpired):
                bridge.popen.wait(BRIDGE_GRACE_S)
            codes[VIZ] = self._end_bridge(bridge, BRIDGE_STOP_S if timeout_s is None else timeout_s)
        return codes

    def _end_bridge(self, bridge: Proc, stop_s: float) -> int:
        """SIGTERM the bridge (it then logs what it still holds) and wait for it; SIGKILL it
        once it has not ended within `stop_s` or, saving, once its recording has not grown
        for `stop_s`. Its exit code."""
        if bridge.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                bridge.popen.send_signal(signal.SIGTERM)
        code = self._wait_bridge(bridge, stop_s)
        if code is None:
            log.error(
                "the viewer bridge had not ended %s %g s after SIGTERM; killed it (its "
                "recording may lack rows; see %s)",
                "and its recording had not grown for" if self._recording_size() else "within",
                stop_s,
                bridge.log_path,
            )
            bridge.popen.kill()
            code = bridge.popen.wait()
        return code

    def _recording_size(self) -> int:
        """The size of the recording the bridge saves [bytes] (0: none, or not saving)."""
        path = self.rerun.path if self.rerun.mode == "save" else None
        try:
            return path.stat().st_size if path is not None else 0
        except OSError:
            return 0

    def _wait_bridge(self, bridge: Proc, stop_s: float) -> int | None:
        """Its exit code, once it ends; None when it has not within `stop_s`, or (saving)
        when its recording has not grown for `stop_s`."""
        size, since = self._recording_size(), time.monotonic()
        while True:
            try:
                return bridge.popen.wait(min(1.0, stop_s))
            except subprocess.TimeoutExpired:
                pass
            now, grown = time.monotonic(), self._recording_size()
            if grown > size:
                size, since = grown, now
            if now - since >= stop_s:
                return None

    def finish_recording(self) -> str | None:
        """The run's recording: the bridge's (live runs), or one made from the merged traces
        (lockstep); the blueprint is saved next to it as run.rbl. Returns its path."""
        if self.rerun.mode != "save" or self.rerun.path is None:
            if self.rerun.enabled and not self.bridge:
                self._record_from_traces()
            return None
        if self.bridge:
            from telerehab.viz.logger import RunKind, save_blueprint

            if not self.rerun.path.exists():
                log.error("the viewer bridge left no recording; see %s", self.procs[VIZ].log_path)
                return None
            kind = RunKind.from_config(self.cfg, network=not self.opts.direct, live=True)
            save_blueprint(self.rerun.path.with_suffix(".rbl"), kind)
            return str(self.rerun.path)
        return self._record_from_traces()

    def bridge_summary(self) -> dict[str, Any] | None:
        """What the viewer bridge said it logged (its last line), None without one."""
        from telerehab.viz.bridge import SUMMARY_PREFIX

        bridge = self.procs.get(VIZ)
        if bridge is not None and bridge.pump is not None and bridge.popen.poll() is not None:
            bridge.pump.join(PUMP_JOIN_S)  # its last lines may still be on their way
        for line in reversed(bridge.lines if bridge is not None else []):
            if line.startswith(SUMMARY_PREFIX):
                try:
                    summary = json.loads(line[len(SUMMARY_PREFIX) :])
                except ValueError:
                    return None
                return summary if isinstance(summary, dict) else None
        return None

    def _record_from_traces(self) -> str | None:
        from telerehab.viz.after_run import record_run, transitions_from_report
        from telerehab_runtime.tracefile import read_trace

        out = self.opts.out_dir
        try:
            sites = {}
            for role in ("master", "slave"):
                table = read_trace(out / role / role)
                sites[role] = {c: table.column(c).to_numpy() for c in table.column_names}
        except (FileNotFoundError, OSError) as exc:
            log.error("no recording: a trace is missing (%s)", exc)
            return None
        netem_json = out / "netem" / "netem.json"
        samples = None
        if netem_json.exists():
            samples = json.loads(netem_json.read_text(encoding="utf-8")).get("samples")
        slave_report = json.loads((out / "slave" / "slave.json").read_text(encoding="utf-8"))
        path = record_run(
            self.cfg,
            self.rerun,
            sites,
            run_id=self.run_id,
            network=not self.opts.direct,
            transitions=transitions_from_report(slave_report.get("safety", {})),
            netem_samples=samples,
        )
        return None if path is None else str(path)

    def stop(self, grace_s: float = 10.0) -> None:
        """SIGTERM the sites, then the relay (the router their last messages cross while they
        wind down), then the bridge (so that it gets all of them); SIGKILL the group if a
        site or the relay is still there after grace_s (the bridge: see `_end_bridge`)."""
        if self.pgid is None:
            return
        deadline = time.monotonic() + grace_s
        order = (("master", "slave"), ("netem",))
        for roles in order:
            group = [p for r, p in self.procs.items() if r in roles]
            alive = [p for p in group if p.popen.poll() is None]
            for p in alive:
                with contextlib.suppress(ProcessLookupError):
                    p.popen.send_signal(signal.SIGTERM)
            for p in alive:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.popen.wait(max(0.0, deadline - time.monotonic()))
        bridge = self.procs.get(VIZ)
        if bridge is not None and bridge.popen.poll() is None:
            # last, so that it gets every batch; given the time its recording takes to end
            self._end_bridge(bridge, BRIDGE_STOP_S)
        if any(p.popen.poll() is None for p in self.procs.values()):
            log.warning("processes still alive after SIGTERM, sending SIGKILL")
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pgid, signal.SIGKILL)


def _status_watch(launch: Launch, stop: threading.Event) -> None:
    """A live table of the sites' status messages (only on a terminal)."""
    import msgpack
    import zenoh
    from rich.live import Live
    from rich.table import Table

    from common.protocol import Keys
    from telerehab_runtime.transport import ZenohOptions, open_session

    latest: dict[str, dict[str, Any]] = {}

    def on_status(sample: zenoh.Sample) -> None:
        try:
            status = msgpack.unpackb(sample.payload.to_bytes())
        except (ValueError, msgpack.UnpackException):
            return
        if isinstance(status, dict):
            latest[str(status.get("role"))] = status

    def table() -> Table:
        t = Table(title=f"telerehab run - session {launch.opts.session} ({launch.opts.clock})")
        for col in ("site", "tick", "t_sim [s]", "received", "rejected", "safety"):
            t.add_column(col)
        for role in ("master", "slave"):
            s = latest.get(role, {})
            t.add_row(
                role,
                str(s.get("tick", "-")),
                f"{s.get('t_sim_s', 0.0):.2f}",
                str(s.get("received", "-")),
                str(s.get("rejected", "-")),
                str(s.get("safety", "")),
            )
        return t

    keys = Keys(launch.opts.session)
    opts = ZenohOptions.observer(connect=(launch.endpoint,))
    session = open_session(opts)
    try:
        session.declare_subscriber(keys.status("*"), on_status)
        with Live(table(), refresh_per_second=4, transient=True) as live:
            while not stop.wait(0.25):
                live.update(table())
    finally:
        session.close()


def _bridge_info(started: bool, summary: dict[str, Any] | None) -> dict[str, Any] | None:
    """metrics.json's `run.viewer_bridge`: what the bridge logged into the recording, per
    sender (batches of rows; "behind": dropped unlogged, "gaps": lost on the way, "spilled":
    waited on disk); None without a bridge, {"summary": None} for one that ended without
    saying (killed)."""
    if not started:
        return None
    if summary is None:
        return {"summary": None}
    return {k: summary.get(k) for k in ("batches", "rows", "gaps", "behind", "spilled")}


def _raise_interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def launch_run(
    cfg: Config, opts: LaunchOptions, run_info: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Run the three processes to the end (or Ctrl-C) and merge their outputs; the metrics."""
    launched_mono_ns = time.monotonic_ns()
    launch = Launch(cfg, opts)
    started = time.perf_counter()
    if threading.current_thread() is threading.main_thread():
        # SIGTERM ends a run like Ctrl-C: every process stops cleanly, outputs are merged
        signal.signal(signal.SIGTERM, _raise_interrupt)
    watcher_stop = threading.Event()
    interrupted = False
    try:
        launch.start()
        if opts.show_status and sys.stdout.isatty():
            threading.Thread(target=_status_watch, args=(launch, watcher_stop), daemon=True).start()
        codes = launch.wait()
    except KeyboardInterrupt:
        interrupted = True
        launch.stop()
        codes = {r: p.popen.wait() for r, p in launch.procs.items()}
    except TelerehabError:
        launch.stop()
        raise
    finally:
        watcher_stop.set()
        launch.stop()
    wall_s = time.perf_counter() - started
    if opts.show_status:
        # what follows takes seconds (tens with figures, on a slow machine): say so
        print(
            "telerehab: the processes ended; merging their outputs"
            + (", drawing the figures" if opts.figures else "")
            + " ...",
            file=sys.stderr,
            flush=True,
        )
    recording = launch.finish_recording()
    bridge = launch.bridge_summary()
    info = {
        "transport": "zenoh",
        "clock": opts.clock,
        "direct": opts.direct,
        "session": opts.session,
        "exit_codes": codes,
        "interrupted": interrupted,
        "run_id": launch.run_id,
        "recording": recording,
        "viewer_bridge": _bridge_info(launch.bridge, bridge),
        "launched_mono_ns": launched_mono_ns,
        **(run_info or {}),
    }
    failed = {r: c for r, c in codes.items() if c != 0}
    from telerehab.merge import merge_run  # (slow to import: not before the run starts)

    try:
        metrics = merge_run(opts.out_dir, wall_s=wall_s, run_info=info, figures=opts.figures)
    except FileNotFoundError:
        if interrupted:  # Ctrl-C during the start-up: the sites had not written a trace yet
            raise Interrupted(
                f"interrupted before the sites began: no results (logs in {opts.out_dir})"
            ) from None
        if not failed:
            raise
        metrics = {}
    if failed and not interrupted:
        tails = "\n".join(
            f"  {r} (exit {c}):\n{launch._tail(launch.procs[r])}" for r, c in failed.items()
        )
        raise TransportError(f"processes failed; logs in {opts.out_dir}:\n{tails}")
    return metrics
