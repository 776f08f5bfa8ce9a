"""Percentiles of a stream of samples in fixed memory, for runs of any length.

`Quantiles` bins integer samples (ns) the way an HDR histogram does: exactly below 1024,
above it in buckets 1/512 of their value wide (1024 sub-buckets per power of two, the upper
half used), so that a percentile is off by at most ~0.1 % of its value. Each bucket keeps the
sum, the minimum and the maximum of its samples, and stands for their mean (for its one
value when all its samples are equal, so equal samples give exact percentiles). Count,
sum and max are exact. Its size is fixed (~28 k buckets a sign), whatever the run's length.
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
    integer sample added, to ~0.1 %, in fixed memory."""

    __slots__ = ("_hi", "_lo", "_n", "_sum", "count", "max", "min", "total")

    def __init__(self) -> None:
        # per bucket, for negative samples ([0]) and the others ([1])
        self._n = np.zeros((2, BUCKETS), dtype=np.int64)
        self._sum = np.zeros((2, BUCKETS), dtype=np.float64)
        self._lo = np.full((2, BUCKETS), np.inf)
        self._hi = np.full((2, BUCKETS), -np.inf)
        self.count = 0
        self.total = 0
        self.min: int | None = None
        self.max: int | None = None

    def copy(self) -> Self:
        out = type(self)()
        for name in ("_n", "_sum", "_lo", "_hi"):
            getattr(out, name)[...] = getattr(self, name)
        out.count, out.total, out.min, out.max = self.count, self.total, self.min, self.max
        return out

    def add(self, samples: npt.ArrayLike) -> None:
        """Add integer samples (e.g. ns)."""
        x = np.clip(np.asarray(samples, dtype=np.int64).ravel(), -LIMIT, LIMIT)
        if x.size == 0:
            return
        self.count += int(x.size)
        self.total += int(x.sum(dtype=np.int64))
        lo, hi = int(x.min()), int(x.max())
        self.min = lo if self.min is None else min(self.min, lo)
        self.max = hi if self.max is None else max(self.max, hi)
        sign = (x >= 0).astype(np.int64)
        idx = bucket_of(np.abs(x))
        values = x.astype(np.float64)
        np.add.at(self._n, (sign, idx), 1)
        np.add.at(self._sum, (sign, idx), values)
        np.minimum.at(self._lo, (sign, idx), values)
        np.maximum.at(self._hi, (sign, idx), values)

    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def summary(self, unit: float = 1.0) -> dict[str, float | None]:
        """p50, p99, mean and max in `unit`s (e.g. 1e6 for ns samples in ms); None if empty."""
        p50, p99 = self.percentiles((50, 99))
        mean = self.mean()
        return {
            "p50": None if p50 is None else p50 / unit,
            "p99": None if p99 is None else p99 / unit,
            "mean": None if mean is None else mean / unit,
            "max": None if self.max is None else self.max / unit,
        }

    def percentiles(self, qs: tuple[float, ...]) -> list[float | None]:
        """The q-th percentiles (0-100) with numpy's linear interpolation; None if empty."""
        if self.count == 0:
            return [None for _ in qs]
        # the occupied buckets in value order: negatives from the largest magnitude down
        order = [(0, np.flatnonzero(self._n[0])[::-1]), (1, np.flatnonzero(self._n[1]))]
        counts = np.concatenate([self._n[s, i] for s, i in order])
        lo = np.concatenate([self._lo[s, i] for s, i in order])
        hi = np.concatenate([self._hi[s, i] for s, i in order])
        mean = np.concatenate([self._sum[s, i] for s, i in order]) / counts
        value = np.where(lo == hi, lo, np.clip(mean, lo, hi))
        ends = np.cumsum(counts)  # samples up to and including each bucket

        def nth(k: int) -> float:
            return float(value[np.searchsorted(ends, k, side="right")])

        out: list[float | None] = []
        for q in qs:
            position = (self.count - 1) * (q / 100.0)
            below = math.floor(position)
            a, b = nth(below), nth(min(below + 1, self.count - 1))
            t = position - below
            # numpy's lerp: exact at both ends
            out.append(a + (b - a) * t if t < 0.5 else b - (b - a) * (1.0 - t))
        return out
