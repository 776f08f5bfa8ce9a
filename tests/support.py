"""Helpers the test modules share: free loopback ports, child processes started with a
readiness line and ended by process group, and the lockstep-equals-in-process check."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from telerehab.engine import run_inproc
from telerehab_runtime.files import load_config
from telerehab_runtime.transport import READY_PREFIX


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Process:
    """One child process with captured output; ready when it prints its readiness line."""

    def __init__(
        self,
        name: str,
        args: list[str],
        *,
        prefix: list[str] | None = None,
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
    ) -> None:
        self.name = name
        self.args = args
        self.lines: list[str] = []
        self.ready = threading.Event()
        self.popen = subprocess.Popen(
            [*(prefix or []), sys.executable, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=cwd,
            start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )
        self._pump = threading.Thread(target=self._read, daemon=True)
        self._pump.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))
            if line.startswith(READY_PREFIX):
                self.ready.set()

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.ready.wait(0.05):
            if self.popen.poll() is not None:
                raise AssertionError(
                    f"{self.name} exited ({self.popen.returncode}):\n{self.output}"
                )
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.name} not ready in {timeout_s} s:\n{self.output}")

    def wait_for(self, pattern: str, count: int = 1, timeout_s: float = 30.0) -> re.Match[str]:
        """The count-th output line matching the pattern (polls the lines read so far)."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while True:
            found = [m for line in list(self.lines) if (m := regex.search(line))]
            if len(found) >= count:
                return found[count - 1]
            if self.popen.poll() is not None and not self._pump.is_alive():
                raise AssertionError(
                    f"{self.name} exited ({self.popen.returncode}):\n{self.output}"
                )
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"{self.name}: no {pattern!r} in {timeout_s} s:\n{self.output}"
                )
            time.sleep(0.02)  # polls the lines the pump thread has read

    def wait(self, timeout_s: float = 60.0) -> int:
        try:
            code = self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(
                f"{self.name} did not finish in {timeout_s} s:\n{self.output}"
            ) from None
        self._pump.join(5)
        return code

    def signal(self, sig: int) -> None:
        """`sig` to the child's process group (nothing once it has exited)."""
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, sig)

    def kill(self) -> None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGKILL)
            self.popen.wait(10)


class Processes:
    """Starts processes for one test and ends every one of them afterwards."""

    def __init__(self) -> None:
        self.all: list[Process] = []

    def start(self, name: str, module: str, *args: str, prefix: list[str] | None = None) -> Process:
        proc = Process(name, ["-m", module, *args], prefix=prefix)
        self.all.append(proc)
        return proc

    def close(self) -> None:
        for proc in self.all:
            proc.signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for proc in self.all:
            try:
                proc.popen.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()


# SCHED_FIFO priority of a test thread that times a fault: above the sites' loops (10)
FAULT_TIMER_PRIORITY = 20


@contextlib.contextmanager
def timing_a_fault() -> Iterator[None]:
    """Run the block in SCHED_FIFO above the sites' loops, where permitted: a test that
    freezes a process for 50 ms and then reads the clock must not itself wait behind the
    realtime processes for the CPU (beside them, on a slow 2-CPU VM, a 0.4 s sleep lasted
    0.54-0.58 s, and the clock read after a SIGCONT came 130 ms late)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FAULT_TIMER_PRIORITY))
    except (PermissionError, OSError):
        yield  # the normal scheduler: the fault may last longer than asked
        return
    try:
        yield
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def common_args(session: str, out: Path, role: str, clock: str = "lockstep") -> list[str]:
    """The arguments every process of a test run shares."""
    return [
        "--session",
        session,
        "--clock",
        clock,
        "--out",
        str(out / role),
        "--peer-timeout",
        "20",
        "--log-level",
        "WARNING",
    ]


def run_three(
    procs: Processes,
    tmp: Path,
    port: int,
    *,
    session: str = "t",
    clock: str = "lockstep",
    config_args: tuple[str, ...] = (),
    relay_args: tuple[str, ...] = (),
    timeout_s: float = 90.0,
) -> dict[str, int]:
    """Relay (listening), then master and slave (connecting); wait for all to finish."""
    endpoint = f"tcp/127.0.0.1:{port}"
    relay = procs.start(
        "netem",
        "netem",
        "-l",
        endpoint,
        *common_args(session, tmp, "netem", clock),
        *config_args,
        *relay_args,
    )
    relay.wait_ready()
    sites = {
        role: procs.start(
            role,
            f"{role}_site",
            "-e",
            endpoint,
            *common_args(session, tmp, role, clock),
            *config_args,
        )
        for role in ("master", "slave")
    }
    for p in sites.values():
        p.wait_ready()
    codes = {name: p.wait(timeout_s) for name, p in {**sites, "netem": relay}.items()}
    for name, code in codes.items():
        assert code == 0, f"{name} exited {code}:\n{procs_output(procs, name)}"
    return codes


def procs_output(procs: Processes, name: str) -> str:
    return "\n".join(p.output for p in procs.all if p.name == name)


def site_table(out: Path, role: str) -> dict[str, np.ndarray]:
    table = pq.read_table(out / role / f"{role}.parquet")
    return {c: table.column(c).to_numpy() for c in table.column_names}


def assert_same_as_inproc(out: Path, overrides: list[str]) -> None:
    run = run_inproc(load_config(None, overrides))
    for role, core in (("master", run.master), ("slave", run.slave)):
        zenoh = site_table(out, role)
        mine = np.column_stack([zenoh[c] for c in core.trace.columns])
        assert mine.tobytes() == core.trace.array().tobytes(), f"{role} trace differs"
