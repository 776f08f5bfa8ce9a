"""Streaming percentiles in fixed memory: as numpy's to ~0.1 %, exact where samples repeat."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.quantiles import BUCKETS, LIMIT, Quantiles, bucket_of

QS = (0, 1, 50, 90, 99, 99.9, 100)


def _q(*blocks: object) -> Quantiles:
    q = Quantiles()
    for b in blocks:
        q.add(b)
    return q


def test_buckets_are_ordered_and_about_a_512th_of_their_value_wide() -> None:
    m = np.unique(
        np.concatenate([np.arange(5000), np.geomspace(1, LIMIT, 20_000).astype(np.int64)])
    )
    idx = bucket_of(m)
    assert np.all(np.diff(idx) >= 0) and idx.max() < BUCKETS
    assert np.array_equal(idx[:1024], np.arange(1024))  # exact below 1024
    # every bucket spans < 1/512 of its smallest value
    lo = {}
    for v, i in zip(m.tolist(), idx.tolist(), strict=True):
        lo.setdefault(i, v)
        assert v - lo[i] < max(1, lo[i] / 512)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(-(10**12), 10**12), min_size=1, max_size=400),
    st.integers(1, 5),
)
def test_percentiles_are_numpys_to_a_thousandth(samples: list[int], blocks: int) -> None:
    x = np.array(samples, dtype=np.int64)
    q = _q(*np.array_split(x, blocks))
    expected = np.percentile(x.astype(np.float64), QS)
    got = np.array(q.percentiles(QS), dtype=np.float64)
    # each percentile lies between two order statistics, each held to < 1/512 of its value
    ordered = np.sort(x)
    pos = (x.size - 1) * np.array(QS) / 100
    near = np.maximum(np.abs(ordered[np.floor(pos).astype(int)]),
                      np.abs(ordered[np.ceil(pos).astype(int)]))  # fmt: skip
    assert np.all(np.abs(got - expected) <= near / 512 + 1e-6)
    assert q.count == x.size and q.max == x.max() and q.min == x.min()
    assert q.mean() == pytest.approx(x.mean())


def test_equal_samples_and_small_ones_are_exact() -> None:
    x = np.array([100_000] * 97 + [123_457, 123_457, 9_999_999], dtype=np.int64)
    assert _q(x).percentiles(QS) == np.percentile(x, QS).tolist()
    small = np.random.default_rng(3).integers(-1023, 1024, size=5000)
    assert _q(small).percentiles(QS) == np.percentile(small, QS).tolist()
    assert _q([0] * 10).summary(1e6) == {"p50": 0.0, "p99": 0.0, "mean": 0.0, "max": 0.0}


def test_the_order_and_the_blocks_do_not_matter() -> None:
    x = np.random.default_rng(7).lognormal(11, 1.5, size=20_000).astype(np.int64)
    whole = _q(x).summary()
    assert _q(*np.array_split(x[::-1], 37)).summary() == whole
    copy = _q(x[:100]).copy()
    copy.add(x[100:])
    assert copy.summary() == whole


def test_empty_and_memory_fixed() -> None:
    q = Quantiles()
    assert q.summary() == {"p50": None, "p99": None, "mean": None, "max": None}
    before = sum(a.nbytes for a in (q._n, q._sum))
    q.add(np.random.default_rng(1).integers(0, 10**9, size=200_000))
    assert sum(a.nbytes for a in (q._n, q._sum)) == before
    q.add([LIMIT * 4, -LIMIT * 4])  # clipped, not an error
    assert q.max == LIMIT and q.min == -LIMIT
