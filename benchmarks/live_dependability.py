"""How dependable a live (realtime) session is with the project's own defaults.

    python benchmarks/live_dependability.py [--runs 10] [--duration 10] [--cases ...]
                                            [--long-minutes 0] [--json FILE]

Cases, each `--runs` times on this machine:
- `run`: `telerehab run --duration D --quiet --no-figures` with every default (Rerun on: the
  viewer bridge records run.rrd; SCHED_FIFO loops where permitted);
- `by-hand`: the three programs started as the README's two-host section says (relay, then
  slave and master connecting to it, no `--rt-priority`), then `telerehab merge`;
- `run+hog`, `by-hand+hog`: the same beside a one-core CPU hog (a busy Python process).
Baselines, measured in the same run:
- a bare 1 kHz `Pacer` loop with no work and no Zenoh, alone for 3 s before each case
  (`baseline`), the floor of this machine's timing, and `telerehab check`'s verdict then
  (its loop in SCHED_FIFO, 3 s);
- the same loop as a probe *beside* every run, one pinned to each CPU (SCHED_FIFO where
  permitted, no spin: ~5 % of a CPU each): when one wakes more than 1 ms late, the machine
  stalled (a VM's host may stop one of its CPUs alone: an unpinned probe on the other one
  would not see it). A site's deadline miss that overlaps a probe stall (±1 ms) is counted as
  the machine's; the rest as the stack's own;
- the CPU time the VM's host took from it during each run (/proc/stat's `steal`, summed over
  the CPUs; 0 on bare metal or where the hypervisor does not report it);
- the in-process engine's Ĥ at the same duration (the live Ĥ is compared with it).

Per case it prints: unplanned HOLDs (any HOLD before the end of the run), % of slave ticks in
RUN / DEGRADED / HOLD (worst run and median), deadline-miss rate (worst site of each run) with
the probes' and the share not explained by a machine stall, the host's steal, period jitter
p99, control-thread work p50 / p99, tick 0 after the command started, Ĥ, and the processes'
RSS at start and end.
`--long-minutes M` adds one `run` of M minutes that samples every process's RSS over time
(the memory must stay flat after start-up).

Before measuring, the project's sources are byte-compiled (`compileall`), as any first run
leaves them: under PYTHONDONTWRITEBYTECODE=1 (set here, and in many Docker images) Python
would compile ~35 modules in each of the four processes at every start, ~60 ms of CPU each,
which tick 0 would count. `--no-compile` measures without.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (
    REPO,
    Children,
    engine_tick_us,
    free_tcp_port,
    machine_note,
    python_loop_ms,
)

from common.protocol import SAFETY_STATES

HOLD = SAFETY_STATES.index("HOLD")
ROLES = ("master", "slave", "netem", "viz")


def rss_mb(pid: int) -> float | None:
    """Resident memory of a process [MB], None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def children_of(pid: int) -> dict[int, str]:
    """The direct children of a process: pid -> command line."""
    out = {}
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(p.name)] = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


def role_of(cmdline: str) -> str | None:
    for role, mark in (
        ("master", "master_site"),
        ("slave", "slave_site"),
        ("netem", "-m netem"),
        ("viz", " viz "),
    ):
        if mark in cmdline:
            return role
    return None


class RssWatch:
    """Samples the RSS of the given processes (and of a launcher's children) every period."""

    def __init__(self, period_s: float = 0.5) -> None:
        self.period_s = period_s
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self.t0 = time.monotonic()

    def sample(self, pids: dict[int, str]) -> None:
        t = time.monotonic() - self.t0
        for pid, role in pids.items():
            mb = rss_mb(pid)
            if mb is not None:
                self.samples.setdefault(role, []).append((t, mb))

    def start_end(self) -> dict[str, tuple[float, float]]:
        return {r: (s[0][1], s[-1][1]) for r, s in self.samples.items() if s}

    def growth_after(self, t_s: float, until_s: float = float("inf")) -> dict[str, float]:
        """RSS growth of each process after t_s [MB]: the last sample up to until_s minus the
        first after t_s."""
        out = {}
        for role, s in self.samples.items():
            later = [mb for t, mb in s if t_s <= t <= until_s]
            if len(later) >= 2:
                out[role] = later[-1] - later[0]
        return out

    def peak_after(self, t_s: float) -> dict[str, float]:
        """The highest RSS of each process after t_s [MB] minus its last sample before."""
        out = {}
        for role, s in self.samples.items():
            before = [mb for t, mb in s if t < t_s]
            after = [mb for t, mb in s if t >= t_s]
            if before and after:
                out[role] = max(after) - before[-1]
        return out


PROBE_CODE = """
import os, signal, sys, time
import numpy as np
from telerehab_runtime.clock import Pacer
from telerehab_runtime.realtime import make_realtime
cpu = int(sys.argv[2])
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
make_realtime(10)
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
pacer = Pacer(1_000_000, time.monotonic_ns() + 10_000_000, spin_ns=0)
starts = []
print("probe-ready", flush=True)
k = 0
while not stop:
    starts.append(pacer.wait(k))
    k += 1
np.save(sys.argv[1], np.array([pacer.start_ns, *starts], dtype=np.int64))
"""
# a probe tick this late [ns] means the machine stalled; a site's miss within PROBE_SLACK_NS
# of such a stall is the machine's
PROBE_STALL_NS = 1_000_000
PROBE_SLACK_NS = 1_000_000


def usable_cpus() -> list[int]:
    """The CPUs this process may run on (one probe is pinned to each)."""
    return sorted(os.sched_getaffinity(0))


def steal_ms() -> float:
    """Time the hypervisor gave this VM's CPUs to others so far, summed over the CPUs [ms]:
    /proc/stat's `steal` (its 8th figure), in USER_HZ ticks. 0 where not reported."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return 0.0
    ticks = int(fields[8]) if len(fields) > 8 else 0
    return 1e3 * ticks / os.sysconf("SC_CLK_TCK")


class Probe:
    """A bare 1 kHz loop beside a run, pinned to one CPU (`cpu`, or unpinned: -1): when the
    VM stops that CPU, or something takes it, it shows."""

    def __init__(self, path: Path, cpu: int = -1) -> None:
        self.path = path
        self.popen = subprocess.Popen(
            [sys.executable, "-c", PROBE_CODE, str(path), str(cpu)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.popen.stdout is not None
        line = self.popen.stdout.readline()
        if not line.startswith("probe-ready"):
            raise RuntimeError(f"the probe did not start: {line!r}")

    def stop(self) -> dict[str, np.ndarray]:
        """End it; its tick deadlines and wake-ups [ns, monotonic]."""
        self.popen.terminate()
        self.popen.wait(10)
        a = np.load(self.path)
        start_ns, starts = int(a[0]), a[1:]
        deadline = start_ns + np.arange(len(starts), dtype=np.int64) * 1_000_000
        return {"deadline_ns": deadline, "start_ns": starts}


def machine_share(
    site: dict[str, np.ndarray], probes: list[dict[str, np.ndarray]]
) -> dict[str, Any]:
    """The probes' misses over the site's run (the worst probe's rate), and how many of the
    site's misses overlap a machine stall: any probe more than PROBE_STALL_NS late,
    ± PROBE_SLACK_NS (a probe pinned to each CPU: the VM may stop one CPU alone)."""
    period = 1_000_000
    first, last = site["deadline_ns"][0], site["deadline_ns"][-1]
    rates, stalls_ms, s0, s1 = [], [], [], []
    for probe in probes:
        inside = (probe["deadline_ns"] >= first) & (probe["deadline_ns"] <= last)
        p_late = probe["start_ns"][inside] - probe["deadline_ns"][inside]
        rates.append(float(np.mean(p_late > period)) if len(p_late) else 0.0)
        stalled = p_late > PROBE_STALL_NS
        s0.append(probe["deadline_ns"][inside][stalled] - PROBE_SLACK_NS)
        s1.append(probe["start_ns"][inside][stalled] + PROBE_SLACK_NS)
        # one stall is a run of late probe ticks: its worst lateness
        idx = np.flatnonzero(stalled)
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(idx) else []
        stalls_ms += [round(float(p_late[r].max()) / 1e6, 1) for r in runs]
    order = np.argsort(np.concatenate(s0), kind="stable")
    begin, end = np.concatenate(s0)[order], np.concatenate(s1)[order]
    missed = site["end_ns"] > site["deadline_ns"] + period
    a, b = site["deadline_ns"][missed], site["end_ns"][missed]
    explained = 0
    if len(begin) and len(a):
        reach = np.maximum.accumulate(end)
        idx = np.searchsorted(begin, b, side="right")  # stalls that begin before the miss ends
        explained = int(np.sum((idx > 0) & (reach[np.maximum(idx - 1, 0)] >= a)))
    n_missed = int(missed.sum())
    return {
        "probe_miss_rate": max(rates, default=0.0),
        "probe_stalls_ms": sorted(stalls_ms, reverse=True)[:20],
        "site_misses": n_missed,
        "site_misses_with_machine_stall": explained,
        "own_miss_rate": (n_missed - explained) / max(len(missed), 1),
    }


def inproc_H_hat(duration_s: float) -> list[float]:
    """Ĥ at the end of an in-process run of the same duration (the live runs' reference)."""
    import dataclasses

    from common.config import Config
    from telerehab.engine import run_inproc

    cfg = Config()
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, duration_s=duration_s))
    return list(run_inproc(cfg).metrics()["slave"]["H_hat_final"])


PACKAGES = ("common", "master_site", "slave_site", "netem", "telerehab", "telerehab_runtime")


def bytecode(compile_first: bool) -> str:
    """Byte-compile the project's packages (Python reads a cache it may not write), or say
    how the cache stands."""
    if compile_first:
        import compileall

        ok = all(compileall.compile_dir(REPO / d, quiet=1) for d in PACKAGES)
        return "compiled before the runs" if ok else "compiling failed"
    cached = sys.flags.dont_write_bytecode
    return "left as it is" + (" (PYTHONDONTWRITEBYTECODE=1)" if cached else "")


def hog() -> subprocess.Popen[bytes]:
    """One core busy: a Python spin loop."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def watch_until_done(
    procs: dict[int, str], popens: list[Any], watch: RssWatch, launcher: int | None
) -> None:
    while any(p.poll() is None for p in popens):
        if launcher is not None:
            for pid, cmd in children_of(launcher).items():
                role = role_of(cmd)
                if role is not None:
                    procs[pid] = role
        watch.sample(procs)
        time.sleep(watch.period_s)


def run_case_launcher(out: Path, duration: float, watch: RssWatch) -> int:
    """`telerehab run`; returns when it was started [ns, monotonic]."""
    cmd = [
        sys.executable,
        "-m",
        "telerehab.cli",
        "run",
        "--duration",
        str(duration),
        "--quiet",
        "--no-figures",
        "--out",
        str(out),
        "--session",
        f"dep{os.getpid()}",
    ]
    started = time.monotonic_ns()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    watch_until_done({}, [proc], watch, proc.pid)
    output = proc.stdout.read().decode() if proc.stdout else ""
    if proc.returncode != 0:
        raise RuntimeError(f"telerehab run exited {proc.returncode}:\n{output[-3000:]}")
    return started


def run_case_by_hand(out: Path, duration: float, watch: RssWatch) -> int:
    """The README's two-host commands, on one host; returns when the first was started."""
    started = time.monotonic_ns()
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    session = f"hand{os.getpid()}"
    common = ["--session", session, "--duration", str(duration)]
    with Children() as children:
        relay = children.start(
            "netem",
            [
                sys.executable,
                "-m",
                "netem",
                *common,
                "-l",
                f"tcp/127.0.0.1:{port}",
                "--out",
                str(out / "netem"),
            ],
        )
        relay.wait_line("telerehab-ready", 60)
        slave = children.start(
            "slave",
            [sys.executable, "-m", "slave_site", *common, "-e", ep, "--out", str(out / "slave")],
        )
        master = children.start(
            "master",
            [sys.executable, "-m", "master_site", *common, "-e", ep, "--out", str(out / "master")],
        )
        pids = {relay.popen.pid: "netem", slave.popen.pid: "slave", master.popen.pid: "master"}
        watch_until_done(pids, [c.popen for c in (relay, slave, master)], watch, None)
        for c in (relay, slave, master):
            if c.popen.returncode != 0:
                raise RuntimeError(f"{c.name} exited {c.popen.returncode}:\n{c.tail()}")
    done = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "merge", str(out), "--no-figures"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        raise RuntimeError(f"telerehab merge failed:\n{done.stderr}")
    return started


def figures(
    out: Path, watch: RssWatch, started_ns: int, probes: list[dict[str, np.ndarray]] | None
) -> dict[str, Any]:
    """What one run shows, from its own outputs (and the probes' ticks beside it)."""
    import pyarrow.parquet as pq

    slave = pq.read_table(out / "slave" / "slave.parquet")
    state = slave.column("safety").to_numpy().astype(int)
    n = len(state)
    # the end of a run brakes (STOPPED); a HOLD before that is unplanned
    holds = np.flatnonzero((state == HOLD) & (np.roll(state, 1) != HOLD))
    share = {name: float(np.mean(state == i)) for i, name in enumerate(SAFETY_STATES)}
    merged = json.loads((out / "metrics.json").read_text())["slave"]
    hold_notes = hold_descriptions(slave, state, holds, merged["safety"]["events"])
    sites = {}
    for role in ("master", "slave"):
        t = json.loads((out / role / f"{role}.json").read_text())["timing"]
        sites[role] = {
            "miss_rate": t["deadline_miss_rate"],
            "jitter_p99_us": t["period_jitter_us"]["p99"],
            "work_p50_us": t["work_us"]["p50"],
            "work_p99_us": t["work_us"]["p99"],
            "stalls": t["stall_count"],
        }
        if probes is not None:
            times = pq.read_table(out / role / f"{role}_timing.parquet")
            arrays = {c: times.column(c).to_numpy() for c in times.column_names}
            sites[role].update(machine_share(arrays, probes))
        if role == "master":
            tick0_s = (t["tick0_mono_ns"] - started_ns) / 1e9
    return {
        "tick0_after_start_s": tick0_s,
        "ticks": n,
        "unplanned_holds": len(holds),
        "holds": hold_notes,
        "share": share,
        "sites": sites,
        "H_hat_final": merged["H_hat_final"],
        "rss_mb": watch.start_end(),
    }


def hold_descriptions(
    slave: Any, state: np.ndarray, starts: np.ndarray, events: list[dict[str, Any]]
) -> list[str]:
    """Each unplanned hold: when, why (the supervisor's reason, where metrics.json's
    `events` list the transition), the link's gap as it began and how long it lasted."""
    t = slave.column("t_s").to_numpy()
    gap = slave.column("link_gap_ms").to_numpy()
    reasons = {round(e["t_s"], 3): e["reason"] for e in events if e["to"] == "HOLD"}
    notes = []
    for i in starts:
        after = np.flatnonzero(state[i:] != HOLD)
        end = i + (after[0] if len(after) else len(state) - i)
        why = reasons.get(round(float(t[i]), 3), "reason not listed")
        held_ms = 1e3 * (t[end - 1] - t[i])
        notes.append(f"{why} at {t[i]:.3f} s (link gap {gap[i]:.0f} ms), held {held_ms:.0f} ms")
    return notes


def bare_pacer(seconds: float) -> dict[str, Any]:
    """The floor: a 1 kHz Pacer loop doing nothing, under the normal scheduler, in a fresh
    process (`telerehab check`'s loop)."""
    code = (
        "import json\n"
        "from telerehab.check import bare_loop\n"
        f"print(json.dumps(bare_loop({seconds!r}, rt_priority=0)[0]))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    s = json.loads(done.stdout)
    return {"miss_rate": s["deadline_miss_rate"], "jitter_p99_us": s["period_jitter_us"]["p99"]}


def host_check(seconds: float) -> dict[str, Any]:
    """`telerehab check --json` (its loop in SCHED_FIFO, as the sites' where permitted): the
    verdict and the loop's miss rate."""
    done = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "check", "--json", "--seconds", str(seconds)],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    report = json.loads(done.stdout)
    return {"verdict": report["verdict"], "loop_miss_rate": report["loop"]["deadline_miss_rate"]}


def summarise(
    case: str, runs: list[dict[str, Any]], base: dict[str, Any], h_ref: list[float]
) -> dict[str, Any]:
    def worst_site(key: str) -> list[float]:
        return [max(s[key] for s in r["sites"].values()) for r in runs]

    worst_miss = worst_site("miss_rate")
    own_miss = worst_site("own_miss_rate")
    probe_miss = [max(s["probe_miss_rate"] for s in r["sites"].values()) for r in runs]
    jitter, work50, work99 = (
        worst_site("jitter_p99_us"),
        worst_site("work_p50_us"),
        worst_site("work_p99_us"),
    )
    run_share = [r["share"]["RUN"] for r in runs]
    holds = [r["unplanned_holds"] for r in runs]
    tick0 = [r["tick0_after_start_s"] for r in runs]
    steal = [r["steal_ms"] for r in runs]
    h_err = [max(abs(h - 2.0) / 2.0 for h in r["H_hat_final"]) for r in runs]

    def spread(x: list[float], scale: float = 1.0) -> dict[str, float]:
        return {"median": scale * statistics.median(x), "worst": scale * max(x)}

    out = {
        "runs": len(runs),
        "runs_with_unplanned_hold": sum(1 for h in holds if h),
        "RUN_pct": {"worst": 100 * min(run_share), "median": 100 * statistics.median(run_share)},
        "DEGRADED_pct_worst": 100 * max(r["share"]["DEGRADED"] for r in runs),
        "HOLD_pct_worst": 100 * max(r["share"]["HOLD"] for r in runs),
        "miss_rate_pct": spread(worst_miss, 100),
        "own_miss_rate_pct": spread(own_miss, 100),
        "probe_miss_rate_pct": spread(probe_miss, 100),
        "steal_ms": spread(steal),
        "jitter_p99_us": spread(jitter),
        "work_p50_us_worst": max(work50),
        "work_p99_us": spread(work99),
        "tick0_after_start_s": spread(tick0),
        "H_hat_final_worst_rel_err": max(h_err),
        "H_hat_inproc_rel_err": max(abs(h - 2.0) / 2.0 for h in h_ref),
        "rss_mb": runs[-1]["rss_mb"],
        "baseline": base,
        # against at least 1 µs: a quiet bare loop spins to its deadline, with a p99 near 0
        "jitter_ratio_to_baseline": statistics.median(jitter) / max(base["jitter_p99_us"], 1.0),
    }
    m, o, pr = out["miss_rate_pct"], out["own_miss_rate_pct"], out["probe_miss_rate_pct"]
    print(
        f"{case:<12} runs {len(runs):>2}  unplanned HOLD in {out['runs_with_unplanned_hold']} "
        f"runs  RUN % worst {out['RUN_pct']['worst']:.2f} median {out['RUN_pct']['median']:.2f}  "
        f"DEGRADED % worst {out['DEGRADED_pct_worst']:.2f}\n"
        f"             misses % median {m['median']:.3f} worst {m['worst']:.3f}; not during a "
        f"machine stall: median {o['median']:.3f} worst {o['worst']:.3f}; the probes beside: "
        f"median {pr['median']:.3f} worst {pr['worst']:.3f}; the host's steal: median "
        f"{out['steal_ms']['median']:.0f} worst {out['steal_ms']['worst']:.0f} ms (bare loop alone "
        f"{100 * base['miss_rate']:.3f}; CPU speed {base['python_loop_ms']:.0f} ms per 10^6 "
        f"loop iterations, the engine in process {base['engine_tick_us']:.0f} µs per tick; "
        f"telerehab check: {base['check']['verdict']}, its loop in SCHED_FIFO missed "
        f"{100 * base['check']['loop_miss_rate']:.2f} %)\n"
        f"             jitter p99 µs median {out['jitter_p99_us']['median']:.0f} worst "
        f"{out['jitter_p99_us']['worst']:.0f} (bare loop {base['jitter_p99_us']:.1f}, ratio "
        f"{out['jitter_ratio_to_baseline']:.1f} to max(bare loop, 1 µs))  work p50 "
        f"{out['work_p50_us_worst']:.0f} p99 "
        f"median {out['work_p99_us']['median']:.0f} worst {out['work_p99_us']['worst']:.0f} µs  "
        f"tick 0 after the start s median {out['tick0_after_start_s']['median']:.2f} worst "
        f"{out['tick0_after_start_s']['worst']:.2f}\n"
        f"             Ĥ worst error {100 * out['H_hat_final_worst_rel_err']:.1f} % (in process, "
        f"same duration: {100 * out['H_hat_inproc_rel_err']:.1f} %)",
        flush=True,
    )
    print(
        "             RSS MB start -> end: "
        + ", ".join(f"{r} {a:.0f} -> {b:.0f}" for r, (a, b) in sorted(out["rss_mb"].items())),
        flush=True,
    )
    for i, r in enumerate(runs):
        worst = max(r["sites"].values(), key=lambda x: x["miss_rate"])
        print(
            f"               run {i}: RUN {100 * r['share']['RUN']:.2f} %, holds "
            f"{r['unplanned_holds']}, misses {100 * worst['miss_rate']:.3f} % "
            f"({worst['site_misses_with_machine_stall']} of {worst['site_misses']} during "
            f"probe stalls {worst['probe_stalls_ms'][:6]} ms; steal {r['steal_ms']:.0f} ms), "
            "tick 0 "
            f"{r['tick0_after_start_s']:.2f} s" + "".join(f"; HOLD: {h}" for h in r["holds"]),
            flush=True,
        )
    return out


def one_run(case: str, out: Path, duration: float, watch: RssWatch) -> dict[str, Any]:
    probes = [Probe(out.with_suffix(f".probe{cpu}.npy"), cpu) for cpu in usable_cpus()]
    stolen = steal_ms()
    try:
        if case.startswith("run"):
            started = run_case_launcher(out, duration, watch)
        else:
            started = run_case_by_hand(out, duration, watch)
    finally:
        stolen = steal_ms() - stolen
        ticks = [p.stop() for p in probes]
    return {**figures(out, watch, started, ticks), "steal_ms": stolen}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=10, help="runs per case (default 10)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of each run (default 10)")
    p.add_argument(
        "--cases",
        default="run,by-hand,run+hog,by-hand+hog",
        help="comma-separated cases to run, of run, by-hand, run+hog, by-hand+hog "
        "(default all; '' for none)",
    )
    p.add_argument(
        "--long-minutes",
        type=float,
        default=0.0,
        metavar="M",
        help="add one run of M minutes that samples every process's RSS (default 0: none)",
    )
    p.add_argument("--json", metavar="FILE", help="also write every figure to FILE as JSON")
    p.add_argument("--no-compile", action="store_true", help="leave the bytecode cache as it is")
    args = p.parse_args(argv)
    machine = machine_note()
    print(f"machine: {machine}", flush=True)
    results: dict[str, Any] = {"machine": machine, "bytecode": bytecode(not args.no_compile)}
    print(f"bytecode: {results['bytecode']}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="live-dep-"))
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    h_ref = inproc_H_hat(args.duration) if cases else []
    for case in cases:
        hogged = case.endswith("+hog")
        h = hog() if hogged else None
        try:
            # this VM kind's speed changes by 2-4x over an hour: measured before each case
            base = {
                **bare_pacer(3.0),
                "python_loop_ms": python_loop_ms(),
                "engine_tick_us": engine_tick_us(),
                "check": host_check(3.0),
            }
            runs = [
                one_run(case, work / f"{case}-{i}", args.duration, RssWatch())
                for i in range(args.runs)
            ]
            results[case] = summarise(case, runs, base, h_ref)
        finally:
            if h is not None:
                h.kill()
                h.wait()
        if args.json:  # each case as it completes
            Path(args.json).write_text(json.dumps(results, indent=1, default=float))
    if args.long_minutes > 0:
        out = work / "long"
        watch = RssWatch(period_s=5.0)
        r = one_run("run", out, args.long_minutes * 60, watch)
        # while it ticks (the watch's clock starts with the command), then the exit on its own:
        # the copy of the streamed trace into Parquet takes its row groups' memory for a moment
        end_s = r["tick0_after_start_s"] + args.long_minutes * 60
        growth = watch.growth_after(10.0, end_s)
        at_exit = watch.peak_after(end_s)
        results["long"] = {
            **r,
            "rss_growth_after_10s_mb": growth,
            "rss_exit_peak_mb": at_exit,
            "rss_samples": watch.samples,
        }
        print(
            f"long run {args.long_minutes:g} min: RSS growth from 10 s to the last tick [MB]: "
            + ", ".join(f"{k} {v:+.1f}" for k, v in sorted(growth.items()))
            + "; at the exit, above that: "
            + ", ".join(f"{k} {v:+.1f}" for k, v in sorted(at_exit.items()))
            + f"; unplanned HOLDs {r['unplanned_holds']}, RUN {100 * r['share']['RUN']:.2f} %, "
            + "misses "
            + ", ".join(
                f"{role} {100 * x['miss_rate']:.3f} % ({x['site_misses_with_machine_stall']} of "
                f"{x['site_misses']} during machine stalls)"
                for role, x in r["sites"].items()
            )
            + f"; the host's steal {r['steal_ms']:.0f} ms"
            + "".join(f"; HOLD: {h}" for h in r["holds"]),
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
