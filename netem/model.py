"""Seeded, pure network-impairment channels with Linux tc-netem semantics; time is passed in ns.

A channel is fed with ``push(payload, now_ns)`` and drained with ``pop_due(now_ns)``. It never
reads a clock or a file, so the in-process simulation (virtual ticks) and the relay (monotonic
wall time) get exactly the same outputs for the same spec, seed and call sequence.

How this follows ``net/sched/sch_netem.c`` (Linux 6.x) and iproute2, and where it deviates:

- **Random numbers.** One ``random.Random(seed)`` (Mersenne Twister) replaces the kernel's
  prandom; every draw is a 32-bit integer, compared with tc's 32-bit thresholds
  (``rint(p * 0xFFFFFFFF)``), so probabilities have tc's resolution.
- **Correlation** is tc's ``get_crandom``: ``next = ((2**32 - rho') * U + rho' * last) >> 32``
  with ``rho' = rint(rho * 0xFFFFFFFF) + 1``, i.e. ``next = (1-rho) U + rho last``. As in tc
  this is not a Markov model of the event: it narrows the distribution of the uniform number
  towards 1/2, so correlated *loss* or *duplicate* rates come out below the configured
  probability (a known tc property; use ``loss gemodel`` for bursty loss), and correlated
  jitter has a smaller spread than uncorrelated jitter. The initial ``last`` of each correlated
  stream is drawn from the seeded generator (the kernel uses an unseeded one).
- **Jitter distributions.** ``uniform`` (tc's default): uniform on [delay - jitter,
  delay + jitter). ``normal``, ``pareto``, ``paretonormal``: the kernel's ``tabledist()``
  (``delay + jitter * table[i] / 8192``, rounded as the kernel rounds) on the tables that
  iproute2's generators (``netem/normal.c``, ``pareto.c``, ``paretonormal.c``) produce; the
  tables are regenerated here with the same formulas and are identical entry for entry to the
  ``.dist`` files iproute2 6.1 ships (4096 int16 entries, 8192 = one jitter). So ``normal`` is
  a standard normal truncated at about ±4 jitter; ``pareto`` is ``4/3 (U**(-1/3) - 1.5)``
  (Pareto with shape 3, centred, clipped at +4 jitter), whose table has mean -0.033 and
  standard deviation 0.82 jitter; ``paretonormal`` is the comonotone blend
  ``(normal + 3 pareto) / 4`` of the two tables (mean -0.025, standard deviation 0.83 jitter).
  Deviation: the kernel picks the table entry (and the uniform offset) with ``rnd % size``,
  which keeps only the low bits of the correlated number and so loses the delay correlation
  entirely (lag-1 autocorrelation ~0 whatever the setting); we use the high bits
  (``rnd * size >> 32``), which gives the same distribution for uncorrelated draws and keeps
  the correlation: with correlation rho the delays' lag-1 autocorrelation is about rho and,
  as get_crandom implies, their spread shrinks by about sqrt((1 - rho) / (1 + rho)).
- **Order of operations** per pushed message, as in ``netem_enqueue``: duplicate draw, loss,
  corruption, queue limit, reorder decision, delay (and rate). Loss wins over duplication: a
  lost message is dropped with its would-be copy (older kernels let one copy through, by
  counting "1 + duplicate - loss" copies; the 2025 netem fixes make loss win). The copy is
  cloned before corruption and then goes through loss, corruption, reorder and delay itself,
  with duplication off, enqueued right after the original.
- **Reorder** is tc's: with ``gap N`` the first N-1 messages after a reordered one are always
  delayed, then each message is sent at once (no delay) with the reorder probability, else
  delayed; ``reorder P`` alone is ``gap 1``. Jitter alone also reorders, because delivery is in
  order of due time (ties in push order), exactly like tc's time-ordered queue.
- **Rate**: tc's serialisation: a message's due time is ``max(now + delay, due time of the last
  message queued) + (len + overhead [rounded up to cells]) * 8 / rate``, so messages queue
  behind one another and jitter no longer reorders. The length is the payload length in bytes
  (the kernel uses the frame length; put header bytes into the overhead). The rate is kept in
  bit/s (the kernel truncates it to bytes/s).
- **Deviations**: a negative sampled delay (jitter larger than the delay) is clamped to 0, so
  the message is due at its push time (tc also sends it at once, but orders it by its negative
  due time); ``limit`` defaults to unlimited (tc's default of 1000 packets silently drops at
  1 kHz with delays beyond 1 s); a corrupted empty payload stays unchanged. ``trace`` replay is
  not in tc: each enqueue (a duplicate copy too) takes the next row, wrapping around.
- **Reconfigure** keeps every message in flight with its due time and the random stream, and
  resets what tc's ``netem_change`` resets: the reorder counter, the correlation history (new
  ``last`` values are drawn), the loss chain (back to its good state) and the trace position.
"""

from __future__ import annotations

import heapq
import math
import random
from array import array
from collections import deque
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Final, Protocol, runtime_checkable

import numpy as np

from common.errors import NetemSpecError
from common.netem_spec import FourStateLoss, GilbertElliottLoss, NetemSpec, RandomLoss, TraceRow
from common.quantiles import Quantiles

# --------------------------------------------------------------------------- tc's tables

# Fixed-point scale of tc's distribution tables: an entry of 8192 means one jitter.
NETEM_DIST_SCALE: Final = 8192
_TABLE_SIZE: Final = 4096
_U32_MAX: Final = 0xFFFFFFFF
_TWO_POW_32: Final = 1 << 32
_INT16_MIN: Final = -32768
_INT16_MAX: Final = 32767


def _phi(x: float) -> float:
    # The generator's CDF, with libm's erf like normal.c
    return 0.5 + 0.5 * math.erf(x / math.sqrt(2.0))


def _normal_generator_x(index: int) -> float:
    """normal.c table[index]: last grid x (from -10, step 5e-5) with rint(16384 Φ(x)) == index."""
    step = 0.00005
    guess = NormalDist().inv_cdf(min(max((index + 0.5) / 16384.0, 1e-300), 1.0 - 1e-16))
    n = math.floor((guess + 10.0) / step)
    while round(16384.0 * _phi(-10.0 + n * step)) > index:
        n -= 1
    while round(16384.0 * _phi(-10.0 + (n + 1) * step)) <= index:
        n += 1
    return -10.0 + n * step


def _clip_int16(value: int) -> int:
    return max(_INT16_MIN, min(_INT16_MAX, value))


def _pareto_generator_value(entry: int) -> int:
    """pareto.c / paretonormal.c's paretovalue(): Pareto(shape 3) quantile, centred, x 4/3."""
    u = (65536 - 16 * entry) / 65536.0
    value = (u ** (-1.0 / 3.0) - 1.5) * (4.0 / 3.0) * NETEM_DIST_SCALE
    return round(min(value, float(_INT16_MAX)))


def _c_div(numerator: int, denominator: int) -> int:
    """C integer division (truncation toward zero)."""
    quotient = abs(numerator) // denominator
    return quotient if numerator >= 0 else -quotient


def _build_tables() -> dict[str, tuple[int, ...]]:
    normal_raw = [round(_normal_generator_x(4 * k) * NETEM_DIST_SCALE) for k in range(_TABLE_SIZE)]
    pareto = tuple(_pareto_generator_value(k) for k in range(_TABLE_SIZE))
    return {
        "normal": tuple(_clip_int16(v) for v in normal_raw),
        "pareto": pareto,
        "paretonormal": tuple(
            _clip_int16(_c_div(n + 3 * p, 4)) for n, p in zip(normal_raw, pareto, strict=True)
        ),
    }


# The tables tc loads for `distribution NAME` (entry / 8192 = multiple of the jitter).
DIST_TABLES: Final[dict[str, tuple[int, ...]]] = _build_tables()


def _u32(probability: float) -> int:
    """tc's set_percent(): a probability as a 32-bit threshold, rint(p * UINT32_MAX)."""
    return round(probability * _U32_MAX)


# --------------------------------------------------------------------------- statistics

# the most recent latency samples a channel keeps, for live figures (`recent_latency_ns`)
# and `ChannelStats.latency_samples_ns`; the percentiles cover every sample (`Quantiles`)
RECENT_LATENCIES: Final = 1 << 13
# samples binned into the percentiles at a time
LATENCY_FOLD: Final = 1 << 12


@dataclass(frozen=True, slots=True, kw_only=True)
class ChannelStats:
    """A snapshot of a channel's counters and its delivered messages' latencies."""

    # messages pushed
    sent: int
    # messages handed out by pop_due (duplicate copies included)
    delivered: int
    # messages (or copies) dropped by the loss model or the trace
    dropped_loss: int
    # messages dropped because `limit` messages were in flight
    dropped_limit: int = 0
    # duplicate copies made
    duplicated: int
    # messages sent at once by `reorder`
    reordered: int
    # messages with one bit flipped
    corrupted: int
    # messages waiting for their due time (or for pop_due)
    in_flight: int
    # latency (due time - push time) of delivered messages [ns], the most recent ones
    latency_samples_ns: array[int] = field(default_factory=lambda: array("q"), repr=False)
    # number, sum [ns] and maximum [ns] of all delivered messages' latencies
    latency_count: int = 0
    latency_sum_ns: int = 0
    latency_max_ns: int = 0
    # p50 and p99 of all delivered messages' latencies [ns] (to ~0.1 %, exact for equal
    # ones; None in a snapshot taken without them)
    latency_p50_ns: float | None = None
    latency_p99_ns: float | None = None

    @property
    def dropped(self) -> int:
        """All messages that will never be delivered."""
        return self.dropped_loss + self.dropped_limit

    def latency_ms(self) -> dict[str, float | None]:
        """p50, p99 (linear interpolation, as numpy), mean and max latency [ms]; None if empty."""
        if self.latency_count == 0:
            return {"p50": None, "p99": None, "mean": None, "max": None}
        mean, top = self.latency_sum_ns / self.latency_count / 1e6, self.latency_max_ns / 1e6
        p50, p99 = self.latency_p50_ns, self.latency_p99_ns
        return {
            "p50": None if p50 is None else p50 / 1e6,
            "p99": None if p99 is None else p99 / 1e6,
            "mean": mean,
            "max": top,
        }

    def as_dict(self) -> dict[str, object]:
        """The results-contract shape (SPEC §7 ``network.m2s``) plus the detailed counters."""
        return {
            "sent": self.sent,
            "delivered": self.delivered,
            "dropped": self.dropped,
            "latency_ms": self.latency_ms(),
            "dropped_loss": self.dropped_loss,
            "dropped_limit": self.dropped_limit,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "corrupted": self.corrupted,
            "in_flight": self.in_flight,
        }


class _LatencyLog:
    """Latency samples [ns] in fixed memory: exact count, sum and max, percentiles of all of
    them to ~0.1 % (`Quantiles`), and the most recent `keep` ones in a ring.

    A relay runs for as long as a session does: keeping every sample (8 B a message, both
    directions at 1 kHz) grew it by ~10 MB per 10 minutes."""

    __slots__ = ("_fold", "_folded", "_quantiles", "_ring", "count", "max_ns", "sum_ns")

    def __init__(self, keep: int = RECENT_LATENCIES) -> None:
        if keep < 1:
            raise ValueError(f"a latency log keeps at least one recent sample, not {keep}")
        self._ring = array("q", bytes(8 * keep))
        # samples are binned from the ring this many at a time, before they are overwritten
        self._fold = min(LATENCY_FOLD, keep)
        self._folded = 0  # samples binned so far
        self._quantiles = Quantiles()
        self.count = 0
        self.sum_ns = 0
        self.max_ns = 0

    @property
    def samples(self) -> array[int]:
        """The most recent samples held (up to `keep`), oldest first (a copy)."""
        return self.recent(len(self._ring))

    def recent(self, n: int) -> array[int]:
        """The last n samples recorded (fewer if fewer are held), oldest first."""
        ring = self._ring
        n = max(0, min(n, self.count, len(ring)))
        end = self.count % len(ring)
        if n <= end:
            return ring[end - n : end]
        return ring[len(ring) - (n - end) :] + ring[:end]

    def _bin_recent(self) -> None:
        """Bin the samples recorded since the last time (all still in the ring)."""
        tail = self.count - self._folded
        if tail:
            self._quantiles.add(np.frombuffer(self.recent(tail), dtype=np.int64))
            self._folded = self.count

    def percentiles_ns(self) -> tuple[float | None, float | None]:
        """p50 and p99 of every sample recorded."""
        self._bin_recent()
        p50, p99 = self._quantiles.percentiles((50, 99))
        return p50, p99

    def record(self, latency_ns: int) -> None:
        ring = self._ring
        ring[self.count % len(ring)] = latency_ns
        self.count += 1
        if self.count - self._folded == self._fold:
            self._bin_recent()
        self.sum_ns += latency_ns
        if latency_ns > self.max_ns:
            self.max_ns = latency_ns

    def snapshot(self, samples: bool) -> tuple[array[int], float | None, float | None]:
        """The recent samples, p50 and p99 for a ChannelStats (`samples=False`: none of them,
        for a 10 Hz display)."""
        if not samples:
            return array("q"), None, None
        return (self.samples, *self.percentiles_ns())


# --------------------------------------------------------------------------- interface


@runtime_checkable
class Channel(Protocol):
    """One direction of an impaired link; all times are integer ns from the caller's clock."""

    def push(self, payload: bytes, now_ns: int) -> None:
        """Offer a message at time `now_ns` (never earlier than a previous call's time)."""
        ...

    def pop_due(self, now_ns: int) -> list[bytes]:
        """Every message due at or before `now_ns`, by due time, ties in push order."""
        ...

    def next_due_ns(self) -> int | None:
        """Due time of the next message in flight, None if there is none."""
        ...

    def reconfigure(self, spec: NetemSpec) -> None:
        """Apply `spec` to new pushes; messages in flight keep their due times."""
        ...

    def stats(self, samples: bool = True) -> ChannelStats:
        """A snapshot of the counters (`samples=False`: without the recent latency samples
        and the percentiles, for a 10 Hz display)."""
        ...

    def recent_latency_ns(self, n: int) -> array[int]:
        """The latencies of the last n messages delivered [ns], oldest first."""
        ...

    @property
    def in_flight(self) -> int:
        """Messages pushed but not yet popped (and not dropped)."""
        ...

    @property
    def spec(self) -> NetemSpec:
        """The spec applied to new pushes."""
        ...


def _check_clock(now_ns: int, clock_ns: int) -> None:
    if now_ns < clock_ns:
        raise ValueError(
            f"channel time went backwards: push at {now_ns} ns after a call at {clock_ns} ns"
        )


# --------------------------------------------------------------------------- perfect link


class PerfectLink:
    """A link without impairment: every message is due at its push time, in push order.

    Reconfigured to an impairing spec, it hands its state over to a NetemChannel seeded with
    `seed` and forwards every call to it, so a caller never has to swap channels: the result is
    the same as a NetemChannel(perfect spec, seed) reconfigured at that moment.
    """

    __slots__ = ("_clock_ns", "_inner", "_latency", "_queue", "_seed", "_sent", "_spec")

    def __init__(
        self, spec: NetemSpec | None = None, seed: int = 0, *, recent: int = RECENT_LATENCIES
    ) -> None:
        spec = NetemSpec() if spec is None else spec
        if not spec.is_perfect:
            raise NetemSpecError(
                f"netem: a PerfectLink needs a perfect spec, got '{spec.to_text()}' "
                "(make_channel picks the right channel)"
            )
        self._spec = spec
        self._seed = seed
        self._queue: deque[tuple[bytes, int]] = deque()
        self._clock_ns = -(1 << 63)
        self._sent = 0
        self._latency = _LatencyLog(recent)
        self._inner: NetemChannel | None = None

    def push(self, payload: bytes, now_ns: int) -> None:
        if self._inner is not None:
            self._inner.push(payload, now_ns)
            return
        if now_ns < self._clock_ns:
            _check_clock(now_ns, self._clock_ns)
        self._clock_ns = now_ns
        self._sent += 1
        self._queue.append((payload, now_ns))

    def pop_due(self, now_ns: int) -> list[bytes]:
        if self._inner is not None:
            return self._inner.pop_due(now_ns)
        queue = self._queue
        due: list[bytes] = []
        # Pushes are time-ordered (checked), so the queue is in due-time order.
        while queue and queue[0][1] <= now_ns:
            due.append(queue.popleft()[0])
            self._latency.record(0)
        if now_ns > self._clock_ns:
            self._clock_ns = now_ns
        return due

    def next_due_ns(self) -> int | None:
        if self._inner is not None:
            return self._inner.next_due_ns()
        return self._queue[0][1] if self._queue else None

    def reconfigure(self, spec: NetemSpec) -> None:
        if self._inner is not None:
            self._inner.reconfigure(spec)
        elif spec.is_perfect:
            self._spec = spec
        else:
            self._inner = NetemChannel._take_over(
                spec,
                self._seed,
                in_flight=list(self._queue),
                sent=self._sent,
                latency=self._latency,
                clock_ns=self._clock_ns,
            )
            self._queue.clear()

    @property
    def in_flight(self) -> int:
        if self._inner is not None:
            return self._inner.in_flight
        return len(self._queue)

    @property
    def spec(self) -> NetemSpec:
        if self._inner is not None:
            return self._inner.spec
        return self._spec

    def recent_latency_ns(self, n: int) -> array[int]:
        if self._inner is not None:
            return self._inner.recent_latency_ns(n)
        return self._latency.recent(n)

    def stats(self, samples: bool = True) -> ChannelStats:
        if self._inner is not None:
            return self._inner.stats(samples)
        log = self._latency
        recent, p50, p99 = log.snapshot(samples)
        return ChannelStats(
            sent=self._sent,
            delivered=log.count,
            dropped_loss=0,
            duplicated=0,
            reordered=0,
            corrupted=0,
            in_flight=len(self._queue),
            latency_samples_ns=recent,
            latency_count=log.count,
            latency_sum_ns=log.sum_ns,
            latency_max_ns=log.max_ns,
            latency_p50_ns=p50,
            latency_p99_ns=p99,
        )


# --------------------------------------------------------------------------- netem channel

_LOSS_NONE: Final = 0
_LOSS_RANDOM: Final = 1
_LOSS_GILBERT_ELLIOTT: Final = 2
_LOSS_FOUR_STATE: Final = 3
_LOSS_TRACE: Final = 4


class NetemChannel:
    """A tc-netem channel for a NetemSpec, seeded; see the module docstring for the semantics."""

    __slots__ = (
        "_clock_ns",
        "_corrupt_cor",
        "_corrupt_u32",
        "_corrupted",
        "_delay_cor",
        "_delay_ns",
        "_delivered",
        "_dropped_limit",
        "_dropped_loss",
        "_dup_cor",
        "_dup_u32",
        "_duplicated",
        "_fs",
        "_fs_state",
        "_gap",
        "_ge",
        "_ge_bad",
        "_getrandbits",
        "_heap",
        "_jitter_high",
        "_jitter_low",
        "_jitter_ns",
        "_latency",
        "_limit",
        "_loss_cor",
        "_loss_kind",
        "_loss_u32",
        "_perfect",
        "_rate_bit_s",
        "_rate_busy_until_ns",
        "_rate_cell_overhead",
        "_rate_cell_size",
        "_rate_overhead",
        "_reorder_cor",
        "_reorder_counter",
        "_reorder_u32",
        "_reordered",
        "_rng",
        "_sent",
        "_seq",
        "_spec",
        "_table",
        "_trace",
        "_trace_index",
    )

    def __init__(self, spec: NetemSpec, seed: int, *, recent: int = RECENT_LATENCIES) -> None:
        self._rng = random.Random(seed)
        # Bound once: it is called several times per message in the 1 kHz loop.
        self._getrandbits = self._rng.getrandbits
        # (due_ns, seq, payload, push_ns): seq breaks due-time ties in push order
        self._heap: list[tuple[int, int, bytes, int]] = []
        self._seq = 0
        self._clock_ns = -(1 << 63)
        self._rate_busy_until_ns = -(1 << 63)
        self._sent = 0
        self._delivered = 0
        self._dropped_loss = 0
        self._dropped_limit = 0
        self._duplicated = 0
        self._reordered = 0
        self._corrupted = 0
        self._latency = _LatencyLog(recent)
        self._configure(spec)

    # ----------------------------------------------------------------------- configuration

    def _new_crandom(self, correlation: float) -> list[int] | None:
        """tc's crndstate as [rho + 1, last]; None when uncorrelated (plain draws)."""
        rho = _u32(correlation)
        if rho == 0:
            return None
        return [rho + 1, self._getrandbits(32)]

    def _configure(self, spec: NetemSpec) -> None:
        self._spec = spec
        self._perfect = spec.is_perfect
        self._delay_ns = spec.delay_ns
        self._jitter_ns = spec.jitter_ns
        # tabledist() splits sigma so that sigma * t / 8192 cannot overflow 64 bits
        self._jitter_high, self._jitter_low = divmod(spec.jitter_ns, NETEM_DIST_SCALE)
        self._table = DIST_TABLES.get(spec.distribution)
        loss = spec.loss
        # Correlation histories are drawn in the kernel's init_crandom() order.
        self._delay_cor = self._new_crandom(spec.delay_correlation)
        self._loss_cor = self._new_crandom(
            loss.correlation if isinstance(loss, RandomLoss) else 0.0
        )
        self._dup_cor = self._new_crandom(spec.duplicate_correlation)
        self._reorder_cor = self._new_crandom(spec.reorder_correlation)
        self._corrupt_cor = self._new_crandom(spec.corrupt_correlation)
        self._dup_u32 = _u32(spec.duplicate_probability)
        self._corrupt_u32 = _u32(spec.corrupt_probability)
        self._reorder_u32 = _u32(spec.reorder_probability)
        self._gap = spec.reorder_gap if spec.reorder_probability > 0.0 else 0
        self._reorder_counter = 0
        self._loss_u32 = 0
        self._ge = (0, 0, 0, 0)
        self._ge_bad = False
        self._fs = (0, 0, 0, 0, 0)
        self._fs_state = 1
        self._trace: tuple[TraceRow, ...] = spec.trace
        self._trace_index = 0
        if spec.trace:
            self._loss_kind = _LOSS_TRACE
        elif isinstance(loss, RandomLoss) and loss.probability > 0.0:
            self._loss_kind = _LOSS_RANDOM
            self._loss_u32 = _u32(loss.probability)
        elif isinstance(loss, GilbertElliottLoss):
            self._loss_kind = _LOSS_GILBERT_ELLIOTT
            # kernel clg: a1 = p, a2 = r, a3 = h = UINT32_MAX - (1-h), a4 = 1-k
            self._ge = (
                _u32(loss.p),
                _u32(loss.r),
                _U32_MAX - _u32(loss.loss_in_bad),
                _u32(loss.loss_in_good),
            )
        elif isinstance(loss, FourStateLoss):
            self._loss_kind = _LOSS_FOUR_STATE
            # kernel clg: a1 = p13, a2 = p31, a3 = p32, a4 = p14, a5 = p23
            self._fs = (
                _u32(loss.p13),
                _u32(loss.p31),
                _u32(loss.p32),
                _u32(loss.p14),
                _u32(loss.p23),
            )
        else:
            self._loss_kind = _LOSS_NONE
        self._rate_bit_s = spec.rate_bit_s
        self._rate_overhead = spec.rate_packet_overhead_bytes
        self._rate_cell_size = spec.rate_cell_size_bytes
        self._rate_cell_overhead = spec.rate_cell_overhead_bytes
        self._limit = spec.limit_packets
        # tc queues a new message behind the last one in the queue, whatever spec scheduled it.
        if self._heap:
            latest_ns = max(entry[0] for entry in self._heap)
            self._rate_busy_until_ns = max(self._rate_busy_until_ns, latest_ns)

    @classmethod
    def _take_over(
        cls,
        spec: NetemSpec,
        seed: int,
        *,
        in_flight: list[tuple[bytes, int]],
        sent: int,
        latency: _LatencyLog,
        clock_ns: int,
    ) -> NetemChannel:
        """Continue a PerfectLink's traffic: its messages stay due at their push times."""
        channel = cls(spec, seed)
        channel._heap = [
            (push_ns, seq, payload, push_ns) for seq, (payload, push_ns) in enumerate(in_flight)
        ]
        channel._seq = len(in_flight)
        channel._sent = sent
        channel._delivered = latency.count
        channel._latency = latency
        channel._clock_ns = clock_ns
        if in_flight:
            channel._rate_busy_until_ns = max(push_ns for _, push_ns in in_flight)
        return channel

    def reconfigure(self, spec: NetemSpec) -> None:
        self._configure(spec)

    @property
    def spec(self) -> NetemSpec:
        return self._spec

    # ----------------------------------------------------------------------- random draws

    def _crandom(self, state: list[int] | None) -> int:
        """tc's get_crandom(): a 32-bit uniform number, correlated with the previous one."""
        value: int = self._getrandbits(32)
        if state is None:
            return value
        rho = state[0]
        answer = (value * (_TWO_POW_32 - rho) + state[1] * rho) >> 32
        state[1] = answer
        return answer

    def _sample_delay_ns(self) -> int:
        """tc's tabledist(delay, jitter): one delay [ns], possibly negative."""
        sigma = self._jitter_ns
        if sigma == 0:
            return self._delay_ns
        rnd = self._crandom(self._delay_cor)
        table = self._table
        # The kernel maps rnd with "% (2 sigma)" and "% size", which keep only its low bits and
        # so throw the correlation away; the high bits give the same distribution when
        # uncorrelated and keep the configured correlation (see the module docstring).
        if table is None:
            return ((rnd * 2 * sigma) >> 32) + self._delay_ns - sigma
        t = table[rnd >> 20]  # rnd * 4096 >> 32
        # (sigma % 8192) * t / 8192 rounded half away from zero, in C integer arithmetic
        x = self._jitter_low * t
        x = (x + 4096) >> 13 if x >= 0 else -((4096 - x) >> 13)
        return x + self._jitter_high * t + self._delay_ns

    def _lose_gilbert_elliott(self) -> bool:
        # The kernel's loss_gilb_ell(): transition first, then the loss draw of the old state.
        bits = self._getrandbits
        p_u32, r_u32, h_u32, loss_good_u32 = self._ge
        if self._ge_bad:
            if bits(32) < r_u32:
                self._ge_bad = False
            return bits(32) > h_u32
        if bits(32) < p_u32:
            self._ge_bad = True
        return bits(32) < loss_good_u32

    def _lose_four_state(self) -> bool:
        # The kernel's loss_4state(), strict comparisons included.
        rnd: int = self._getrandbits(32)
        p13, p31, p32, p14, p23 = self._fs
        state = self._fs_state
        if state == 1:
            if rnd < p14:
                self._fs_state = 4
                return True
            if p14 < rnd < p13 + p14:
                self._fs_state = 3
                return True
            return False
        if state == 2:
            if rnd < p23:
                self._fs_state = 3
                return True
            return False
        if state == 3:
            if rnd < p32:
                self._fs_state = 2
            elif p32 < rnd < p31 + p32:
                self._fs_state = 1
            elif p31 + p32 < rnd:
                return True
            return False
        self._fs_state = 1
        return False

    def _packet_time_ns(self, length_bytes: int) -> int:
        """tc's packet_time_ns(): serialisation time of one message at the rate [ns]."""
        length = length_bytes + self._rate_overhead
        if self._rate_cell_size:
            cells = -(-length // self._rate_cell_size)
            length = cells * (self._rate_cell_size + self._rate_cell_overhead)
        return max(length, 0) * 8_000_000_000 // self._rate_bit_s

    def _flip_bit(self, payload: bytes) -> bytes:
        if not payload:
            return payload
        corrupted = bytearray(payload)
        corrupted[self._rng.randrange(len(payload))] ^= 1 << self._rng.randrange(8)
        self._corrupted += 1
        return bytes(corrupted)

    # ----------------------------------------------------------------------- data path

    def push(self, payload: bytes, now_ns: int) -> None:
        if now_ns < self._clock_ns:
            _check_clock(now_ns, self._clock_ns)
        self._clock_ns = now_ns
        self._sent += 1
        if self._perfect:
            heapq.heappush(self._heap, (now_ns, self._seq, payload, now_ns))
            self._seq += 1
            return
        self._enqueue(payload, now_ns, True)

    def _enqueue(self, payload: bytes, now_ns: int, may_duplicate: bool) -> None:
        """netem_enqueue() for one message or one duplicate copy."""
        duplicate = (
            may_duplicate and self._dup_u32 != 0 and self._dup_u32 >= self._crandom(self._dup_cor)
        )
        row: TraceRow | None = None
        kind = self._loss_kind
        if kind != _LOSS_NONE:
            if kind == _LOSS_RANDOM:
                lost = self._loss_u32 >= self._crandom(self._loss_cor)
            elif kind == _LOSS_TRACE:
                row = self._trace[self._trace_index]
                self._trace_index = (self._trace_index + 1) % len(self._trace)
                lost = row.dropped
            elif kind == _LOSS_GILBERT_ELLIOTT:
                lost = self._lose_gilbert_elliott()
            else:
                lost = self._lose_four_state()
            if lost:
                self._dropped_loss += 1
                return
        # The copy is taken before the original may be corrupted, as skb_clone() is.
        copy = payload if duplicate else None
        if self._corrupt_u32 and self._corrupt_u32 >= self._crandom(self._corrupt_cor):
            payload = self._flip_bit(payload)
        if self._limit is not None and len(self._heap) >= self._limit:
            self._dropped_limit += 1
            return
        gap = self._gap
        if (
            gap == 0
            or self._reorder_counter < gap - 1
            or self._reorder_u32 < self._crandom(self._reorder_cor)
        ):
            delay_ns = row.delay_ns if row is not None else self._sample_delay_ns()
            if delay_ns < 0:
                delay_ns = 0
            due_ns = now_ns + delay_ns
            if self._rate_bit_s:
                if self._rate_busy_until_ns > due_ns:
                    due_ns = self._rate_busy_until_ns
                due_ns += self._packet_time_ns(len(payload))
                self._rate_busy_until_ns = due_ns
            self._reorder_counter += 1
        else:
            # Reordered: sent at once, ahead of the delayed messages.
            due_ns = now_ns
            self._reorder_counter = 0
            self._reordered += 1
        heapq.heappush(self._heap, (due_ns, self._seq, payload, now_ns))
        self._seq += 1
        if copy is not None:
            self._duplicated += 1
            self._enqueue(copy, now_ns, False)

    def pop_due(self, now_ns: int) -> list[bytes]:
        heap = self._heap
        due: list[bytes] = []
        if not heap or heap[0][0] > now_ns:
            return due
        record = self._latency.record
        pop = heapq.heappop
        while heap and heap[0][0] <= now_ns:
            due_ns, _, payload, push_ns = pop(heap)
            due.append(payload)
            record(due_ns - push_ns)
        self._delivered += len(due)
        if now_ns > self._clock_ns:
            self._clock_ns = now_ns
        return due

    def next_due_ns(self) -> int | None:
        return self._heap[0][0] if self._heap else None

    @property
    def in_flight(self) -> int:
        return len(self._heap)

    def recent_latency_ns(self, n: int) -> array[int]:
        return self._latency.recent(n)

    def stats(self, samples: bool = True) -> ChannelStats:
        log = self._latency
        recent, p50, p99 = log.snapshot(samples)
        return ChannelStats(
            sent=self._sent,
            delivered=self._delivered,
            dropped_loss=self._dropped_loss,
            dropped_limit=self._dropped_limit,
            duplicated=self._duplicated,
            reordered=self._reordered,
            corrupted=self._corrupted,
            in_flight=len(self._heap),
            latency_samples_ns=recent,
            latency_count=log.count,
            latency_sum_ns=log.sum_ns,
            latency_max_ns=log.max_ns,
            latency_p50_ns=p50,
            latency_p99_ns=p99,
        )


def make_channel(spec: NetemSpec, seed: int, *, recent: int = RECENT_LATENCIES) -> Channel:
    """A channel for `spec`: a PerfectLink for a perfect spec, else a seeded NetemChannel;
    it keeps the latencies of the last `recent` messages delivered.

    Either can be reconfigured to any spec later (a PerfectLink then turns into the
    NetemChannel it would have been).
    """
    if spec.is_perfect:
        return PerfectLink(spec, seed, recent=recent)
    return NetemChannel(spec, seed, recent=recent)
