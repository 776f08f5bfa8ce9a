"""The wire protocol: round trips, every validation reason, and a hypothesis fuzz of the
decoder and the inbox (10,000 random and mutated payloads, each accounted for)."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings

from common.errors import ProtocolError
from common.protocol import (
    MAX_PAYLOAD_BYTES,
    Grant,
    Inbox,
    Keys,
    MasterState,
    SlaveState,
    Start,
    decode,
    encode,
)
from tests.strategies import MASTER, MUTANTS, body, mutated_batches, payloads

SLAVE = SlaveState(
    7, 5, 0.007, 7_000_000, (1.7, 0.3), (0.0, 0.1), (1.7, 0.3), (2.0, -3.0), (2.0, 1.9),
    (0.1, -0.2), "RUN", 6,
)  # fmt: skip


@pytest.mark.parametrize("msg", [MASTER, SLAVE, Grant(3, 9), Start(10**18, 1_000_000, 20_000)])
def test_round_trip_is_exact(msg: object) -> None:
    assert decode(encode(msg), type(msg)) == msg


def test_keys_live_under_the_session() -> None:
    k = Keys("clinic-1")
    assert k.m2s_tx == "telerehab/clinic-1/m2s/tx" and k.s2m_rx == "telerehab/clinic-1/s2m/rx"
    assert k.inbound("slave", direct=False) == k.m2s_rx
    assert k.inbound("slave", direct=True) == k.m2s_tx
    assert k.inbound("master", direct=False) == k.s2m_rx


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\x00" * (MAX_PAYLOAD_BYTES + 1), "oversized"),
        (b"\xc1", "undecodable"),
        (msgpack.packb([1, 2, 3]), "not_a_map"),
        (body(v=2), "bad_version"),
        (body(v="1"), "bad_version"),
        (body(kind="slave_state"), "wrong_kind"),
        (body(q_rad=...), "missing_field"),
        (body(q_rad="up"), "wrong_type"),
        (body(q_rad=[1.0]), "wrong_type"),
        (body(seq=1.5), "wrong_type"),
        (body(x_m=[math.nan, 0.0]), "not_finite"),
        (body(dx_mps=[math.inf, 0.0]), "not_finite"),
        (body(x_m=[1e9, 0.0]), "out_of_range"),
        (body(seq=-1), "out_of_range"),
        (body(t_sim_s=-0.5), "out_of_range"),
    ],
    ids=[
        "oversized", "undecodable", "not-a-map", "version", "version-type", "kind", "missing",
        "type", "pair-length", "int-type", "nan", "inf", "range", "negative-seq", "negative-time",
    ],
)  # fmt: skip
def test_each_validation_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        decode(payload, MasterState)
    assert info.value.reason == reason


def test_integers_are_accepted_for_floats_and_extra_fields_ignored() -> None:
    msg = decode(body(x_m=[1, 0], extra="ignored"), MasterState)
    assert msg.x_m == (1.0, 0.0) and isinstance(msg.x_m[0], float)


def test_inbox_newest_wins_and_counts_duplicates_and_stale() -> None:
    inbox = Inbox(MasterState)
    assert inbox.offer(encode(MASTER._replace(seq=5)), 10**7)
    assert not inbox.offer(encode(MASTER._replace(seq=5)), 10**7)  # duplicate
    assert not inbox.offer(encode(MASTER._replace(seq=4)), 10**7)  # stale (reordered)
    assert inbox.offer(encode(MASTER._replace(seq=6)), 10**7)
    assert inbox.offer(encode(MASTER._replace(seq=0, boot=999)), 10**7)  # restarted sender
    assert not inbox.offer(b"junk", 0)
    assert inbox.latest.boot == 999
    assert inbox.counters() == {
        "arrived": 6, "accepted": 3, "rejected": {"duplicate": 1, "stale": 1, "undecodable": 1},
    }  # fmt: skip


def test_inbox_check_on_one_thread_offer_on_another() -> None:
    """A receiving thread checks (no counter moves), the control thread takes what was
    checked: the same counts as `offer`, a rejection counted under its reason."""
    inbox = Inbox(MasterState)
    good, junk = inbox.check(encode(MASTER._replace(seq=5))), inbox.check(b"junk")
    assert isinstance(good, MasterState) and good.seq == 5
    assert isinstance(junk, ProtocolError) and junk.reason == "undecodable"
    assert inbox.counters() == {"arrived": 0, "accepted": 0, "rejected": {}}
    assert inbox.offer_record(good, 10**7)
    assert not inbox.offer_record(junk, 10**7)
    assert inbox.counters() == {"arrived": 2, "accepted": 1, "rejected": {"undecodable": 1}}


def test_inbox_drops_samples_older_than_its_limit() -> None:
    inbox = Inbox(MasterState, max_age_ns=50_000_000)
    assert not inbox.offer(encode(MASTER), MASTER.t_send_ns + 60_000_000)
    assert inbox.drops["too_old"] == 1


# -- fuzz ---------------------------------------------------------------------------------

FUZZ_INBOX = Inbox(MasterState)
FUZZ_SENT = [0]


# 10 000 payloads, 40 to an example: 8 drawn, each with its MUTANTS (hypothesis costs ~5 ms
# per example on a slow VM, and ~2 ms per payload drawn: 10 000 single draws took 71 s
# there, 10 000 drawn 40 to an example 20 s)
FUZZ_DRAWN = 8
FUZZ_PER_EXAMPLE = FUZZ_DRAWN * (1 + MUTANTS)


@pytest.mark.slow
@settings(
    max_examples=10_000 // FUZZ_PER_EXAMPLE,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(mutated_batches(payloads, FUZZ_DRAWN))
def test_fuzz_decoder_and_inbox(batch: list[bytes]) -> None:
    """Any payload: the decoder returns a valid record or raises ProtocolError (never
    anything else), and the inbox counts it exactly once."""
    for payload in batch:
        try:
            msg = decode(payload, MasterState)
        except ProtocolError as exc:
            assert exc.reason
        else:
            pairs = [p for p in msg[4:] if isinstance(p, tuple)]
            assert all(math.isfinite(v) for pair in pairs for v in pair)
        before = FUZZ_INBOX.arrived
        FUZZ_INBOX.offer(payload, 10**18)
        FUZZ_SENT[0] += 1
        c = FUZZ_INBOX.counters()
        assert c["arrived"] == before + 1
        assert c["accepted"] + sum(c["rejected"].values()) == c["arrived"] == FUZZ_SENT[0]
