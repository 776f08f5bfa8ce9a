"""What a starved control loop does to the slave's Ĥ: both cores on simulated wall clocks.

    python benchmarks/starved_adaptation.py [--duration 20] [--seeds 4] [--profiles ...]

A live site whose loop is starved of CPU (a slow or busy VM) wakes late, then runs the late
ticks back to back (`Pacer`), and its peer's samples arrive in bursts or not at all. This
replays that without Zenoh or a clock: the master and slave cores tick as the realtime loop
does (publish, apply what arrived, step), each tick at its own simulated wall time, with
seeded stalls before some ticks (exponential, `p` per tick, mean `mean_ms`; and rarer long
ones, uniform in 50-150 ms, `long_p` per tick: most past the 100 ms watchdog); a state
crosses in LATENCY_NS. Deterministic for a seed. With the defaults, `long` and `short+long`
hold 1-5 times in 20 s, `storm` 14-23 times (the 10-minute run on a starved VM in
docs/BENCHMARKS.md: 213 holds in 600 s; its worst 10 s run: 16 % of the ticks in HOLD).

Per profile and seed it prints the number of holds, the slave's % of ticks in RUN / DEGRADED
/ HOLD, Ĥ at the end and its worst error against H, and where Ĥ moved: the sum of |ΔĤ_y|
over the ticks that followed the received samples as they were ("RUN as received"), the
resume glides and catch-up fades ("RUN smoothed"), DEGRADED and HOLD. The baseline, in the
same run, is the in-process engine (no stall) at the same duration.
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import random
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import machine_note

from common.config import Config
from common.protocol import SAFETY_STATES
from master_site.core import MasterCore
from slave_site.core import SlaveCore
from telerehab.engine import run_inproc
from telerehab_runtime.files import load_config, load_trajectory

# one-way latency of a state (a loopback put through the relay) [ns]
LATENCY_NS = 300_000
# what a tick's work takes on the simulated wall clock [ns]
WORK_NS = 100_000
# (name, p, mean_ms, long_p): stalls per tick, their mean, long stalls per tick
PROFILES = {
    "none": (0.0, 1.0, 0.0),
    "short": (0.02, 10.0, 0.0),
    "short+long": (0.02, 10.0, 0.0003),
    "long": (0.0, 10.0, 0.0003),
    # ~2 holds a second: the slave glides back from one hold into the next
    "storm": (0.02, 10.0, 0.002),
}
LONG_MS = (50.0, 150.0)
RUN, DEGRADED, HOLD = (SAFETY_STATES.index(s) for s in ("RUN", "DEGRADED", "HOLD"))


def tick_times(
    n: int, dt_ns: int, rng: random.Random, p: float, mean_ms: float, long_p: float
) -> list[int]:
    """When each of n ticks begins [ns]: due at k·dt, after the previous tick's work, later
    by a stall where one falls."""
    begins, free = [], 0
    for k in range(n):
        begin = max(k * dt_ns, free)
        if p and rng.random() < p:
            begin += int(rng.expovariate(1.0 / mean_ms) * 1e6)
        if long_p and rng.random() < long_p:
            begin += int(rng.uniform(*LONG_MS) * 1e6)
        begins.append(begin)
        free = begin + WORK_NS
    return begins


def starved_run(cfg: Config, seed: int, p: float, mean_ms: float, long_p: float):
    """The slave core after a run of both cores on stalled clocks, and per tick whether its
    reference was smoothed (a glide or a catch-up fade)."""
    trajectory = load_trajectory(cfg)
    master, slave = MasterCore(cfg, trajectory), SlaveCore(cfg, trajectory)
    n, dt_ns = cfg.run.n_ticks, cfg.run.dt_ns
    rng = random.Random(seed)
    events = sorted(
        [(b, 0, k) for k, b in enumerate(tick_times(n, dt_ns, rng, p, mean_ms, long_p))]
        + [(b, 1, k) for k, b in enumerate(tick_times(n, dt_ns, rng, p, mean_ms, long_p))]
    )
    cores = (master, slave)
    inboxes: tuple[list, list] = ([], [])  # (arrival ns, tick, record) per receiving core
    smoothed = []
    for begin, i, k in events:
        core = cores[i]
        record = core.state_record(begin)
        inbox = inboxes[i]
        while inbox and inbox[0][0] <= begin:
            arrival, _, msg = heapq.heappop(inbox)
            core.receive_record(msg, arrival)
        heapq.heappush(inboxes[1 - i], (begin + LATENCY_NS, k, record))
        core.step()
        if i == 1:
            smoothed.append(slave._glide is not None or slave._ride.smoothing)
    return slave, np.array(smoothed)


def movement(slave: SlaveCore, smoothed: np.ndarray) -> dict[str, float]:
    """Σ|ΔĤ_y| over the ticks of each kind (the change made by tick k shows at row k+1)."""
    d = slave.trace.columns_dict()
    H = d["Hhat_y_kg"]
    change = np.abs(np.diff(H))
    state = d["safety"].astype(int)[:-1]
    smooth = smoothed[: len(change)]
    return {
        "RUN as received": float(change[(state == RUN) & ~smooth].sum()),
        "RUN smoothed": float(change[(state == RUN) & smooth].sum()),
        "DEGRADED": float(change[state == DEGRADED].sum()),
        "HOLD": float(change[state == HOLD].sum()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--seeds", type=int, default=4, help="runs per profile")
    ap.add_argument("--profiles", default=",".join(PROFILES), help="of " + ", ".join(PROFILES))
    args = ap.parse_args(argv)
    cfg0 = load_config(None)
    cfg = dataclasses.replace(cfg0, run=dataclasses.replace(cfg0.run, duration_s=args.duration))
    H = np.array(cfg.slave.H_true_kg)
    print(machine_note())
    print(f"{args.duration:g} s per run; stalls per tick: p (mean ms), long_p ({LONG_MS} ms)")
    base = np.array(run_inproc(cfg).slave.impedance.H_hat)
    print(f"baseline, in process: Ĥ {np.round(base, 3)}, worst error "
          f"{np.max(np.abs(base - H) / H) * 100:.1f} %")  # fmt: skip
    for name in args.profiles.split(","):
        p, mean_ms, long_p = PROFILES[name]
        print(f"\nprofile {name}: p {p:g} ({mean_ms:g} ms), long_p {long_p:g}")
        for seed in range(args.seeds):
            start = time.perf_counter()
            slave, smoothed = starved_run(cfg, seed, p, mean_ms, long_p)
            state = slave.trace.columns_dict()["safety"].astype(int)
            share = np.bincount(state, minlength=len(SAFETY_STATES)) / len(state) * 100
            holds = int(np.sum((state[1:] == HOLD) & (state[:-1] != HOLD)))
            H_hat = np.array(slave.impedance.H_hat)
            moved = movement(slave, smoothed)
            print(
                f"  seed {seed}: {holds} holds, RUN / DEGRADED / HOLD {share[RUN]:.1f} / "
                f"{share[DEGRADED]:.1f} / {share[HOLD]:.1f} %, Ĥ {np.round(H_hat, 3)}, worst error "
                f"{np.max(np.abs(H_hat - H) / H) * 100:.1f} %; Σ|ΔĤ_y| "
                + ", ".join(f"{k} {v:.2f}" for k, v in moved.items())
                + f" kg ({time.perf_counter() - start:.1f} s)"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
