"""Shared pieces of the Zenoh benchmarks: child processes, latency workers, statistics.

The benchmarks start every process with `start_new_session=True`, wait for a readiness line
(never a fixed sleep), talk to their workers over stdin/stdout lines, and end every child by
its process group in `finally`.

Run as a script, this file is the worker the benchmarks start (not meant to be run by hand):

    python benchmarks/_common.py sender   --stack zenoh|udp ...   (the "master")
    python benchmarks/_common.py receiver --stack zenoh|udp ...   (the "slave")
    python benchmarks/_common.py udprelay --to PORT               (raw-UDP baseline relay)
    python benchmarks/_common.py zrelay   --listen ENDPOINT ...   (bare Python Zenoh relay)

Sender and receiver exchange real `master_state` payloads (`common.protocol.encode`) whose
`t_send_ns` is `time.monotonic_ns()` just before encoding: CLOCK_MONOTONIC is one clock for
the whole host on Linux, so receive time minus `t_send_ns` is the exact one-way latency
(encode + publish + relay + delivery to the receiver's callback). The `seq` of a message is
`phase * PHASE_SPAN + i`, so one pair of processes can run many phases.

Back-to-back phases pace the sender by an acknowledgement the receiver sends over a plain UDP
socket straight to the sender *after* it has taken its receive time: the ack is never on the
measured path and never passes through the relay under test.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve()
BENCH_READY = "bench-ready"
RELAY_READY = "telerehab-ready"
# seq = phase * PHASE_SPAN + index inside the phase
PHASE_SPAN = 10_000_000
SESSION = "bench"


# --------------------------------------------------------------------------- processes


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Child:
    """One child process in its own session; its stdout (and stderr) lines in a queue."""

    def __init__(self, name: str, cmd: Sequence[str], *, env: dict[str, str] | None = None):
        self.name = name
        self.cmd = list(cmd)
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self.popen = subprocess.Popen(
            self.cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            cwd=REPO,
            start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        stream = self.popen.stdout
        if stream is None:
            return
        for line in stream:
            line = line.rstrip("\n")
            # the big sample dumps are not kept in the history (it is for error messages)
            if not line.startswith("samples "):
                self.lines.append(line)
            self._queue.put(line)
        self._queue.put(None)

    def tail(self, n: int = 20) -> str:
        """The last lines the child printed, indented, for an error message."""
        return "\n".join("    " + line for line in self.lines[-n:])

    def wait_line(self, prefix: str, timeout_s: float) -> str:
        """The next line starting with `prefix`; raise RuntimeError on exit or timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise RuntimeError(
                    f"{self.name}: no '{prefix}' line within {timeout_s:g} s:\n{self.tail()}"
                )
            try:
                line = self._queue.get(timeout=min(remaining, 0.2))
            except queue.Empty:
                continue
            if line is None:
                self.popen.wait(5)
                raise RuntimeError(
                    f"{self.name} exited ({self.popen.returncode}) before '{prefix}':\n"
                    f"{self.tail()}"
                )
            if line.startswith(prefix):
                return line

    def send(self, line: str) -> None:
        """One command line on the child's stdin."""
        stdin = self.popen.stdin
        if stdin is None or self.popen.poll() is not None:
            raise RuntimeError(f"{self.name} is not running:\n{self.tail()}")
        stdin.write(line + "\n")
        stdin.flush()

    def close_stdin(self) -> None:
        if self.popen.stdin is not None:
            with contextlib.suppress(OSError):
                self.popen.stdin.close()

    def stop(self, grace_s: float = 5.0) -> None:
        """Close stdin, then SIGTERM and at last SIGKILL the child's process group."""
        self.close_stdin()
        if self.popen.poll() is None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(min(grace_s, 2.0))
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.popen.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(grace_s)
        # the process group may hold other members (a child's own children)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, signal.SIGKILL)


class Children:
    """Every child of a benchmark; `close()` (or leaving the `with`) ends them all."""

    def __init__(self) -> None:
        self.all: list[Child] = []

    def start(self, name: str, cmd: Sequence[str], **kw: Any) -> Child:
        child = Child(name, cmd, **kw)
        self.all.append(child)
        return child

    def close(self) -> None:
        for child in reversed(self.all):
            child.close_stdin()
        for child in reversed(self.all):
            child.stop()
        self.all.clear()

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def worker_cmd(role: str, *args: str) -> list[str]:
    return [sys.executable, str(THIS), role, *args]


_SCRATCH: list[Path] = []


def scratch_dir() -> Path:
    """A temporary folder for this benchmark's processes' outputs, removed at exit."""
    if not _SCRATCH:
        import atexit
        import shutil
        import tempfile

        _SCRATCH.append(Path(tempfile.mkdtemp(prefix="telerehab-bench-")))
        atexit.register(shutil.rmtree, _SCRATCH[0], True)
    return _SCRATCH[0]


def relay_cmd(
    port: int, *, m2s: str = "", seed: int = 1, low_latency: bool = True, session: str = SESSION
) -> list[str]:
    """The real netem relay, realtime clock, listening on port (its netem.json goes to a
    scratch folder: without --out it would write under ./out)."""
    cmd = [sys.executable, "-m", "netem", "--clock", "realtime"]
    cmd += ["-l", f"tcp/127.0.0.1:{port}", "--session", session, "--seed", str(seed)]
    cmd += ["--out", str(scratch_dir() / f"relay-{port}")]
    cmd += ["--m2s", m2s, "--s2m", "", "--log-level", "WARNING", "--peer-timeout", "30"]
    if not low_latency:
        cmd.append("--no-low-latency")
    return cmd


def ready_fields(line: str) -> dict[str, str]:
    """key=value fields of a readiness line."""
    return dict(w.split("=", 1) for w in line.split()[1:] if "=" in w)


# --------------------------------------------------------------------------- stacks


class Stack:
    """A sender, a receiver and whatever sits between them; runs phases, returns latencies."""

    name: str
    sender: Child
    receiver: Child
    # the sender's UDP port for back-to-back acknowledgements
    ack_port: int

    def run_phase(
        self,
        phase: int,
        mode: str,
        n: int,
        *,
        expected: int | None = None,
        drain_s: float = 2.0,
        timeout_s: float = 120.0,
    ) -> dict[str, np.ndarray]:
        """Send n messages (mode "b2b" or "period:NS"); the receiver's record of the phase:
        seq (index inside the phase), t_send_ns, t_recv_ns, sorted by index. The receiver
        waits up to drain_s for `expected` messages (default: all that were sent)."""
        if mode == "b2b":
            self.receiver.send(f"ack {self.ack_port}")
        else:
            self.receiver.send("noack")
        self.receiver.wait_line("ok", 10.0)
        self.sender.send(f"run {phase} {mode} {n}")
        done = self.sender.wait_line(f"done {phase} ", timeout_s)
        sent = int(ready_fields(done)["sent"])
        want = sent if expected is None else expected
        self.receiver.send(f"dump {phase} {want} {drain_s}")
        line = self.receiver.wait_line(f"samples {phase} ", drain_s + 30.0)
        data = json.loads(line.split(" ", 2)[2])
        seq = np.asarray(data["seq"], dtype=np.int64) - phase * PHASE_SPAN
        order = np.argsort(seq, kind="stable")
        return {
            "seq": seq[order],
            "t_send_ns": np.asarray(data["t_send"], dtype=np.int64)[order],
            "t_recv_ns": np.asarray(data["t_recv"], dtype=np.int64)[order],
            "sent": np.int64(sent),
            "ack_timeouts": np.int64(int(ready_fields(done).get("ack_timeouts", 0))),
        }


# How a Zenoh stack connects sender and receiver:
# relay    the real netem relay (router; Python callback → channel model → put)
# pyrelay  a minimal Python Zenoh relay: router, callback → put, nothing else
# router   a bare Zenoh router (`telerehab router`): routing in Rust, no Python hop; the
#          receiver subscribes m2s/tx
# direct   no third process: the receiver listens (peer), the sender connects (peer)
TOPOLOGIES = ("relay", "pyrelay", "router", "direct")


class ZenohStack(Stack):
    """Sender → (the real netem relay, or a diagnostic topology) → receiver over Zenoh."""

    def __init__(
        self,
        children: Children,
        name: str,
        *,
        topology: str = "relay",
        m2s: str = "",
        seed: int = 1,
        low_latency: bool = True,
        ready_timeout_s: float = 60.0,
    ) -> None:
        if topology not in TOPOLOGIES:
            raise ValueError(f"topology {topology!r} is not one of {TOPOLOGIES}")
        self.name = name
        port = free_tcp_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        ll = [] if low_latency else ["--no-low-latency"]
        common = ["--stack", "zenoh", "--session", SESSION, *ll]
        recv_args = [*common, "--connect", endpoint]
        send_args = [*common, "--connect", endpoint]
        self.relay: Child | None = None
        if topology == "relay":
            cmd = relay_cmd(port, m2s=m2s, seed=seed, low_latency=low_latency)
            self.relay = children.start(f"{name}/relay", cmd)
            self.relay.wait_line(RELAY_READY, ready_timeout_s)
        elif topology == "pyrelay":
            self.relay = children.start(
                f"{name}/relay", worker_cmd("zrelay", *common, "--listen", endpoint)
            )
            self.relay.wait_line(BENCH_READY, ready_timeout_s)
        elif topology == "router":
            if not low_latency:
                raise ValueError("the router topology always runs the low-latency transport")
            cmd = [sys.executable, "-m", "telerehab.cli", "router", "-l", endpoint]
            self.relay = children.start(f"{name}/router", cmd)
            self.relay.wait_line(RELAY_READY, ready_timeout_s)
        if topology in ("router", "direct"):
            recv_args += ["--key", "m2s_tx"]
            send_args += ["--wait", "slave"]
        if topology == "direct":
            recv_args = [*common, "--listen", endpoint, "--key", "m2s_tx"]
            send_args += ["--peer"]
        self.receiver = children.start(f"{name}/receiver", worker_cmd("receiver", *recv_args))
        self.receiver.wait_line(BENCH_READY, ready_timeout_s)
        # the sender is ready once it sees the receiver's (and the relay's) tokens
        self.sender = children.start(f"{name}/sender", worker_cmd("sender", *send_args))
        line = self.sender.wait_line(BENCH_READY, ready_timeout_s)
        self.ack_port = int(ready_fields(line)["ack_port"])


class UdpStack(Stack):
    """Sender → a Python UDP relay process → receiver, raw sockets on loopback."""

    def __init__(self, children: Children, name: str = "udp", ready_timeout_s: float = 30.0):
        self.name = name
        self.receiver = children.start(f"{name}/receiver", worker_cmd("receiver", "--stack", "udp"))
        rport = ready_fields(self.receiver.wait_line(BENCH_READY, ready_timeout_s))["port"]
        self.relay = children.start(f"{name}/relay", worker_cmd("udprelay", "--to", rport))
        port = ready_fields(self.relay.wait_line(BENCH_READY, ready_timeout_s))["port"]
        self.sender = children.start(
            f"{name}/sender", worker_cmd("sender", "--stack", "udp", "--to", port)
        )
        line = self.sender.wait_line(BENCH_READY, ready_timeout_s)
        self.ack_port = int(ready_fields(line)["ack_port"])


# --------------------------------------------------------------------------- statistics


def latency_us(rec: dict[str, np.ndarray], warmup: int) -> np.ndarray:
    """One-way latencies [µs] of the messages after the first `warmup` of a phase."""
    keep = rec["seq"] >= warmup
    return (rec["t_recv_ns"][keep] - rec["t_send_ns"][keep]) / 1e3


def summary(x: np.ndarray) -> dict[str, float]:
    """n, p50, p90, p99, p99.9, max and mean of samples."""
    if x.size == 0:
        return {
            "n": 0,
            "p50": np.nan,
            "p90": np.nan,
            "p99": np.nan,
            "p999": np.nan,
            "max": np.nan,
            "mean": np.nan,
        }
    p50, p90, p99, p999 = np.percentile(x, [50, 90, 99, 99.9])
    return {
        "n": int(x.size),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "p999": float(p999),
        "max": float(x.max()),
        "mean": float(x.mean()),
    }


def code_note() -> str:
    """The commit measured, and which project files differ from it (the working tree is
    shared: other engineers' uncommitted edits are part of what runs)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "common", "netem", "master_site", "slave_site"],
            cwd=REPO,
            capture_output=True,
            text=True,
        ).stdout.split("\n")
    except OSError:
        return "git: n/a"
    changed = [line[3:] for line in dirty if line.strip()]
    return f"commit {head}" + (f" + uncommitted {', '.join(changed)}" if changed else "")


def machine_note() -> str:
    """CPU count, model, load average and the code measured, for the record."""
    model = "?"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    return (
        f"{os.cpu_count()} CPUs ({model}), load average {load}, Python "
        f"{sys.version.split()[0]}, {time.strftime('%Y-%m-%d %H:%M')}; {code_note()}; "
        f"CPU speed: {python_loop_ms():.0f} ms per 10^6 iterations of a Python loop, best of "
        f"5; the in-process engine {engine_tick_us():.0f} µs per tick, best of 3"
    )


def python_loop_ms() -> float:
    """How fast this machine runs plain CPython now: a 10^6-iteration loop, best of 5 [ms].
    Shared VMs of the same kind differ by 3x and more; the figure tells runs apart."""
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        s = 0
        for i in range(1_000_000):
            s += i
        best = min(best, time.perf_counter() - t)
    return 1e3 * best


def engine_tick_us() -> float:
    """How fast this machine runs this project's code now: the in-process engine's wall
    time per tick over 2 s of the default run, best of 3 [µs]. The Python loop above can
    read fast while the engine runs 3x slower (42 µs a tick on a quiet VM of this kind,
    130-160 µs on 2026-12-16 at 18:25, with the loop at 65 ms): neighbours on the host
    presumably take the caches, which a 10^6-iteration loop does not need."""
    from telerehab.check import engine_us_per_tick

    return engine_us_per_tick(seconds=2.0, repeats=3)


def _proc_table() -> dict[int, tuple[int, int, int, int, str]]:
    """Every process: pid -> (ppid, start time, utime+stime, cutime+cstime [ticks], name)."""
    out = {}
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        with contextlib.suppress(OSError, ValueError, IndexError):
            stat = (p / "stat").read_text()
            name = stat[stat.index("(") + 1 : stat.rindex(")")]
            f = stat[stat.rindex(")") + 2 :].split()
            own, reaped = int(f[11]) + int(f[12]), int(f[13]) + int(f[14])
            out[int(p.name)] = (int(f[1]), int(f[19]), own, reaped, name)
    return out


class CpuSampler:
    """CPU time used during a measurement by our own processes and by everybody else's.

    Per-process accounting (/proc/PID/stat), not /proc/stat: on this tickless VM the
    machine-wide counters miss much of the short 1 kHz bursts. Ours = this process, its live
    descendants and the children it reaped meanwhile; others = utime + stime of every other
    process alive at the end (a job that started and ended in between is missed, so this is
    a lower bound; reaped-children times are left out for others, since a parent reaping a
    long job would count all of that job's past).
    /proc/stat is still sampled every period_s for a busy-% time series (a hint).
    """

    def __init__(self, children: Children | None = None, period_s: float = 0.1) -> None:
        self.period_s = period_s
        self.children = children
        self.samples: list[tuple[int, list[int]]] = []
        self._t0 = self._t1 = 0
        self._procs0: dict[int, tuple[int, int, int, int, str]] = {}
        self._procs1: dict[int, tuple[int, int, int, int, str]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def _read() -> list[int]:
        with open("/proc/stat", encoding="ascii") as f:
            return [int(v) for v in f.readline().split()[1:]]

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.monotonic_ns(), self._read()))
            self._stop.wait(self.period_s)

    def __enter__(self) -> CpuSampler:
        self._procs0 = _proc_table()
        self._t0 = time.monotonic_ns()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._procs1 = _proc_table()
        self._t1 = time.monotonic_ns()
        self._stop.set()
        self._thread.join()
        self.samples.append((time.monotonic_ns(), self._read()))

    def usage(self) -> dict[str, Any]:
        """ours and others [% of one core], and the busiest other processes."""
        me = os.getpid()
        end = self._procs1
        own: set[int] = set()
        for pid in end:
            q, seen = pid, 0
            while q > 1 and seen < 64:
                if q == me:
                    own.add(pid)
                    break
                q = end[q][0] if q in end else 0
                seen += 1
        hz = os.sysconf("SC_CLK_TCK")
        wall_s = max((self._t1 - self._t0) / 1e9, 1e-9)
        ours = others = 0.0
        busy: list[tuple[str, float]] = []
        for pid, (_ppid, start, ticks, reaped, name) in end.items():
            before = self._procs0.get(pid)
            same = before is not None and before[1] == start
            delta = ticks - before[2] if same and before is not None else ticks
            if pid == me:
                delta += reaped - (before[3] if same and before is not None else 0)
            pct = 100.0 * delta / hz / wall_s
            if pid in own:
                # our own tree: this process, its reaped children and every live descendant
                ours += pct
            else:
                others += pct
                if pct > 5:
                    busy.append((f"{pid} {name}", pct))
        return {"ours_pct": ours, "others_pct": others, "busy": sorted(busy, key=lambda x: -x[1])}

    def series(self) -> dict[str, np.ndarray]:
        """Per interval of /proc/stat: end time [ns, monotonic], busy % of all CPUs, steal %."""
        t = np.array([s[0] for s in self.samples], dtype=np.int64)
        c = np.array([s[1] for s in self.samples], dtype=np.int64)
        d = np.diff(c, axis=0)
        total = np.maximum(d.sum(axis=1), 1)
        idle = d[:, 3] + d[:, 4]  # idle + iowait
        steal = d[:, 7] if d.shape[1] > 7 else np.zeros(len(d))
        return {
            "t_ns": t[1:],
            "busy_pct": 100.0 * (total - idle) / total,
            "steal_pct": 100.0 * steal / total,
        }

    def report(self) -> str:
        """CPU used over the measurement, ours and the other jobs', in % of one core."""
        u = self.usage()
        top = ", ".join(f"{n} {p:.0f}%" for n, p in u["busy"][:3])
        return (
            f"CPU over the measurement, in % of one core ({os.cpu_count()} cores): ours "
            f"{u['ours_pct']:.0f} %, other jobs {u['others_pct']:.0f} %"
            + (f" ({top})" if top else "")
        )


def other_processes_cpu(exclude: set[int], interval_s: float = 1.0) -> list[tuple[str, float]]:
    """Processes outside `exclude` (and this one) that used more than 10 % of a CPU over an
    interval: (pid command, % of one CPU). Tells whether the machine was shared."""

    def ticks() -> dict[int, tuple[str, int]]:
        out = {}
        for p in Path("/proc").iterdir():
            if not p.name.isdigit():
                continue
            with contextlib.suppress(OSError, ValueError, IndexError):
                stat = (p / "stat").read_text()
                name = stat[stat.index("(") + 1 : stat.rindex(")")]
                fields = stat[stat.rindex(")") + 2 :].split()
                out[int(p.name)] = (name, int(fields[11]) + int(fields[12]))
        return out

    a = ticks()
    time.sleep(interval_s)
    b = ticks()
    hz = os.sysconf("SC_CLK_TCK")
    busy = []
    for pid, (name, t1) in b.items():
        if pid in exclude or pid == os.getpid() or pid not in a:
            continue
        pct = 100.0 * (t1 - a[pid][1]) / hz / interval_s
        if pct > 10.0:
            busy.append((f"{pid} {name}", pct))
    return sorted(busy, key=lambda x: -x[1])


# --------------------------------------------------------------------------- workers


def _payload_factory(boot_ns: int) -> Callable[[int, int], bytes]:
    from common.protocol import MasterState, encode

    def make(seq: int, t_send_ns: int) -> bytes:
        t = (seq % PHASE_SPAN) * 1e-3
        return encode(
            MasterState(
                seq,
                boot_ns,
                t,
                t_send_ns,
                (0.5123456789, 1.0987654321),
                (-0.0123456789, 0.0234567891),
                (0.5123456001, 1.0987654002),
                (0.3012345678, 0.4123456789),
                (-0.0034567891, 0.0045678912),
                (0.0156789123, -0.0267891234),
            )
        )

    return make


def _zenoh_session(args: argparse.Namespace, mode: str = "client") -> Any:
    from telerehab_runtime.transport import ZenohOptions, open_session

    if getattr(args, "listen", None):
        opts = ZenohOptions(
            mode="router" if mode == "router" else "peer",
            listen=(args.listen,),
            low_latency=not args.no_low_latency,
        )
    else:
        opts = ZenohOptions(
            mode="peer" if getattr(args, "peer", False) else "client",
            connect=(args.connect,),
            low_latency=not args.no_low_latency,
        )
    return open_session(opts)


def _sender(args: argparse.Namespace) -> int:
    """The master side: publishes master_state; phases driven by stdin commands."""
    from telerehab_runtime.clock import Pacer

    make = _payload_factory(time.time_ns())
    ack = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ack.bind(("127.0.0.1", 0))
    ack.settimeout(1.0)
    session = None
    cleanup: list[Callable[[], Any]] = []
    if args.stack == "zenoh":
        import zenoh

        from common.protocol import Keys
        from telerehab_runtime.transport import PeerWatch, wait_matching

        keys = Keys(args.session)
        session = _zenoh_session(args)
        # as the realtime sites since 510909a: DROP (a realtime loop never waits for the net)
        drop = zenoh.CongestionControl.DROP
        pub = session.declare_publisher(keys.m2s_tx, congestion_control=drop)
        # as a master does: the relay waits for a subscriber of s2m/rx before its timer loop
        session.declare_subscriber(keys.s2m_rx, lambda _s: None)
        watch = PeerWatch(session, keys.alive("*"))
        token = session.liveliness().declare_token(keys.alive("master"))
        watch.wait([keys.alive(r) for r in args.wait.split(",")], 30.0, "sender")
        wait_matching([pub], 30.0, "sender")
        cleanup += [token.undeclare, watch.close]
        put: Callable[[bytes], Any] = pub.put
    else:
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dest = ("127.0.0.1", int(args.to))

        def put(payload: bytes) -> None:
            out.sendto(payload, dest)

    print(f"{BENCH_READY} role=sender ack_port={ack.getsockname()[1]}", flush=True)
    clock = time.monotonic_ns
    try:
        for line in sys.stdin:
            words = line.split()
            if not words or words[0] == "quit":
                break
            if words[0] != "run":
                continue
            phase, mode, n = int(words[1]), words[2], int(words[3])
            base = phase * PHASE_SPAN
            timeouts = 0
            started = time.perf_counter()
            if mode == "b2b":
                ack.setblocking(False)
                with contextlib.suppress(BlockingIOError):
                    while True:
                        ack.recv(64)  # stale acks of an earlier phase
                ack.settimeout(1.0)
                for i in range(n):
                    put(make(base + i, clock()))
                    try:
                        ack.recv(64)
                    except TimeoutError:
                        timeouts += 1
            else:
                period_ns = int(mode.split(":", 1)[1])
                pacer = Pacer(period_ns, clock() + 10 * period_ns)
                for i in range(n):
                    pacer.wait(i)
                    put(make(base + i, clock()))
            wall = time.perf_counter() - started
            print(f"done {phase} sent={n} ack_timeouts={timeouts} wall_s={wall:.3f}", flush=True)
    finally:
        for f in cleanup:
            f()
        if session is not None:
            session.close()
    return 0


class _Record:
    """Receive times by phase; written by the receiving thread, read by the command loop."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seq: dict[int, array[int]] = {}
        self.t_send: dict[int, array[int]] = {}
        self.t_recv: dict[int, array[int]] = {}
        self.ack: tuple[socket.socket, tuple[str, int]] | None = None

    def add(self, t_recv: int, payload: bytes) -> None:
        from common.errors import ProtocolError
        from common.protocol import MasterState, decode

        try:
            msg = decode(payload, MasterState)
        except ProtocolError:
            return
        phase = msg.seq // PHASE_SPAN
        with self.lock:
            if phase not in self.seq:
                self.seq[phase], self.t_send[phase], self.t_recv[phase] = (
                    array("q"),
                    array("q"),
                    array("q"),
                )
            self.seq[phase].append(msg.seq)
            self.t_send[phase].append(msg.t_send_ns)
            self.t_recv[phase].append(t_recv)
            ack = self.ack
        if ack is not None:
            ack[0].sendto(b"a", ack[1])

    def count(self, phase: int) -> int:
        with self.lock:
            return len(self.seq.get(phase, ()))

    def take(self, phase: int) -> dict[str, list[int]]:
        with self.lock:
            out = {
                "seq": list(self.seq.pop(phase, ())),
                "t_send": list(self.t_send.pop(phase, ())),
                "t_recv": list(self.t_recv.pop(phase, ())),
            }
        return out


def _receiver(args: argparse.Namespace) -> int:
    """The slave side: takes the receive time first, then decodes and (maybe) acks."""
    rec = _Record()
    ack_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    clock = time.monotonic_ns
    session = None
    cleanup: list[Callable[[], Any]] = []
    if args.stack == "zenoh":
        import zenoh

        from common.protocol import Keys

        keys = Keys(args.session)
        session = _zenoh_session(args)

        def on_sample(sample: zenoh.Sample) -> None:
            t = clock()
            rec.add(t, sample.payload.to_bytes())

        session.declare_subscriber(getattr(keys, args.key), on_sample)
        token = session.liveliness().declare_token(keys.alive("slave"))
        cleanup.append(token.undeclare)
        print(f"{BENCH_READY} role=receiver", flush=True)
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))

        def loop() -> None:
            recv = sock.recv
            while True:
                data = recv(4096)
                t = clock()
                rec.add(t, data)

        threading.Thread(target=loop, daemon=True).start()
        print(f"{BENCH_READY} role=receiver port={sock.getsockname()[1]}", flush=True)
    try:
        for line in sys.stdin:
            words = line.split()
            if not words or words[0] == "quit":
                break
            if words[0] == "ack":
                rec.ack = (ack_sock, ("127.0.0.1", int(words[1])))
                print("ok", flush=True)
            elif words[0] == "noack":
                rec.ack = None
                print("ok", flush=True)
            elif words[0] == "dump":
                phase, expected, wait_s = int(words[1]), int(words[2]), float(words[3])
                deadline = time.monotonic() + wait_s
                while rec.count(phase) < expected and time.monotonic() < deadline:
                    time.sleep(0.01)
                print(f"samples {phase} {json.dumps(rec.take(phase))}", flush=True)
    finally:
        for f in cleanup:
            f()
        if session is not None:
            session.close()
    return 0


def _udprelay(args: argparse.Namespace) -> int:
    """Raw UDP relay: recv, send on; nothing else (the baseline of the Zenoh relay)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", int(args.to))
    print(f"{BENCH_READY} role=udprelay port={sock.getsockname()[1]}", flush=True)

    def loop() -> None:
        recv, send = sock.recv, out.sendto
        while True:
            send(recv(4096), dest)

    threading.Thread(target=loop, daemon=True).start()
    # stdin closed (or a signal) ends the relay
    for _line in sys.stdin:
        pass
    return 0


def _zrelay(args: argparse.Namespace) -> int:
    """A minimal Python Zenoh relay: m2s/tx callback → put on m2s/rx, nothing else."""
    import zenoh

    from common.protocol import Keys

    keys = Keys(args.session)
    session = _zenoh_session(args, mode="router")
    try:
        pub = session.declare_publisher(
            keys.m2s_rx, congestion_control=zenoh.CongestionControl.DROP
        )
        put = pub.put

        def on_sample(sample: zenoh.Sample) -> None:
            put(sample.payload.to_bytes())

        session.declare_subscriber(keys.m2s_tx, on_sample)
        token = session.liveliness().declare_token(keys.alive("netem"))
        print(f"{BENCH_READY} role=zrelay", flush=True)
        for _line in sys.stdin:
            pass
        token.undeclare()
    finally:
        session.close()
    return 0


def _worker_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="benchmark worker (started by the benchmarks)")
    sub = p.add_subparsers(dest="role", required=True)
    for role in ("sender", "receiver", "zrelay"):
        s = sub.add_parser(role)
        s.add_argument("--stack", choices=("zenoh", "udp"), default="zenoh")
        s.add_argument("--connect", help="zenoh: the endpoint to connect to")
        s.add_argument("--listen", help="zenoh: listen here instead (peer, or router: zrelay)")
        s.add_argument("--peer", action="store_true", help="zenoh: connect as a peer")
        s.add_argument("--session", default=SESSION)
        s.add_argument("--no-low-latency", action="store_true")
        s.add_argument("--to", help="udp: port to send to")
        s.add_argument("--key", default="m2s_rx", choices=("m2s_rx", "m2s_tx"))
        s.add_argument("--wait", default="slave,netem", help="sender: tokens to wait for")
    s = sub.add_parser("udprelay")
    s.add_argument("--to", required=True, help="port of the receiver")
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    run = {"sender": _sender, "receiver": _receiver, "udprelay": _udprelay, "zrelay": _zrelay}
    return run[args.role](args)


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(_worker_main())
