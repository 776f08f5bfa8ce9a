"""Configured vs measured delay and loss through the REAL netem relay at 1 kHz.

    python benchmarks/netem_fidelity.py [--samples 5000] [--warmup 200] [--seed 7]
                                        [--cases all|delay|loss|SPEC;...] [--json FILE]

For every case a fresh relay (`python -m netem --clock realtime --m2s SPEC --seed S`) is
started with a sender (the master: real `master_state` at 1 kHz, absolute-deadline pacing)
and a receiver (the slave, subscribed to `m2s/rx`), as in benchmarks/latency.py. Cases: zero
impairment (the latency floor of this run), `delay 50ms 5ms distribution uniform|normal|
pareto|paretonormal`, `loss 2%`, `loss 10%`, `loss gemodel 1% 30%`.

Delay. The delay the relay drew for a message is not visible from outside, but the model is
pure and seeded: `netem.model.make_channel(spec, channel_seed(seed, "m2s"))` pushed the same
number of messages offline draws the same delays, message for message, as the relay's
channel (a fresh relay pushes exactly the sender's messages, in order). So there are two
comparisons, on the messages after the warm-up:
- distributions (what the issue asks): quantiles p1..p99 of (measured one-way latency −
  the floor's p50) against the quantiles of the model's draws for those messages; the
  figure is max |Δ| over p1..p99 (target < 0.5 ms), with Δ at p1, p50 and p99;
- per message: measured latency − the model's delay for that very message − floor p50,
  whose spread is the relay's timing error (wake-up, GIL, forwarding).
For scale, the quantile gap between the same-seed model and a 10^6-draw model of the spec
(pure sampling noise of `samples` draws) is printed too: against an independent draw the
target could not be met whatever the relay did. And since the measured latency also holds
the transport's own spread (the floor is a distribution, not a constant), the quantiles are
compared once more against "model ⊕ floor": each model delay plus a latency drawn from the
floor minus its p50; what that leaves is the relay's own timing error.

Loss. Delivered fraction against 1 − the configured mean loss, with σ of the delivered
fraction (binomial for random loss; for Gilbert–Elliott the Markov chain's variance of the
mean, larger because losses come in bursts); within 3σ or not. And whether the set of lost
messages is exactly the one the offline model predicts.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (
    Children,
    CpuSampler,
    ZenohStack,
    machine_note,
    other_processes_cpu,
    summary,
)

from common.netem_spec import GilbertElliottLoss, NetemSpec, RandomLoss, parse_netem
from netem.model import make_channel
from netem.pair import channel_seed

DISTRIBUTIONS = ("uniform", "normal", "pareto", "paretonormal")
DELAY_CASES = tuple(f"delay 50ms 5ms distribution {d}" for d in DISTRIBUTIONS)
LOSS_CASES = ("loss 2%", "loss 10%", "loss gemodel 1% 30%")
TARGET_QUANTILE_ERROR_MS = 0.5
QUANTILES = np.arange(1, 100)  # p1..p99
PERIOD_NS = 1_000_000


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Configured vs measured delay (quantiles p1..p99 against the model's own "
        "draws) and loss (delivered fraction within 3 sigma) through the real netem relay at "
        "1 kHz, one fresh relay per case.",
    )
    p.add_argument("--samples", type=int, default=5000, help="measured messages per case")
    p.add_argument("--warmup", type=int, default=200, help="messages dropped at case start")
    p.add_argument("--seed", type=int, default=7, help="the relay's --seed")
    p.add_argument(
        "--cases",
        default="all",
        help="'all', 'delay', 'loss', or ';'-separated netem specs (a floor case always runs)",
    )
    p.add_argument("--json", metavar="FILE", help="also write every figure as JSON here")
    return p


def model_delays_ns(spec: NetemSpec, seed: int, n: int) -> np.ndarray:
    """The delay [ns] the relay's m2s channel draws for each of its first n messages, -1 for
    a lost one: the same seeded model, fed n messages 1 ms apart, offline."""
    channel = make_channel(spec, channel_seed(seed, "m2s"), recent=n)
    for i in range(n):
        channel.push(i.to_bytes(4, "big"), i * PERIOD_NS)
    out = channel.pop_due(1 << 62)
    latency = channel.stats().latency_samples_ns
    delays = np.full(n, -1, dtype=np.int64)
    for payload, d in zip(out, latency, strict=True):
        delays[int.from_bytes(payload, "big")] = d
    return delays


def reference_delays_ms(spec: NetemSpec, n: int = 1_000_000) -> np.ndarray:
    """A large independent draw of the spec's delay distribution [ms] (other seed)."""
    return model_delays_ns(spec, 10_007, n) / 1e6


def loss_sigma(spec: NetemSpec, n: int) -> tuple[float, float]:
    """Configured mean loss rate and σ of the delivered fraction of n messages."""
    loss = spec.loss
    if isinstance(loss, RandomLoss):
        p = loss.probability
        return p, math.sqrt(p * (1 - p) / n)
    if isinstance(loss, GilbertElliottLoss):
        # loss indicator L = Bernoulli(l_state): Var(mean) ≈ [Var(L) + 2 Σ_m Cov(L_0, L_m)] / n
        # with Cov(L_0, L_m) = (l_b - l_g)² π_b π_g λ^m and λ = 1 - p - r
        pb = loss.p / (loss.p + loss.r)
        pg = 1 - pb
        lb, lg = loss.loss_in_bad, loss.loss_in_good
        mean = pb * lb + pg * lg
        lam = 1 - loss.p - loss.r
        var = mean * (1 - mean) + 2 * (lb - lg) ** 2 * pb * pg * lam / (1 - lam)
        return mean, math.sqrt(var / n)
    raise SystemExit(f"loss model of {spec.to_text()!r} not handled here")


def run_case(spec_text: str, args: argparse.Namespace, phase: int) -> dict[str, np.ndarray]:
    """One fresh relay + sender + receiver; the receiver's record of the 1 kHz phase."""
    spec = parse_netem(spec_text)
    n = args.warmup + args.samples
    drain_s = 1.0 + (spec.delay_ns + 5 * spec.jitter_ns) / 1e9
    # the model says how many will arrive: the receiver need not wait out the drain time
    expected = int(np.count_nonzero(model_delays_ns(spec, args.seed, n) >= 0))
    with Children() as children:
        stack = ZenohStack(children, spec_text or "floor", m2s=spec_text, seed=args.seed)
        rec = stack.run_phase(phase, f"period:{PERIOD_NS}", n, expected=expected, drain_s=drain_s)
    return rec


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cases == "all":
        cases = [*DELAY_CASES, *LOSS_CASES]
    elif args.cases == "delay":
        cases = list(DELAY_CASES)
    elif args.cases == "loss":
        cases = list(LOSS_CASES)
    else:
        cases = [c.strip() for c in args.cases.split(";") if c.strip()]
    print(f"machine: {machine_note()}")
    busy = other_processes_cpu(set(), 1.0)
    print("other busy processes:", ", ".join(f"{n} {p:.0f}%" for n, p in busy) or "none")
    n = args.warmup + args.samples
    started = time.perf_counter()
    records: dict[str, dict[str, np.ndarray]] = {}
    with CpuSampler() as cpu:
        for i, case in enumerate(["", *cases]):
            records[case] = run_case(case, args, i + 1)
            print(
                f"  case {case or 'floor'!r}: {len(records[case]['seq'])} of {n} received "
                f"({time.perf_counter() - started:.0f} s)",
                flush=True,
            )
    wall = time.perf_counter() - started

    floor = records[""]
    keep = floor["seq"] >= args.warmup
    floor_ms = (floor["t_recv_ns"][keep] - floor["t_send_ns"][keep]) / 1e6
    fs = summary(floor_ms * 1e3)
    floor_p50 = float(np.median(floor_ms))
    out: dict[str, object] = {"floor_us": fs, "delay": {}, "loss": {}}
    print()
    print(f"seed {args.seed}, {args.samples} messages per case after {args.warmup} warm-up, 1 kHz")
    print(
        f"floor (zero impairment, same run): one-way p50 {fs['p50']:.0f} µs, p99 "
        f"{fs['p99']:.0f} µs, max {fs['max']:.0f} µs; subtracted: p50"
    )

    delay_cases = [c for c in cases if parse_netem(c).delay_ns > 0]
    if delay_cases:
        print()
        print("delay: measured − floor p50 vs the model's draws for the same messages [ms]")
        head = (
            f"{'spec':<40}{'meas p50':>9}{'model p50':>10}{'Δp1':>7}{'Δp50':>7}{'Δp99':>7}"
            f"{'max|Δ|':>8}{'<0.5':>6}  {'per-message error p50/p99/max':>30}  {'noise':>6}"
            f"{'vs ⊕floor':>10}"
        )
        print(head)
    for case in delay_cases:
        spec = parse_netem(case)
        rec = records[case]
        model = model_delays_ns(spec, args.seed, n)
        idx = rec["seq"]
        meas_ms = (rec["t_recv_ns"] - rec["t_send_ns"]) / 1e6
        sel = idx >= args.warmup
        got = meas_ms[sel] - floor_p50
        mod_all = model[args.warmup :]
        mod_ms = mod_all[mod_all >= 0] / 1e6
        q_meas = np.percentile(got, QUANTILES)
        q_mod = np.percentile(mod_ms, QUANTILES)
        dq = q_meas - q_mod
        per_msg = meas_ms[sel] - model[idx[sel]] / 1e6 - floor_p50
        ref = reference_delays_ms(spec)
        noise = float(np.max(np.abs(np.percentile(ref, QUANTILES) - q_mod)))
        # what a perfect relay would give: each model delay plus a transport latency drawn
        # from this run's floor (minus its p50), so the gap left is the relay's own
        rng = np.random.default_rng(0)
        conv = mod_ms + rng.choice(floor_ms, size=mod_ms.size) - floor_p50
        dq_conv = float(np.max(np.abs(q_meas - np.percentile(conv, QUANTILES))))
        worst = float(np.max(np.abs(dq)))
        ape = np.abs(per_msg)
        print(
            f"{case:<40}{np.median(got):>9.3f}{np.median(mod_ms):>10.3f}{dq[0]:>7.3f}"
            f"{dq[49]:>7.3f}{dq[98]:>7.3f}{worst:>8.3f}{'yes' if worst < 0.5 else 'NO':>6}  "
            f"{np.median(per_msg):>9.3f} {np.percentile(ape, 99):>9.3f} {ape.max():>9.3f}  "
            f"{noise:>6.3f}{dq_conv:>10.3f}"
        )
        out["delay"][case] = {  # type: ignore[index]
            "received": int(sel.sum()),
            "measured_minus_floor_ms": summary(got),
            "model_ms": summary(mod_ms),
            "dq_ms": {f"p{q}": float(d) for q, d in zip(QUANTILES, dq, strict=True)},
            "max_abs_dq_ms": worst,
            "per_message_error_ms": {
                "p50": float(np.median(per_msg)),
                "abs_p99": float(np.percentile(ape, 99)),
                "abs_max": float(ape.max()),
            },
            "sampling_noise_max_abs_dq_ms": noise,
            "max_abs_dq_vs_model_plus_floor_ms": dq_conv,
        }
    if delay_cases:
        print(
            "  Δpq = measured − model quantile; per-message error = measured − that message's "
            "model delay − floor p50;"
        )
        print(
            f"  noise = max|Δ| of a {args.samples}-draw model against a 10^6-draw model "
            "(what an independent draw alone would give); vs ⊕floor = max|Δ| against the "
            "model's draws each plus a floor latency (minus its p50): the transport's own "
            "spread taken out, what is left is the relay's timing"
        )

    loss_cases = [
        c
        for c in cases
        if c not in delay_cases and isinstance(parse_netem(c).loss, RandomLoss | GilbertElliottLoss)
    ]
    if loss_cases:
        print()
        print("loss: delivered fraction of the messages after the warm-up")
        print(
            f"{'spec':<26}{'config mean':>12}{'σ':>8}{'delivered':>10}{'expected':>10}"
            f"{'z':>7}{'≤3σ':>5}{'pattern = model':>17}{'p50 µs':>8}"
        )
    for case in loss_cases:
        spec = parse_netem(case)
        rec = records[case]
        model = model_delays_ns(spec, args.seed, n)
        mean, sigma = loss_sigma(spec, args.samples)
        idx = rec["seq"]
        got = np.unique(idx[idx >= args.warmup])
        frac = got.size / args.samples
        expected = 1 - mean
        z = (frac - expected) / sigma
        predicted = np.flatnonzero(model >= 0)
        predicted = predicted[predicted >= args.warmup]
        same = bool(np.array_equal(predicted, got))
        lat_us = (rec["t_recv_ns"] - rec["t_send_ns"])[idx >= args.warmup] / 1e3
        print(
            f"{case:<26}{100 * mean:>11.2f}%{100 * sigma:>7.2f}%{100 * frac:>9.2f}%"
            f"{100 * expected:>9.2f}%{z:>7.2f}{'yes' if abs(z) <= 3 else 'NO':>5}"
            f"{'yes' if same else 'no':>17}{np.median(lat_us):>8.0f}"
        )
        out["loss"][case] = {  # type: ignore[index]
            "configured_mean_loss": mean,
            "sigma_delivered": sigma,
            "delivered_fraction": frac,
            "model_delivered_fraction": predicted.size / args.samples,
            "z": z,
            "within_3_sigma": abs(z) <= 3,
            "pattern_equals_model": same,
            "latency_us": summary(lat_us),
        }
    print()
    print(cpu.report())
    print(f"wall {wall:.0f} s")
    if args.json:
        out["machine"] = machine_note()
        out["cpu"] = cpu.report()
        out["args"] = vars(args)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
