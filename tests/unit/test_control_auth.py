"""Unit tests of the control plane's authentication: the two keys, the start handshake
between in-memory parties, and the checks of start, grants, hop tags and queries."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import AuthError, ConfigError
from common.protocol import Grant, Hello, Keys, Start, encode
from telerehab_runtime.auth import (
    HOP_ATTACHMENT_BYTES,
    MAGIC_HOP,
    Signer,
    derive_relay_key,
    key_id,
    load_key,
    load_operator_key,
    load_relay_key,
    read_key_file,
    read_relay_key_file,
    write_key_pair,
)
from telerehab_runtime.control_auth import (
    GRACE_S,
    Handshake,
    KeyRing,
    OperatorAuth,
    RelayAuth,
    SiteAuth,
)

SESSION = "cp"
KEYS = Keys(SESSION)
KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
RELAY = derive_relay_key(KEY)
NOW = 1_800_000_000_000_000_000


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def party(
    role: str,
    ring: KeyRing,
    boot: int,
    *,
    direct: bool,
    clock: Clock | None = None,
    run: tuple[int, int] | None = None,
) -> Handshake:
    if role == "netem":
        parties: tuple[str, ...] = ("master", "slave")
    else:
        peer = "slave" if role == "master" else "master"
        parties = (peer,) if direct else (peer, "netem")
    return Handshake(
        role, SESSION, boot, ring, parties, via_relay=not direct, clock=clock or Clock(), run=run
    )


def exchange(parties: list[Handshake], rounds: int = 4) -> None:
    """Everyone's hello to everyone, a few times (as the Zenoh link does every 50 ms)."""
    for _ in range(rounds):
        for sender in parties:
            payload, att = sender.make_hello()
            for receiver in parties:
                receiver.offer(sender.key_expr, payload, att)


def site_ring(key: bytes | None) -> KeyRing:
    return KeyRing.for_site(key)


# --- keys -------------------------------------------------------------------------------


def test_the_relay_key_is_derived_one_way_and_distinct() -> None:
    assert derive_relay_key(KEY) == derive_relay_key(KEY) != KEY
    assert derive_relay_key(KEY) != derive_relay_key(OTHER)
    assert len(key_id(KEY)) == 8 and key_id(KEY) != key_id(RELAY)
    assert KEY.hex() not in key_id(KEY)


def test_keygen_pair_files_and_who_may_read_which(tmp_path: Path) -> None:
    session, relay = str(tmp_path / "session.key"), str(tmp_path / "relay.key")
    ids = write_key_pair(session, relay)
    for path in (session, relay):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    key = read_key_file(session)
    assert read_relay_key_file(relay) == derive_relay_key(key)
    assert ids == (key_id(key), key_id(derive_relay_key(key)))
    assert Path(relay).read_text().startswith("relay:")
    with pytest.raises(ConfigError, match="relay must not"):
        read_relay_key_file(session)
    with pytest.raises(ConfigError, match="holds a relay key"):
        read_key_file(relay)
    # the operator may use either file: the same relay key
    assert load_operator_key(relay) == load_operator_key(session) == derive_relay_key(key)
    with pytest.raises(ConfigError, match="already exists"):
        write_key_pair(str(tmp_path / "new.key"), relay)
    assert not (tmp_path / "new.key").exists()  # nothing half-written


def test_key_environment_variables_are_checked() -> None:
    relay_text = "relay:" + RELAY.hex()
    assert load_relay_key(environ={"TELEREHAB_RELAY_KEY": relay_text}) == RELAY
    with pytest.raises(ConfigError, match="not a session key"):
        load_relay_key(environ={"TELEREHAB_RELAY_KEY": KEY.hex()})
    with pytest.raises(ConfigError, match="holds a relay key"):
        load_key(environ={"TELEREHAB_KEY": relay_text})
    assert load_operator_key(environ={"TELEREHAB_KEY": KEY.hex()}) == RELAY
    assert load_operator_key(environ={}) is None


# --- the handshake ----------------------------------------------------------------------


@pytest.mark.parametrize("key", [KEY, None], ids=["keys", "no-keys"])
@pytest.mark.parametrize("direct", [True, False], ids=["direct", "relay"])
def test_matching_processes_complete_the_handshake(key: bytes | None, direct: bool) -> None:
    ring = site_ring(key)
    parties = [party("master", ring, 100, direct=direct), party("slave", ring, 200, direct=direct)]
    if not direct:
        parties.append(party("netem", KeyRing.for_relay(ring.relay), 300, direct=False))
    exchange(parties)
    for p in parties:
        assert p.done and p.failure() is None
        assert p.tally.report()["rejected"] == {}
    assert parties[1].peer_boot["master"] == 100 and parties[0].peer_boot["slave"] == 200


@pytest.mark.parametrize("key", [KEY, None], ids=["keys", "no-keys"])
@pytest.mark.parametrize("direct", [True, False], ids=["direct", "relay"])
def test_sites_of_different_runs_all_refuse_at_once(key: bytes | None, direct: bool) -> None:
    # a master of 8 s and a slave of 5 s (two config files): nobody completes, and every
    # process, the relay too, says why without waiting for a grace
    ring = site_ring(key)
    m = party("master", ring, 1, direct=direct, run=(8000, 1_000_000))
    s = party("slave", ring, 2, direct=direct, run=(5000, 1_000_000))
    parties = [m, s]
    if not direct:
        parties.append(party("netem", KeyRing.for_relay(ring.relay), 3, direct=False))
    exchange(parties)
    assert not m.done and not s.done
    assert m.refusal == (
        "master: the slave runs 5000 ticks of 1 ms, this master 8000 ticks of 1 ms: give both "
        "sites the same run.duration_s and run.dt_s (the same config file)"
    )
    assert s.refusal is not None
    assert s.refusal.startswith("slave: the master runs 8000 ticks of 1 ms, this slave 5000 ")
    if not direct:
        assert parties[2].refusal is not None
        assert parties[2].refusal.startswith(
            "relay: the master runs 8000 ticks of 1 ms, the slave 5000 ticks of 1 ms: "
        )
    # the same runs, or a party that says nothing of its run (the relay; an older client),
    # complete as before
    a = party("master", ring, 1, direct=True, run=(8000, 1_000_000))
    b = party("slave", ring, 2, direct=True, run=(8000, 1_000_000))
    c = party("master", ring, 3, direct=True)
    d = party("slave", ring, 4, direct=True, run=(5000, 2_000_000))
    exchange([a, b])
    exchange([c, d])
    for p in (a, b, c, d):
        assert p.done and p.refusal is None


def test_a_newcomer_to_a_running_session_is_not_compared() -> None:
    # a master restarted mid-run, for 3 s, joins a slave and a relay that run 6 s already
    ring = site_ring(KEY)
    m = party("master", ring, 1, direct=False, run=(6000, 1_000_000))
    s = party("slave", ring, 2, direct=False, run=(6000, 1_000_000))
    relay = party("netem", KeyRing.for_relay(ring.relay), 3, direct=False)
    exchange([m, s, relay])
    assert m.done and s.done and relay.done
    again = party("master", ring, 4, direct=False, run=(3000, 1_000_000))
    exchange([again, s, relay])
    assert again.done
    for p in (again, s, relay):
        assert p.refusal is None


def test_a_step_of_another_length_is_refused_too() -> None:
    m = party("master", site_ring(None), 1, direct=True, run=(1000, 1_000_000))
    s = party("slave", site_ring(None), 2, direct=True, run=(1000, 500_000))
    exchange([m, s])
    said = m.refusal or ""
    assert "the slave runs 1000 ticks of 0.5 ms, this master 1000 ticks of 1 ms" in said


MISMATCHES = {
    # (master ring, slave ring): (what the master says, what the slave says)
    "slave only": (None, KEY, "the slave authenticates its messages", "the master sends no auth"),
    "master only": (KEY, None, "the slave sends no authentication", "holds no key"),
    "other keys": (OTHER, KEY, "the slave's key differs", "the master's key differs"),
}


@pytest.mark.parametrize("case", list(MISMATCHES))
def test_a_key_mismatch_is_one_line_after_the_grace(case: str) -> None:
    mkey, skey, master_says, slave_says = MISMATCHES[case]
    clock = Clock()
    m = party("master", site_ring(mkey), 1, direct=True, clock=clock)
    s = party("slave", site_ring(skey), 2, direct=True, clock=clock)
    m.begin()
    s.begin()
    exchange([m, s])
    assert not m.done and not s.done
    assert m.failure() is None and s.failure() is None  # a good hello may still come
    clock.t = GRACE_S
    assert master_says in (m.failure() or "")
    assert slave_says in (s.failure() or "")
    if case == "other keys":  # both ids named, never a key
        assert key_id(KEY) in s.failure() and key_id(OTHER) in s.failure()
        assert KEY.hex() not in s.failure()


@pytest.mark.parametrize(
    ("relay_ring", "site_says", "relay_says"),
    [
        (KeyRing(), "the relay sends no authentication", "the master authenticates"),
        (KeyRing.for_relay(derive_relay_key(OTHER)), "the relay's key differs", "key differs"),
    ],
    ids=["relay-without-key", "relay-with-another-key"],
)
def test_the_relay_must_hold_the_sessions_relay_key(
    relay_ring: KeyRing, site_says: str, relay_says: str
) -> None:
    clock = Clock()
    m = party("master", site_ring(KEY), 1, direct=False, clock=clock)
    s = party("slave", site_ring(KEY), 2, direct=False, clock=clock)
    r = party("netem", relay_ring, 3, direct=False, clock=clock)
    for p in (m, s, r):
        p.begin()
    exchange([m, s, r])
    clock.t = GRACE_S + 1
    assert site_says in (m.failure() or "") and site_says in (s.failure() or "")
    assert relay_says in (r.failure() or "")


def test_forged_hellos_are_counted_and_change_nothing() -> None:
    clock = Clock()
    ring = site_ring(KEY)
    m = party("master", ring, 10, direct=True, clock=clock)
    s = party("slave", ring, 20, direct=True, clock=clock)
    rogue = party("master", KeyRing(), 999, direct=True)  # no key, claims to be the master
    wrong = party("master", site_ring(OTHER), 998, direct=True)
    for _ in range(5):
        s.offer(rogue.key_expr, *rogue.make_hello())
        s.offer(wrong.key_expr, *wrong.make_hello())
    s.offer(KEYS.hello("netem"), *rogue.make_hello())  # not a party of a direct session
    exchange([m, s])
    clock.t = 10 * GRACE_S
    assert s.done and s.failure() is None
    assert s.peer_boot["master"] == 10  # the rogue's boots were never pinned
    assert s.tally.report()["rejected"] == {
        "hello": {"auth_missing": 5, "auth_bad_mac": 5, "not_a_party": 1}
    }


def test_an_old_hello_replayed_is_rejected_after_the_new_boot() -> None:
    ring = site_ring(KEY)
    old = party("master", ring, 10, direct=True)
    new = party("master", ring, 20, direct=True)
    s = party("slave", ring, 30, direct=True)
    captured = old.make_hello()
    exchange([new, s])
    assert s.done
    s.offer(old.key_expr, *captured)
    assert s.tally.report()["rejected"]["hello"] == {"auth_replay": 1}


def test_a_hello_for_another_role_on_a_signed_key_is_rejected() -> None:
    ring = site_ring(KEY)
    s = party("slave", ring, 30, direct=True)
    payload = encode(Hello("netem", 5, b"n" * 16, {}, False, True, {}))
    att = Signer(KEY, SESSION).attachment(KEYS.hello("master"), 5, 1, payload)
    s.offer(KEYS.hello("master"), payload, att)
    assert s.tally.report()["rejected"]["hello"] == {"wrong_role": 1}


def test_a_process_that_is_done_still_answers_a_newcomer() -> None:
    ring = site_ring(KEY)
    m1, s = party("master", ring, 1, direct=True), party("slave", ring, 2, direct=True)
    exchange([m1, s])
    assert s.done
    m2 = party("master", ring, 3, direct=True)  # the master restarted
    assert s.offer(m2.key_expr, *m2.make_hello())  # answer it
    exchange([m2, s])
    assert m2.done and s.peer_boot["master"] == 3


# --- start, grants, states --------------------------------------------------------------


def sites(direct: bool, key: bytes | None = KEY) -> tuple[SiteAuth, SiteAuth]:
    master = SiteAuth(key, "master", "slave", KEYS, direct=direct, boot=100)
    slave = SiteAuth(key, "slave", "master", KEYS, direct=direct, boot=200)
    return master, slave


def test_start_forged_replayed_or_older_is_counted_and_refused() -> None:
    master, slave = sites(direct=True)
    slave.state_verify(KEYS.m2s_tx)
    payload = encode(Start(NOW, 1_000_000, 1000))
    good = master.start_attachment(payload)
    wrong = SiteAuth(OTHER, "master", "slave", KEYS, direct=True, boot=100)
    older = SiteAuth(KEY, "master", "slave", KEYS, direct=True, boot=50)
    slave.handshake.peer_boot["master"] = 100
    slave._pin("master", 100)  # what the handshake does
    assert not slave.check_start(payload, None)
    assert not slave.check_start(payload, wrong.start_attachment(payload))
    assert not slave.check_start(payload, older.start_attachment(payload))
    assert not slave.check_start(
        b"\xc1", Signer(KEY, SESSION).attachment(KEYS.start, 100, 7, b"\xc1")
    )
    assert slave.check_start(payload, good)
    assert not slave.check_start(payload, good)  # once
    assert slave.tally.report() == {
        "accepted": {"start": 1},
        "rejected": {
            "start": {"auth_missing": 1, "auth_bad_mac": 1, "auth_replay": 2, "undecodable": 1}
        },
    }


def test_without_keys_a_start_is_adopted_as_before_but_garbage_is_counted() -> None:
    _, slave = sites(direct=True, key=None)
    assert slave.check_start(encode(Start(NOW, 1_000_000, 10)), None)
    assert not slave.check_start(b"not msgpack \xc1", None)
    assert slave.tally.report()["rejected"] == {"start": {"undecodable": 1}}
    assert slave.check_grant(b"anything", None)  # the lockstep loop decides, as before


def test_grants_only_from_the_sessions_relay_for_this_site() -> None:
    _, slave = sites(direct=False)
    relay = RelayAuth(RELAY, KEYS, boot=300)
    grant = encode(Grant(0, 0, ()))
    assert slave.check_grant(grant, relay.grant_attachment("slave", 0, grant))
    assert not slave.check_grant(grant, relay.grant_attachment("slave", 0, grant))  # replay
    assert not slave.check_grant(grant, relay.grant_attachment("master", 1, grant))  # not ours
    assert not slave.check_grant(grant, None)
    forger = RelayAuth(derive_relay_key(OTHER), KEYS, boot=300)
    assert not slave.check_grant(grant, forger.grant_attachment("slave", 2, grant))
    assert slave.tally.report()["rejected"]["grant"] == {
        "auth_replay": 1,
        "auth_bad_mac": 2,
        "auth_missing": 1,
    }


def test_states_through_a_keyed_relay_carry_a_hop_tag_the_relay_checks() -> None:
    master, slave = sites(direct=False)
    relay = RelayAuth(RELAY, KEYS, boot=300)
    payload = b"a state"
    att = master.state_signer().attachment(KEYS.m2s_tx, 100, 0, payload)
    assert len(att) == HOP_ATTACHMENT_BYTES and att[:4] == MAGIC_HOP
    assert relay.check_state("m2s", payload, att)
    assert not relay.check_state("m2s", payload, att)  # a replay
    verify = slave.state_verify(KEYS.m2s_rx)
    assert verify(payload, att) == (100, 0)
    # the relay can make a hop tag but not the session-key tag: its forgery never verifies
    forged = Signer(RELAY, SESSION, RELAY).attachment(KEYS.m2s_tx, 100, 1, b"forged")
    with pytest.raises(AuthError, match="tag mismatch"):
        verify(b"forged", forged)
    # a flipped bit in the hop tag is caught by the site too
    flipped = bytearray(master.state_signer().attachment(KEYS.m2s_tx, 100, 2, payload))
    flipped[-1] ^= 1
    with pytest.raises(AuthError) as info:
        verify(payload, bytes(flipped))
    assert info.value.reason == "auth_bad_mac"
    stranger = Signer(OTHER, SESSION, derive_relay_key(OTHER))
    assert not relay.check_state("m2s", payload, stranger.attachment(KEYS.m2s_tx, 100, 3, payload))
    assert not relay.check_state("s2m", payload, None)
    assert relay.tally.report()["rejected"] == {
        "m2s": {"auth_replay": 1, "auth_bad_mac": 1},
        "s2m": {"auth_missing": 1},
    }


# --- queries ----------------------------------------------------------------------------


def test_queries_signed_fresh_once_and_replies_bound_to_the_request() -> None:
    relay = RelayAuth(RELAY, KEYS, boot=300)
    op = OperatorAuth(RELAY, SESSION)
    key, body = KEYS.netem_config, b'{"m2s": "loss 100%"}'
    att, ids = op.request(key, body)
    now = ids[0]
    assert relay.check_query("netem/config", key, body, att, now) == ids
    reply = b'{"m2s": "loss random 100%"}'
    signed = relay.reply_attachment(key, ids, reply)
    assert op.reply_ok(key, ids, reply, signed)
    assert not op.reply_ok(key, (ids[0], ids[1] + 1), reply, signed)  # another request's
    assert not op.reply_ok(key, ids, b"{}", signed)
    assert not op.reply_ok(key, ids, reply, None)
    reasons = {}
    for name, (payload, attachment, at) in {
        "replayed": (body, att, now),
        "unsigned": (body, None, now),
        "other key": (body, OperatorAuth(OTHER, SESSION).request(key, body)[0], now),
        "tampered": (b'{"m2s": "delay 900ms"}', att, now),
        "too old": (body, op.request(key, body)[0], now + 31 * 10**9),
    }.items():
        with pytest.raises(AuthError) as info:
            relay.check_query("netem/config", key, payload, attachment, at)
        reasons[name] = info.value.reason
        assert "refused" in str(info.value)
    assert reasons == {
        "replayed": "auth_replay",
        "unsigned": "auth_missing",
        "other key": "auth_bad_mac",
        "tampered": "auth_bad_mac",
        "too old": "auth_replay",
    }
    rejected = relay.tally.report()["rejected"]["netem/config"]
    assert sum(rejected.values()) == 5


def test_a_relay_without_keys_refuses_signed_queries_and_serves_the_rest() -> None:
    relay = RelayAuth(None, KEYS, boot=1)
    assert relay.check_query("netem/stats", KEYS.netem_stats, b"", None, NOW) is None
    att, _ = OperatorAuth(RELAY, SESSION).request(KEYS.netem_stats, b"")
    with pytest.raises(AuthError, match="holds no key"):
        relay.check_query("netem/stats", KEYS.netem_stats, b"", att, NOW)


# --- nothing on the wire makes a check raise anything but a counted reason ---------------

blobs = st.one_of(st.none(), st.binary(max_size=120))


@settings(max_examples=500, deadline=None)
@given(
    channel=st.sampled_from(["start", "grant", "hello", "state", "query"]),
    payload=st.binary(max_size=300),
    attachment=blobs,
    flip=st.integers(0, 84 * 8 - 1),
)
def test_every_control_message_is_counted_never_raised(
    channel: str, payload: bytes, attachment: bytes | None, flip: int
) -> None:
    master, slave = sites(direct=False)
    relay = RelayAuth(RELAY, KEYS, boot=300)
    if attachment is not None and len(attachment) == 0:
        # a genuine signature with one bit flipped: still rejected (the relay does not see
        # the session-key tag, bytes 20-51, so the flip is elsewhere for it)
        att = bytearray(master.state_signer().attachment(KEYS.m2s_tx, 100, 5, payload))
        i = flip // 8
        if channel == "state" and 20 <= i < 52:
            i += 32
        att[i] ^= 1 << (flip % 8)
        attachment = bytes(att)
    if channel == "start":
        assert not slave.check_start(payload, attachment)
        tally = slave.tally
    elif channel == "grant":
        assert not slave.check_grant(payload, attachment)
        tally = slave.tally
    elif channel == "hello":
        slave.handshake.offer(KEYS.hello("master"), payload, attachment)
        tally = slave.tally
    elif channel == "state":
        assert not relay.check_state("m2s", payload, attachment)
        tally = relay.tally
    else:
        with pytest.raises(AuthError):
            relay.check_query("netem/config", KEYS.netem_config, payload, attachment, NOW)
        tally = relay.tally
    report = tally.report()
    assert sum(sum(c.values()) for c in report["rejected"].values()) == 1
    assert report["accepted"] == {}
