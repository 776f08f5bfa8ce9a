"""Percentiles of a stream of samples in fixed memory, for runs of any length.

`Quantiles` bins integer samples (ns) the way an HDR histogram does: exactly below 1024,
above it in buckets 1/512 of their value wide (1024 sub-buckets per power of two, the upper
half used), so that a percentile is off by at most ~0.1 % of its value. Each bucket keeps the
count and the sum of its samples and stands for their mean, which is exact when they are all
equal: equal samples give exact percentiles. Count, sum, min and max are exact. Its size is
fixed (2 x 23 k buckets, 0.7 MB), whatever the run's length.
"""

from __future__ import annotations

import math
from typing import Self

import numpy as np
import numpy.typing as npt

# samples below SUB are binned exactly; above, HALF buckets per power of two
SUB = 1024
HALF = SUB // 2
# |sample| is clipped here (2^53 ns: 104 days), where float64 still holds it exactly
LIMIT = 2**53 - 1
BUCKETS = SUB + (LIMIT.bit_length() - 10) * HALF
# samples queued before they are binned
FOLD = 1024


def bucket_of(magnitude: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """The bucket of each |sample| (int64, >= 0, <= LIMIT)."""
    m = np.asarray(magnitude, dtype=np.int64)
    # bit length from the float exponent: exact for integers below 2^53
    bits = np.frexp(m.astype(np.float64))[1].astype(np.int64)
    shift = np.maximum(bits - 10, 0)
    wide = SUB + (shift - 1) * HALF + ((m >> shift) - HALF)
    return np.where(m < SUB, m, wide)


class Quantiles:
    """Count, mean, max and linear-interpolation percentiles (as numpy's default) of every
    integer sample added, to ~0.1 %, in fixed memory.

    `add` only queues its samples; they are binned FOLD at a time (binning has a fixed cost,
    which a realtime process's helper thread should not pay every 10 ms with the GIL held)."""

    __slots__ = ("_buf", "_count", "_max", "_min", "_n", "_queued", "_sum", "_total")

    def __init__(self) -> None:
        # per bucket: negative samples' buckets first, then the others'
        self._n = np.zeros(2 * BUCKETS, dtype=np.int64)
        self._sum = np.zeros(2 * BUCKETS, dtype=np.float64)
        self._count = 0
        self._total = 0
        self._min: int | None = None
        self._max: int | None = None
        self._buf: list[npt.NDArray[np.int64]] = []
        self._queued = 0

    def copy(self) -> Self:
        self._fold()
        out = type(self)()
        for name in ("_n", "_sum"):
            getattr(out, name)[...] = getattr(self, name)
        out._count, out._total, out._min, out._max = self._count, self._total, self._min, self._max
        return out

    def add(self, samples: npt.ArrayLike) -> None:
        """Add integer samples (e.g. ns)."""
        x = np.array(samples, dtype=np.int64).ravel()  # a copy: the caller may reuse its own
        if x.size:
            self._buf.append(x)
            self._queued += x.size
            if self._queued >= FOLD:
                self._fold()

    def _fold(self) -> None:
        if not self._buf:
            return
        x = np.clip(np.concatenate(self._buf), -LIMIT, LIMIT)
        self._buf, self._queued = [], 0
        self._count += int(x.size)
        self._total += int(x.sum(dtype=np.int64))
        lo, hi = int(x.min()), int(x.max())
        self._min = lo if self._min is None else min(self._min, lo)
        self._max = hi if self._max is None else max(self._max, hi)
        key = np.where(x >= 0, BUCKETS, 0) + bucket_of(np.abs(x))
        # counted over the span of buckets used only: no temporary of the whole table
        first = int(key.min())
        key -= first
        span = slice(first, first + int(key.max()) + 1)
        self._n[span] += np.bincount(key)
        # float64 sums of integers: exact below 2^53, so a bucket of equal samples is exact
        self._sum[span] += np.bincount(key, weights=x.astype(np.float64))

    @property
    def count(self) -> int:
        return self._count + self._queued

    @property
    def min(self) -> int | None:
        self._fold()
        return self._min

    @property
    def max(self) -> int | None:
        self._fold()
        return self._max

    def mean(self) -> float | None:
        self._fold()
        return self._total / self._count if self._count else None

    def summary(self, unit: float = 1.0) -> dict[str, float | None]:
        """p50, p99, mean and max in `unit`s (e.g. 1e6 for ns samples in ms); None if empty."""
        p50, p99 = self.percentiles((50, 99))
        mean, top = self.mean(), self.max
        return {
            "p50": None if p50 is None else p50 / unit,
            "p99": None if p99 is None else p99 / unit,
            "mean": None if mean is None else mean / unit,
            "max": None if top is None else top / unit,
        }

    def percentiles(self, qs: tuple[float, ...]) -> list[float | None]:
        """The q-th percentiles (0-100) with numpy's linear interpolation; None if empty."""
        self._fold()
        if self._count == 0:
            return [None for _ in qs]
        # the occupied buckets in value order: negatives from the largest magnitude down
        neg = np.flatnonzero(self._n[:BUCKETS])[::-1]
        at = np.concatenate((neg, BUCKETS + np.flatnonzero(self._n[BUCKETS:])))
        counts = self._n[at]
        value = self._sum[at] / counts
        ends = np.cumsum(counts)  # samples up to and including each bucket

        def nth(k: int) -> float:
            return float(value[np.searchsorted(ends, k, side="right")])

        out: list[float | None] = []
        for q in qs:
            position = (self._count - 1) * (q / 100.0)
            below = math.floor(position)
            a, b = nth(below), nth(min(below + 1, self._count - 1))
            t = position - below
            # numpy's lerp: exact at both ends
            out.append(a + (b - a) * t if t < 0.5 else b - (b - a) * (1.0 - t))
        return out
