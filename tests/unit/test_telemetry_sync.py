"""The telemetry sync's pure parts: which batches a receiver holds (SeqWindow), the query and
reply on the wire, and what a leaving sender puts again (lacking_batches)."""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.errors import ProtocolError
from common.protocol import (
    MAX_MISSING_BATCHES,
    SeqWindow,
    decode_sync_query,
    decode_sync_reply,
    encode_sync_query,
    encode_sync_reply,
    lacking_batches,
)


def test_a_window_notes_what_is_missing_and_fills_it_once() -> None:
    w = SeqWindow(3)
    assert w.take(4) and w.take(7)
    assert (w.newest, w.missing) == (7, {5, 6})
    assert w.take(6)  # late (sent again): new
    assert not w.take(6) and not w.take(7) and not w.take(4)  # duplicates
    assert not w.take(2)  # older than the first one seen: not in the window
    assert w.lacking(0) == (7, (5,))
    assert w.lacking(6) == (7, ())
    assert w.lacking(None) == (7, ())


def test_a_window_remembers_only_the_newest_missing() -> None:
    w = SeqWindow(0)
    w.take(10 * MAX_MISSING_BATCHES)
    assert len(w.missing) == MAX_MISSING_BATCHES
    assert min(w.missing) == 9 * MAX_MISSING_BATCHES
    w.take(10 * MAX_MISSING_BATCHES + 5)
    assert len(w.missing) == MAX_MISSING_BATCHES
    assert max(w.missing) == 10 * MAX_MISSING_BATCHES + 4


@given(st.lists(st.integers(0, 60), min_size=1, max_size=200))
def test_a_window_holds_exactly_what_arrived(arrivals: list[int]) -> None:
    w = SeqWindow(arrivals[0])
    held = {arrivals[0]}
    for seq in arrivals[1:]:
        new = w.take(seq)
        assert new == (seq not in held and seq > arrivals[0])
        if new:
            held.add(seq)
    assert w.newest == max(held)
    assert w.missing == set(range(arrivals[0], w.newest + 1)) - held


def test_lacking_batches_are_the_missing_kept_ones_and_all_after_the_newest() -> None:
    kept = dict.fromkeys(range(10, 20), b"")
    assert lacking_batches(kept, 19, ()) == []
    assert lacking_batches(kept, 17, (3, 12)) == [12, 18, 19]  # 3 is no longer kept
    assert lacking_batches(kept, -1, ()) == list(range(10, 20))
    assert lacking_batches({}, -1, ()) == []


def test_the_sync_query_and_reply_round_trip() -> None:
    assert decode_sync_query(encode_sync_query("slave", 123, 7)) == ("slave", 123, 7)
    assert decode_sync_query(msgpack.packb(["slave", 123])) == ("slave", 123, None)
    assert decode_sync_reply(encode_sync_reply(9, [4, 6])) == (9, (4, 6))
    assert decode_sync_reply(msgpack.packb(-1)) == (-1, ())  # a bridge of the 2-field query


@pytest.mark.parametrize(
    "payload",
    [b"\xc1", msgpack.packb("slave"), msgpack.packb([1, 2, 3]), msgpack.packb(["s", 1, "x"]),
     msgpack.packb(["s"]), msgpack.packb(["s", 1.5, 0])],
)  # fmt: skip
def test_a_bad_sync_query_is_a_protocol_error(payload: bytes) -> None:
    with pytest.raises(ProtocolError):
        decode_sync_query(payload)


@pytest.mark.parametrize(
    "payload",
    [b"\xc1", msgpack.packb("x"), msgpack.packb([1]), msgpack.packb([1, [2, "3"]]),
     msgpack.packb([1.0, []]), msgpack.packb([1, 2])],
)  # fmt: skip
def test_a_bad_sync_reply_is_a_protocol_error(payload: bytes) -> None:
    with pytest.raises(ProtocolError):
        decode_sync_reply(payload)
