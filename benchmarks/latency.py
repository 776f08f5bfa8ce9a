"""One-way master → netem relay → slave latency at zero impairment, against raw UDP.

    python benchmarks/latency.py [--samples 5000] [--warmup 500] [--rounds 3]
                                 [--stacks zenoh,udp,zenoh-noll] [--json FILE]

What runs (every process its own, on loopback, all started here and ended in `finally`):
- zenoh: the REAL relay (`python -m netem --clock realtime -l tcp/127.0.0.1:PORT --session
  bench`, router), a sender that declares `alive/master` and publishes real `master_state`
  payloads on `m2s/tx` (publisher with CongestionControl.BLOCK, as the sites), and a
  receiver that declares `alive/slave` and subscribes `m2s/rx` (a callback, as the sites);
  both are Zenoh clients of the relay, with the low-latency transport (the default);
- udp: the same sender and receiver code over raw UDP sockets, through a Python UDP relay
  process (recv, sendto) — the baseline;
- zenoh-noll: as zenoh, every process with `--no-low-latency`.

Latency = receiver's `time.monotonic_ns()` on arrival − the sender's `time.monotonic_ns()`
just before it encodes the message (one clock for the whole host: exact one-way figures).
Two spacings, each for every stack in the same round (the order alternates per round):
- back to back: the next message leaves when the previous one has arrived; the receiver acks
  over a direct UDP socket after taking its timestamp, so the ack is off the measured path;
- 1 kHz: the sender paces to absolute deadlines with `common.clock.Pacer` (sleep, then spin
  the last 300 µs), as the sites do.
Each phase sends warm-up + samples messages; the warm-up ones are dropped. The ratio
zenoh/udp is taken per round (same round, same spacing) and summarised as median [range].
Issue 3 targets: ratio ≤ 3 at both spacings; back to back p50 ≤ 100 µs, p99 ≤ 300 µs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (
    Children,
    CpuSampler,
    Stack,
    UdpStack,
    ZenohStack,
    latency_us,
    machine_note,
    other_processes_cpu,
    spread,
    summary,
)

SPACINGS = ("b2b", "1khz")
QUANTS = ("p50", "p90", "p99", "p99.9")
TARGET_RATIO = 3.0
TARGET_B2B_P50_US = 100.0
TARGET_B2B_P99_US = 300.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="One-way master → netem relay → slave latency (real relay process) at zero "
        "impairment, back to back and at 1 kHz, against raw UDP through a Python UDP relay "
        "measured in the same run. Prints p50/p99 [µs] and the zenoh/udp ratio.",
    )
    p.add_argument("--samples", type=int, default=5000, help="measured messages per phase")
    p.add_argument("--warmup", type=int, default=500, help="messages dropped at phase start")
    p.add_argument("--rounds", type=int, default=3, help="rounds (every stack, both spacings)")
    p.add_argument(
        "--stacks",
        default="zenoh,udp,zenoh-noll",
        help="comma list of stacks (default: %(default)s); udp is the baseline. Diagnostic "
        "stacks: zenoh-patched (the real relay, timer loop woken only when a message is in "
        "flight), zenoh-pyrelay (a bare Python Zenoh relay), zenoh-router (a bare Zenoh "
        "router, no Python hop), zenoh-direct (peer to peer, no third process)",
    )
    p.add_argument("--period-us", type=int, default=1000, help="spacing of the paced phases")
    p.add_argument("--json", metavar="FILE", help="also write every figure as JSON here")
    return p


# stack name → (topology, low-latency transport); "udp" is the raw-UDP baseline
ZENOH_STACKS = {
    "zenoh": ("relay", True),
    "zenoh-noll": ("relay", False),
    "zenoh-patched": ("patched", True),
    "zenoh-pyrelay": ("pyrelay", True),
    "zenoh-router": ("router", True),
    "zenoh-direct": ("direct", True),
}


def make_stack(children: Children, name: str) -> Stack:
    if name == "udp":
        return UdpStack(children, "udp")
    if name not in ZENOH_STACKS:
        raise SystemExit(f"unknown stack {name!r}: use udp or one of {', '.join(ZENOH_STACKS)}")
    topology, low_latency = ZENOH_STACKS[name]
    return ZenohStack(children, name, topology=topology, low_latency=low_latency)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    names = [s.strip() for s in args.stacks.split(",") if s.strip()]
    print(f"machine: {machine_note()}")
    busy = other_processes_cpu(set(), 1.0)
    print("other busy processes:", ", ".join(f"{n} {p:.0f}%" for n, p in busy) or "none")
    n = args.samples + args.warmup
    modes = {"b2b": "b2b", "1khz": f"period:{args.period_us * 1000}"}
    # results[stack][spacing] = per-round summaries
    results: dict[str, dict[str, list[dict[str, float]]]] = {
        s: {sp: [] for sp in SPACINGS} for s in names
    }
    lost: dict[str, int] = {s: 0 for s in names}
    started = time.perf_counter()
    with Children() as children, CpuSampler(children) as cpu:
        stacks = [make_stack(children, s) for s in names]
        print(f"started {len(stacks)} stacks in {time.perf_counter() - started:.1f} s")
        phase = 0
        for r in range(args.rounds):
            order = stacks if r % 2 == 0 else stacks[::-1]
            for spacing in SPACINGS:
                for st in order:
                    phase += 1
                    rec = st.run_phase(phase, modes[spacing], n)
                    lat = latency_us(rec, args.warmup)
                    lost[st.name] += int(rec["sent"]) - len(rec["seq"])
                    results[st.name][spacing].append(summary(lat))
            print(f"round {r + 1}/{args.rounds} done ({time.perf_counter() - started:.0f} s)")
    wall = time.perf_counter() - started
    print()
    print(
        f"one-way latency [µs], {args.samples} samples per phase after {args.warmup} warm-up, "
        f"{args.rounds} rounds: median over rounds [min-max]"
    )
    print(f"{'stack':<15}{'spacing':<8}" + "".join(f"{q:>18}" for q in QUANTS) + f"{'max':>20}")
    for s in names:
        for sp in SPACINGS:
            rounds = results[s][sp]
            row = [spread([x[q] for x in rounds]) for q in ("p50", "p90", "p99", "p999", "max")]
            print(f"{s:<15}{sp:<8}" + "".join(f"{c:>18}" for c in row[:4]) + f"{row[4]:>20}")
    print(f"messages lost: {lost}")
    print()
    ratios: dict[str, dict[str, dict[str, list[float]]]] = {}
    if "udp" in names:
        print("ratio against udp, same round and spacing: median over rounds [min-max]")
        for s in (x for x in names if x != "udp"):
            ratios[s] = {}
            for sp in SPACINGS:
                ratios[s][sp] = {
                    q: [
                        a[q] / b[q] for a, b in zip(results[s][sp], results["udp"][sp], strict=True)
                    ]
                    for q in ("p50", "p99")
                }
                r50, r99 = ratios[s][sp]["p50"], ratios[s][sp]["p99"]
                print(
                    f"  {s}/udp {sp:<5} p50 {np.median(r50):.2f} [{min(r50):.2f}-{max(r50):.2f}]"
                    f"   p99 {np.median(r99):.2f} [{min(r99):.2f}-{max(r99):.2f}]"
                )
        print()
    if "zenoh" in names:
        print("issue 3 targets (median over rounds):")
        b2b = results["zenoh"]["b2b"]
        p50 = float(np.median([x["p50"] for x in b2b]))
        p99 = float(np.median([x["p99"] for x in b2b]))
        print(
            f"  back to back p50 {p50:.0f} µs (target <= {TARGET_B2B_P50_US:.0f}): "
            f"{'met' if p50 <= TARGET_B2B_P50_US else 'NOT met'}"
        )
        print(
            f"  back to back p99 {p99:.0f} µs (target <= {TARGET_B2B_P99_US:.0f}): "
            f"{'met' if p99 <= TARGET_B2B_P99_US else 'NOT met'}"
        )
        if "zenoh" in ratios:
            for sp in SPACINGS:
                r = float(np.median(ratios["zenoh"][sp]["p50"]))
                print(
                    f"  ratio p50 {sp} {r:.2f} (target <= {TARGET_RATIO:.0f}): "
                    f"{'met' if r <= TARGET_RATIO else 'NOT met'}"
                )
    print(cpu.report())
    print(f"wall {wall:.0f} s")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "machine": machine_note(),
                    "cpu": cpu.report(),
                    "args": vars(args),
                    "results": results,
                    "ratios": ratios,
                    "lost": lost,
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
