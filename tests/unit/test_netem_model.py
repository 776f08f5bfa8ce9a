"""netem channel model: determinism and tc-netem delay, loss, duplicate, reorder, rate, corrupt."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from common.errors import NetemSpecError
from common.netem_spec import (
    FourStateLoss,
    GilbertElliottLoss,
    NetemSpec,
    TraceRow,
    parse_netem,
)
from netem.model import (
    DIST_TABLES,
    NETEM_DIST_SCALE,
    Channel,
    ChannelStats,
    NetemChannel,
    PerfectLink,
    make_channel,
)

MS = 1_000_000  # [ns]
TICK_NS = 1_000_000  # the 1 kHz loop period [ns]
N = 20_000  # samples for the statistical tests


def channel(text: str, seed: int = 7) -> NetemChannel:
    return NetemChannel(parse_netem(text), seed)


def index_payload(k: int) -> bytes:
    return k.to_bytes(4, "big")


def index_of(payload: bytes) -> int:
    return int.from_bytes(payload, "big")


def drain(ch: Channel) -> list[tuple[int, bytes]]:
    """(due time, payload) of everything in flight, popping at each exact due time."""
    out: list[tuple[int, bytes]] = []
    while (due_ns := ch.next_due_ns()) is not None:
        out.extend((due_ns, payload) for payload in ch.pop_due(due_ns))
    return out


def latencies_by_index(ch: Channel, n: int, period_ns: int = TICK_NS) -> dict[int, list[int]]:
    """Push n indexed messages every period_ns, then: index -> latencies of its copies [ns]."""
    for k in range(n):
        ch.push(index_payload(k), k * period_ns)
    result: dict[int, list[int]] = {}
    for due_ns, payload in drain(ch):
        k = index_of(payload)
        result.setdefault(k, []).append(due_ns - k * period_ns)
    return result


def run_ticks(ch: Channel, n: int, payload_size: int = 64) -> list[tuple[int, bytes]]:
    """The 1 kHz loop: push one message and pop what is due at every tick."""
    out: list[tuple[int, bytes]] = []
    for k in range(n):
        now_ns = k * TICK_NS
        ch.push(index_payload(k) + bytes(payload_size - 4), now_ns)
        out.extend((now_ns, payload) for payload in ch.pop_due(now_ns))
    return out


def mean(values: list[float]) -> float:
    return sum(values) / len(values)


def lag1_autocorrelation(values: list[float]) -> float:
    m = mean(values)
    centred = [v - m for v in values]
    variance = sum(c * c for c in centred) / len(centred)
    covariance = sum(a * b for a, b in itertools.pairwise(centred)) / len(centred)
    return covariance / variance


def batch_standard_error(indicators: list[float], batches: int = 50) -> float:
    """Standard error of the mean of a correlated series, by batch means."""
    size = len(indicators) // batches
    batch_means = [mean(indicators[b * size : (b + 1) * size]) for b in range(batches)]
    m = mean(batch_means)
    variance = sum((x - m) ** 2 for x in batch_means) / (batches - 1)
    return math.sqrt(variance / batches)


def loss_indicators(text: str, n: int, seed: int = 3) -> list[float]:
    """1.0 for each lost message, 0.0 for each delivered one, in push order."""
    ch = channel(text, seed)
    delivered: set[int] = set()
    for k in range(n):
        ch.push(index_payload(k), k * TICK_NS)
        delivered.update(index_of(p) for p in ch.pop_due(k * TICK_NS))
    delivered.update(index_of(p) for _, p in drain(ch))
    return [0.0 if k in delivered else 1.0 for k in range(n)]


# ---------------------------------------------------------------------------- tc's tables

TC_LIB = Path("/usr/lib/x86_64-linux-gnu/tc")


@pytest.mark.parametrize("name", ["normal", "pareto", "paretonormal"])
def test_tables_equal_iproute2_dist_files(name: str) -> None:
    path = TC_LIB / f"{name}.dist"
    if not path.exists():
        pytest.skip(f"iproute2's {path} is not installed here")
    lines = path.read_text().splitlines()
    shipped = tuple(int(v) for line in lines if not line.startswith("#") for v in line.split())
    assert DIST_TABLES[name] == shipped


@pytest.mark.parametrize(
    ("name", "table_mean", "table_std"),
    [("normal", 0.0, 1.0), ("pareto", -0.0335, 0.8197), ("paretonormal", -0.0253, 0.8339)],
    ids=["normal", "pareto", "paretonormal"],
)
def test_tables_are_quantile_functions(name: str, table_mean: float, table_std: float) -> None:
    table = [t / NETEM_DIST_SCALE for t in DIST_TABLES[name]]
    assert len(table) == 4096
    assert table == sorted(table)  # an inverse CDF, so correlated inputs stay correlated
    m = mean(table)
    std = math.sqrt(mean([(t - m) ** 2 for t in table]))
    # 1e-3 of a jitter: the tables' own quantisation (4096 entries, int16 / 8192)
    assert m == pytest.approx(table_mean, abs=1e-3)
    assert std == pytest.approx(table_std, abs=1e-3)


# ---------------------------------------------------------------------------- determinism

RICH = (
    "delay 20ms 5ms 30% distribution paretonormal loss gemodel 2% 20% duplicate 5% "
    "reorder 10% gap 2 corrupt 5%"
)


def test_same_seed_same_outputs() -> None:
    first, second = channel(RICH, seed=42), channel(RICH, seed=42)
    out_first, out_second = run_ticks(first, 3000), run_ticks(second, 3000)
    first.reconfigure(parse_netem("delay 5ms 1ms loss 10%"))
    second.reconfigure(parse_netem("delay 5ms 1ms loss 10%"))
    out_first += run_ticks_from(first, 3000, 1000)
    out_second += run_ticks_from(second, 3000, 1000)
    assert out_first == out_second
    assert first.stats() == second.stats()
    assert len(out_first) > 3000  # something was delivered, with duplicates


def run_ticks_from(ch: Channel, start: int, n: int) -> list[tuple[int, bytes]]:
    out: list[tuple[int, bytes]] = []
    for k in range(start, start + n):
        ch.push(index_payload(k), k * TICK_NS)
        out.extend((k * TICK_NS, p) for p in ch.pop_due(k * TICK_NS))
    return out


def test_different_seeds_differ() -> None:
    assert run_ticks(channel(RICH, seed=1), 2000) != run_ticks(channel(RICH, seed=2), 2000)


# ---------------------------------------------------------------------------- delay


def test_constant_delay_is_exact_in_ns() -> None:
    ch = channel("delay 50ms")
    for k in range(100):
        push_ns = k * TICK_NS + 123  # off-tick times too
        ch.push(index_payload(k), push_ns)
        assert ch.next_due_ns() == 50 * MS + 123  # the first one stays at the head
    for k in range(100):
        due_ns = k * TICK_NS + 123 + 50 * MS
        assert ch.pop_due(due_ns - 1) == []
        assert ch.pop_due(due_ns) == [index_payload(k)]
    stats = ch.stats()
    assert stats.latency_ms() == {"p50": 50.0, "p99": 50.0, "mean": 50.0, "max": 50.0}


def _table_moments(name: str, delay_ns: int, jitter_ns: int) -> tuple[float, float, float]:
    """Exact mean, variance and 4th central moment of the delay [ns] for uncorrelated draws."""
    if name == "uniform":
        width = 2 * jitter_ns  # uniform on [delay - jitter, delay + jitter)
        return delay_ns - 0.5, width**2 / 12, width**4 / 80
    values = [delay_ns + jitter_ns * t / NETEM_DIST_SCALE for t in DIST_TABLES[name]]
    m = mean(values)
    return m, mean([(v - m) ** 2 for v in values]), mean([(v - m) ** 4 for v in values])


@pytest.mark.parametrize("name", ["uniform", "normal", "pareto", "paretonormal"])
def test_jitter_mean_and_std_per_distribution(name: str) -> None:
    delay_ns, jitter_ns = 50 * MS, 5 * MS
    text = "delay 50ms 5ms" + ("" if name == "uniform" else f" distribution {name}")
    samples = [lat[0] for lat in latencies_by_index(channel(text), N).values()]
    expected_mean, expected_var, fourth = _table_moments(name, delay_ns, jitter_ns)
    sample_mean = mean(samples)
    sample_var = mean([(s - sample_mean) ** 2 for s in samples])
    # 4 standard errors: of the mean, sqrt(var / n); of the variance, sqrt((mu4 - var^2) / n)
    assert abs(sample_mean - expected_mean) < 4 * math.sqrt(expected_var / N)
    assert abs(sample_var - expected_var) < 4 * math.sqrt((fourth - expected_var**2) / N)
    if name in ("uniform", "normal"):  # and what was configured: delay ± jitter-scaled spread
        nominal_std = jitter_ns / math.sqrt(3) if name == "uniform" else jitter_ns
        assert abs(sample_mean - delay_ns) < 4 * nominal_std / math.sqrt(N) + 1e-3 * jitter_ns
        assert math.sqrt(sample_var) == pytest.approx(nominal_std, rel=0.03)
    low, high = {
        "uniform": (-1.0, 1.0),
        "normal": (-4.0, 4.0),
        "pareto": (-2 / 3, 4.0),
        "paretonormal": (-4.0, 4.0),
    }[name]
    assert delay_ns + low * jitter_ns <= min(samples) <= max(samples) <= delay_ns + high * jitter_ns


def _round_half_away(value: Fraction) -> int:
    magnitude = math.floor(abs(value) + Fraction(1, 2))
    return magnitude if value >= 0 else -magnitude


@pytest.mark.parametrize("name", ["normal", "pareto", "paretonormal"])
def test_table_delays_use_the_kernel_arithmetic(name: str) -> None:
    # tabledist(): delay + jitter * t / 8192, rounded half away from zero, t a table entry
    delay_ns, jitter_ns = 50 * MS, 5_000_001  # jitter % 8192 != 0 exercises the rounding
    allowed = {
        delay_ns + _round_half_away(Fraction(jitter_ns * t, NETEM_DIST_SCALE))
        for t in DIST_TABLES[name]
    }
    text = f"delay 50ms 5000001ns distribution {name}"
    samples = [lat[0] for lat in latencies_by_index(channel(text), 2000).values()]
    assert set(samples) <= allowed


@pytest.mark.parametrize("name", ["uniform", "normal", "pareto", "paretonormal"])
def test_correlation_raises_lag1_autocorrelation(name: str) -> None:
    dist = "" if name == "uniform" else f" distribution {name}"
    plain = latencies_by_index(channel(f"delay 50ms 5ms{dist}"), N)
    correlated = latencies_by_index(channel(f"delay 50ms 5ms 75%{dist}"), N)
    r_plain = lag1_autocorrelation([plain[k][0] for k in range(N)])
    r_correlated = lag1_autocorrelation([correlated[k][0] for k in range(N)])
    # Standard error of a lag-1 estimate for an AR(1) with coefficient rho: sqrt((1-rho^2)/n)
    assert abs(r_plain) < 4 / math.sqrt(N)
    assert abs(r_correlated - 0.75) < 4 * math.sqrt((1 - 0.75**2) / N)


def test_correlation_narrows_the_uniform_spread_as_get_crandom_does() -> None:
    rho = 0.75
    samples = [v[0] for v in latencies_by_index(channel("delay 50ms 5ms 75%"), N).values()]
    m = mean(samples)
    std = math.sqrt(mean([(s - m) ** 2 for s in samples]))
    expected = 10 * MS / math.sqrt(12) * math.sqrt((1 - rho) / (1 + rho))
    # variance of an AR(1) sample variance: 2 var^2 (1 + rho^2) / ((1 - rho^2) n), halved for std
    relative_se = math.sqrt(2 * (1 + rho**2) / ((1 - rho**2) * N)) / 2
    assert std == pytest.approx(expected, rel=4 * relative_se)


def test_negative_delays_are_clamped_to_the_push_time() -> None:
    latencies = [v[0] for v in latencies_by_index(channel("delay 1ms 5ms"), 2000).values()]
    assert min(latencies) == 0
    assert max(latencies) < 6 * MS


def test_jitter_reorders_unless_rate_is_set() -> None:
    def order(text: str) -> list[int]:
        ch = channel(text)
        for k in range(500):
            ch.push(index_payload(k), k * TICK_NS)
        return [index_of(p) for _, p in drain(ch)]

    assert order("delay 10ms 5ms") != list(range(500))
    assert order("delay 10ms 5ms rate 100mbit") == list(range(500))


# ---------------------------------------------------------------------------- loss


def test_random_loss_rate_within_3_sigma() -> None:
    lost = loss_indicators("loss 10%", N)
    assert abs(mean(lost) - 0.10) < 3 * math.sqrt(0.1 * 0.9 / N)


def test_correlated_random_loss_is_burstier() -> None:
    lost = loss_indicators("loss 10% 50%", N)
    after_loss = [b for a, b in itertools.pairwise(lost) if a == 1.0]
    rate = mean(lost)
    # P(loss | previous loss) against P(loss), 4 binomial standard errors apart
    assert mean(after_loss) > rate + 4 * math.sqrt(rate * (1 - rate) / len(after_loss))


@pytest.mark.parametrize(
    "text",
    [
        "loss gemodel 1%",  # tc's defaults: Bernoulli
        "loss gemodel 1% 10%",  # simple Gilbert: bursts of mean length 10
        "loss gemodel 5% 20% 50% 1%",  # Gilbert-Elliott
        "loss state 1% 30% 20% 40% 0.5%",  # 4-state
        "loss state 2%",  # 4-state with tc's defaults: Bernoulli
    ],
    ids=["ge-bernoulli", "gilbert", "gilbert-elliott", "4-state", "4-state-bernoulli"],
)
def test_markov_loss_matches_the_stationary_rate(text: str) -> None:
    loss = parse_netem(text).loss
    assert isinstance(loss, GilbertElliottLoss | FourStateLoss)
    lost = loss_indicators(text, 50_000)
    assert abs(mean(lost) - loss.mean_loss_rate) < 4 * batch_standard_error(lost)


def test_gilbert_bursts_have_mean_length_one_over_r() -> None:
    lost = loss_indicators("loss gemodel 1% 10%", 50_000)
    bursts: list[int] = []
    run = 0
    for flag in [*lost, 0.0]:
        if flag:
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    # burst lengths are geometric(r = 0.1): mean 1/r, standard deviation sqrt(1 - r) / r
    assert abs(mean(bursts) - 10.0) < 4 * math.sqrt(0.9) / 0.1 / math.sqrt(len(bursts))


# ---------------------------------------------------------------------------- duplicate


def test_duplicate_rate_and_copies_follow_their_original() -> None:
    ch = channel("duplicate 10%")
    deliveries = run_ticks(ch, N)
    stats = ch.stats()
    assert abs(stats.duplicated / N - 0.10) < 3 * math.sqrt(0.1 * 0.9 / N)
    assert stats.delivered == N + stats.duplicated == len(deliveries)
    indices = [index_of(p[:4]) for _, p in deliveries]
    assert indices == sorted(indices)  # a copy comes right after its original
    assert len(set(indices)) == N


def test_loss_wins_over_duplication() -> None:
    ch = channel("loss 100% duplicate 100%")
    assert run_ticks(ch, 100) == []
    assert ch.stats().dropped_loss == 100
    assert ch.stats().duplicated == 0


def test_counters_balance() -> None:
    ch = channel(RICH + " limit 15")
    run_ticks(ch, 5000)
    s = ch.stats()
    assert s.sent + s.duplicated == s.delivered + s.dropped_loss + s.dropped_limit + s.in_flight
    assert min(s.dropped_loss, s.dropped_limit, s.duplicated, s.reordered, s.corrupted) > 0


# ---------------------------------------------------------------------------- reorder


def test_reorder_with_gap_has_the_exact_tc_pattern() -> None:
    latencies = latencies_by_index(channel("delay 10ms reorder 100% gap 5"), 20)
    immediate = [k for k in range(20) if latencies[k] == [0]]
    assert immediate == [4, 9, 14, 19]  # every 5th goes out at once
    assert all(latencies[k] == [10 * MS] for k in range(20) if k not in immediate)


def test_reorder_percent_rate_within_3_sigma() -> None:
    latencies = latencies_by_index(channel("delay 10ms reorder 25%"), N)
    fraction = sum(1 for k in range(N) if latencies[k] == [0]) / N
    assert abs(fraction - 0.25) < 3 * math.sqrt(0.25 * 0.75 / N)


def test_reorder_percent_with_gap_is_a_renewal_process() -> None:
    ch = channel("delay 10ms reorder 25% gap 3")
    latencies = latencies_by_index(ch, N)
    immediate = [k for k in range(N) if latencies[k] == [0]]
    assert min(b - a for a, b in itertools.pairwise(immediate)) >= 3
    # cycle = 2 forced delays + a geometric(q = 0.25) number of candidates
    q = 0.25
    cycle_mean, cycle_var = 2 + 1 / q, (1 - q) / q**2
    sd = math.sqrt(N * cycle_var / cycle_mean**3) / N  # renewal CLT
    assert abs(len(immediate) / N - 1 / cycle_mean) < 3 * sd
    assert ch.stats().reordered == len(immediate)


# ---------------------------------------------------------------------------- rate


@pytest.mark.parametrize(
    ("text", "payload_bytes", "spacing_ns"),
    [
        ("rate 1mbit", 125, 1 * MS),  # 125 B * 8 / 1 Mbit/s
        ("rate 1mbit 25", 125, 1_200_000),  # + 25 B overhead
        ("rate 1mbit 0 48 5", 100, 1_272_000),  # ceil(100 / 48) = 3 cells of 53 B
        ("rate 100kbps", 100, 1 * MS),  # kbps is kilobytes per second
        ("rate 3mbit", 1, 2_666),  # 8 bit / 3 Mbit/s, floored to whole ns
    ],
    ids=["plain", "overhead", "cells", "bytes-per-second", "floored"],
)
def test_rate_spaces_back_to_back_messages_exactly(
    text: str, payload_bytes: int, spacing_ns: int
) -> None:
    ch = channel(text)
    for _ in range(10):
        ch.push(bytes(payload_bytes), 0)
    assert [due for due, _ in drain(ch)] == [(k + 1) * spacing_ns for k in range(10)]


def test_rate_queues_behind_the_delay_and_idles_when_sparse() -> None:
    ch = channel("delay 5ms rate 1mbit")
    ch.push(bytes(125), 0)  # due max(-, 0 + 5ms) + 1ms
    ch.push(bytes(125), 0)  # queued behind it: 6ms + 1ms
    ch.push(bytes(125), 20 * MS)  # link idle again: 25ms + 1ms
    assert [due for due, _ in drain(ch)] == [6 * MS, 7 * MS, 26 * MS]


# ---------------------------------------------------------------------------- trace

TRACE = (
    TraceRow(delay_ns=1 * MS),
    TraceRow(delay_ns=2 * MS),
    TraceRow(delay_ns=0, dropped=True),
    TraceRow(delay_ns=4 * MS),
)


def test_trace_replays_exact_delays_and_drops_with_wrap_around() -> None:
    spec = NetemSpec(trace=TRACE, trace_source="t.csv")
    latencies = latencies_by_index(NetemChannel(spec, 0), 10)
    assert latencies == {
        0: [1 * MS],
        1: [2 * MS],
        3: [4 * MS],
        4: [1 * MS],
        5: [2 * MS],
        7: [4 * MS],
        8: [1 * MS],
        9: [2 * MS],
    }


# ---------------------------------------------------------------------------- ordering


def test_ties_are_delivered_in_push_order() -> None:
    ch = channel("delay 10ms")
    for k in range(5):
        ch.push(index_payload(k), 0)
    assert ch.pop_due(10 * MS) == [index_payload(k) for k in range(5)]
    # Equal due times from different push times: trace delays 10 ms then 9 ms.
    rows = (TraceRow(delay_ns=10 * MS), TraceRow(delay_ns=9 * MS))
    ch = NetemChannel(NetemSpec(trace=rows, trace_source="t.csv"), 0)
    ch.push(b"first", 0)
    ch.push(b"second", 1 * MS)
    assert ch.next_due_ns() == 10 * MS
    assert ch.pop_due(10 * MS) == [b"first", b"second"]


def test_time_must_not_go_backwards() -> None:
    for ch in (channel("delay 1ms"), PerfectLink()):
        ch.push(b"a", 5 * MS)
        with pytest.raises(ValueError, match="time went backwards"):
            ch.push(b"b", 4 * MS)


# ---------------------------------------------------------------------------- reconfigure


def test_reconfigure_keeps_messages_in_flight() -> None:
    ch = channel("delay 100ms")
    ch.push(b"slow", 0)
    ch.reconfigure(parse_netem("delay 10ms"))
    ch.push(b"fast", 1 * MS)
    assert ch.spec == parse_netem("delay 10ms")
    assert ch.in_flight == 2
    assert drain(ch) == [(11 * MS, b"fast"), (100 * MS, b"slow")]
    ch.push(b"x", 200 * MS)
    ch.reconfigure(NetemSpec())
    ch.push(b"y", 201 * MS)
    assert drain(ch) == [(201 * MS, b"y"), (210 * MS, b"x")]


def test_perfect_link_reconfigured_acts_like_a_netem_channel() -> None:
    link, reference = PerfectLink(NetemSpec(), seed=5), NetemChannel(NetemSpec(), 5)
    out_link, out_reference = run_ticks(link, 500), run_ticks(reference, 500)
    for ch in (link, reference):
        ch.push(b"pending", 500 * TICK_NS)
        ch.reconfigure(parse_netem(RICH))
    out_link += run_ticks_from(link, 501, 2000) + drain(link)
    out_reference += run_ticks_from(reference, 501, 2000) + drain(reference)
    assert out_link == out_reference
    assert link.stats() == reference.stats()
    assert link.spec == parse_netem(RICH)


# ---------------------------------------------------------------------------- corruption


def test_corruption_flips_exactly_one_bit_of_a_copy() -> None:
    ch = channel("corrupt 100%")
    originals = [bytes(range(k % 200, k % 200 + 32)) for k in range(1000)]
    for k, payload in enumerate(originals):
        ch.push(payload, k)
    delivered = [payload for _, payload in drain(ch)]
    assert originals[0] == bytes(range(32))  # the caller's bytes are untouched
    for original, corrupted in zip(originals, delivered, strict=True):
        flipped = int.from_bytes(original, "big") ^ int.from_bytes(corrupted, "big")
        assert flipped.bit_count() == 1
    assert ch.stats().corrupted == 1000
    ch.push(b"", 2000)
    assert ch.pop_due(2000) == [b""]


def test_corruption_rate_within_3_sigma() -> None:
    ch = channel("corrupt 5%")
    run_ticks(ch, N)
    assert abs(ch.stats().corrupted / N - 0.05) < 3 * math.sqrt(0.05 * 0.95 / N)


# ---------------------------------------------------------------------------- limit


def test_limit_drops_beyond_the_queue_length() -> None:
    ch = channel("delay 10ms limit 3")
    for k in range(5):
        ch.push(index_payload(k), 0)
    assert ch.in_flight == 3
    assert ch.stats().dropped_limit == 2
    assert [index_of(p) for _, p in drain(ch)] == [0, 1, 2]


# ---------------------------------------------------------------------------- perfect link


def test_perfect_link_passes_through_in_order() -> None:
    link = make_channel(NetemSpec(), seed=0)
    assert isinstance(link, PerfectLink)
    assert isinstance(link, Channel)
    assert run_ticks(link, 100) == [(k * TICK_NS, index_payload(k) + bytes(60)) for k in range(100)]
    link.push(b"a", 100 * TICK_NS)
    link.push(b"b", 100 * TICK_NS)
    assert link.in_flight == 2
    assert link.next_due_ns() == 100 * TICK_NS
    assert link.pop_due(100 * TICK_NS) == [b"a", b"b"]
    assert link.next_due_ns() is None
    stats = link.stats()
    assert (stats.sent, stats.delivered, stats.dropped) == (102, 102, 0)
    assert stats.latency_ms()["p99"] == 0.0


def test_perfect_netem_channel_equals_perfect_link() -> None:
    assert run_ticks(NetemChannel(NetemSpec(), 3), 300) == run_ticks(PerfectLink(), 300)


def test_make_channel_picks_the_implementation() -> None:
    assert isinstance(make_channel(parse_netem("loss 0%"), 1), PerfectLink)
    assert isinstance(make_channel(parse_netem("delay 1ms"), 1), NetemChannel)
    with pytest.raises(NetemSpecError, match="needs a perfect spec"):
        PerfectLink(parse_netem("delay 1ms"))


# ---------------------------------------------------------------------------- stats


def test_stats_results_contract_shape() -> None:
    ch = channel("delay 50ms loss 50%")
    run_ticks(ch, 200)
    result = ch.stats().as_dict()
    assert {"sent", "delivered", "dropped", "latency_ms"} <= result.keys()
    assert result["sent"] == 200
    assert result["dropped"] == ch.stats().dropped_loss > 0
    assert result["latency_ms"] == {"p50": 50.0, "p99": 50.0, "mean": 50.0, "max": 50.0}
    empty = ChannelStats(
        sent=0, delivered=0, dropped_loss=0, duplicated=0, reordered=0, corrupted=0, in_flight=0
    )
    assert empty.latency_ms() == {"p50": None, "p99": None, "mean": None, "max": None}


def test_latency_percentiles_interpolate_like_numpy() -> None:
    rows = tuple(TraceRow(delay_ns=k * MS) for k in range(1, 101))  # 1..100 ms
    ch = NetemChannel(NetemSpec(trace=rows, trace_source="t.csv"), 0)
    latencies_by_index(ch, 100)
    summary = ch.stats().latency_ms()
    assert summary == {"p50": 50.5, "p99": pytest.approx(99.01), "mean": 50.5, "max": 100.0}


def test_recent_latencies_across_the_ring_and_a_snapshot_without_samples(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The live figure reads the last n latencies, oldest first, also once the fixed ring
    has wrapped; the percentiles cover every sample (binned a block at a time, the last
    partial block too); a snapshot without samples keeps every count and has no
    percentiles."""
    import netem.model as model

    monkeypatch.setattr(model, "LATENCY_FOLD", 4)
    log = model._LatencyLog(keep=5)
    for ns in range(3):
        log.record(ns)
    assert list(log.recent(2)) == [1, 2] and list(log.recent(9)) == [0, 1, 2]
    for ns in range(3, 9):  # 9 samples into a ring of 5: the oldest are overwritten
        log.record(ns)
    assert [list(log.recent(n)) for n in (0, 1, 2, 3, 4, 9)] == [
        [], [8], [7, 8], [6, 7, 8], [5, 6, 7, 8], [4, 5, 6, 7, 8],
    ]  # fmt: skip
    assert list(log.samples) == [4, 5, 6, 7, 8] and log.count == 9 and log.max_ns == 8
    # every sample, as numpy has them (exact below 1024 ns)
    assert log.percentiles_ns() == (np.percentile(range(9), 50), np.percentile(range(9), 99))
    log.record(9)  # the ring's end at its start
    assert list(log.recent(3)) == [7, 8, 9] and list(log.samples) == [5, 6, 7, 8, 9]
    assert log.percentiles_ns() == (np.percentile(range(10), 50), np.percentile(range(10), 99))
    channel = make_channel(parse_netem("delay 1ms"), seed=1)
    for i in range(4):
        channel.push(b"x", i * 1000)
    assert len(channel.pop_due(10**9)) == 4
    full, light = channel.stats(), channel.stats(samples=False)
    assert list(channel.recent_latency_ns(2)) == [1_000_000, 1_000_000]
    assert light.delivered == full.delivered == 4 and len(light.latency_samples_ns) == 0
    assert list(full.latency_samples_ns) == [1_000_000] * 4
    assert full.latency_ms()["p50"] == 1.0 and light.latency_ms()["p50"] is None
    assert light.latency_ms()["max"] == full.latency_ms()["max"] == 1.0


def test_a_long_links_latency_log_stays_small_and_its_percentiles_close() -> None:
    """A session's worth of latencies (10 minutes at 1 kHz): the log holds a fixed ring and
    bins, and its p50 and p99 are numpy's to 0.1 %."""
    import netem.model as model

    rng = np.random.default_rng(3)
    samples = rng.gamma(4.0, 5e6, size=600_000).astype(np.int64) + 20_000_000
    log = model._LatencyLog()
    for ns in samples.tolist():
        log.record(ns)
    assert len(log.samples) == model.RECENT_LATENCIES
    assert list(log.samples) == samples[-model.RECENT_LATENCIES :].tolist()
    p50, p99 = log.percentiles_ns()
    assert p50 == pytest.approx(np.percentile(samples, 50), rel=1e-3)
    assert p99 == pytest.approx(np.percentile(samples, 99), rel=1e-3)
    assert log.count == len(samples) and log.sum_ns == int(samples.sum())


def test_the_relay_has_one_boot_for_its_control_messages_and_its_telemetry() -> None:
    from common.config import Config
    from netem.relay import Relay, RelayOptions

    relay = Relay(Config(), RelayOptions())
    assert relay._auth.boot == relay.boot_ns  # hellos and grants carry what telemetry does
