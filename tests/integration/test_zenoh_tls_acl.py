"""Zenoh TLS, mutual TLS and access control between in-process peers on loopback."""

from __future__ import annotations

import json
import queue
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from common.errors import AuthError, ConfigError
from telerehab_runtime.auth import Signer, Verifier
from telerehab_runtime.security import (
    AclSubject,
    CertFiles,
    acl_settings,
    apply_settings,
    generate_ca,
    generate_leaf,
    tls_settings,
)
from telerehab_runtime.transport import SHARED_MEMORY
from tests.support import free_port

# multiprocess runs of a few seconds each
pytestmark = [pytest.mark.integration, pytest.mark.slow]

SESSION = "sec"
CMD_TX = f"telerehab/{SESSION}/m2s/tx"
CMD_ALL = f"telerehab/{SESSION}/m2s/**"
STATE_TX = f"telerehab/{SESSION}/s2m/tx"
STATE_ALL = f"telerehab/{SESSION}/s2m/**"
ALIVE = f"telerehab/{SESSION}/alive/**"

MATCH_TIMEOUT_S = 2.0  # a good link matches in ~10 ms on loopback
# A refused peer has already retried for ~0.5 s inside zenoh.open() (scouting delay); a
# TLS handshake on loopback takes a few ms, so these bounds are generous.
REFUSED_WAIT_S = 0.5  # how long a refused peer is given to (wrongly) get matched
QUIET_S = 0.4  # how long to listen for samples that must not arrive


@dataclass(frozen=True, slots=True)
class Pki:
    ca: CertFiles
    other_ca: CertFiles
    slave: CertFiles  # CN "slave", SAN localhost/127.0.0.1
    therapist: CertFiles  # CN "therapist": the authorised master
    rogue: CertFiles  # CN "rogue": same CA, not authorised
    foreign: CertFiles  # signed by other_ca
    wrong_host: CertFiles  # server cert for another host name only


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    d = str(tmp_path_factory.mktemp("pki"))
    ca = generate_ca(d, "telerehab test CA")
    other_ca = generate_ca(d, "other CA")
    return Pki(
        ca=ca,
        other_ca=other_ca,
        slave=generate_leaf(d, ca, "slave"),
        therapist=generate_leaf(d, ca, "therapist"),
        rogue=generate_leaf(d, ca, "rogue"),
        foreign=generate_leaf(d, other_ca, "therapist-foreign"),
        wrong_host=generate_leaf(d, ca, "elsewhere", ("elsewhere.example",), ()),
    )


def peer_config(
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    extra: Mapping[str, str] | None = None,
) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # as in our processes (a session with it on leaves segments in /dev/shm behind)
    conf.insert_json5(SHARED_MEMORY, "false")
    return apply_settings(conf, extra or {})


class Inbox:
    """A callback subscriber feeding a thread-safe queue."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.q: queue.Queue[zenoh.Sample] = queue.Queue()
        self.sub = session.declare_subscriber(key_expr, self.q.put)

    def get(self, timeout_s: float) -> zenoh.Sample | None:
        try:
            return self.q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def collect(self, duration_s: float, stop_after: int | None = None) -> list[bytes]:
        """Everything that arrives within `duration_s` (or the first `stop_after` samples)."""
        out: list[bytes] = []
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0 and len(out) != stop_after:
            sample = self.get(left)
            if sample is not None:
                out.append(sample.payload.to_bytes())
        return out


def wait_matching(pub: zenoh.Publisher, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pub.matching_status.matching:
            return True
        time.sleep(0.005)
    return bool(pub.matching_status.matching)


def wait_peers(session: zenoh.Session, timeout_s: float) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if peers := session.info.peers_zid():
            return [str(z) for z in peers]
        time.sleep(0.01)
    return [str(z) for z in session.info.peers_zid()]


@contextmanager
def opened(conf: zenoh.Config) -> Iterator[zenoh.Session]:
    session = zenoh.open(conf)
    try:
        yield session
    finally:
        session.close()


def assert_delivers(pub_session: zenoh.Session, inbox: Inbox, payload: bytes) -> None:
    pub = pub_session.declare_publisher(CMD_TX)
    assert wait_matching(pub, MATCH_TIMEOUT_S), "authorised link never matched"
    pub.put(payload)
    sample = inbox.get(MATCH_TIMEOUT_S)
    assert sample is not None and sample.payload.to_bytes() == payload


def assert_refused(listener: zenoh.Session, client: zenoh.Session, inbox: Inbox) -> None:
    """No transport between the two, and a put from `client` never arrives."""
    pub = client.declare_publisher(CMD_TX)
    assert not wait_matching(pub, REFUSED_WAIT_S)
    pub.put(b"must not arrive")
    assert inbox.collect(QUIET_S) == []
    assert client.info.peers_zid() == [] and listener.info.peers_zid() == []


# --- a) TLS, server authentication ------------------------------------------------------


def test_tls_client_trusting_the_ca_delivers(pki: Pki) -> None:
    ep = f"tls/localhost:{free_port()}"
    with opened(
        peer_config((ep,), (), tls_settings(pki.ca.cert, pki.slave.cert, pki.slave.key))
    ) as sub_s:
        inbox = Inbox(sub_s, CMD_ALL)
        with opened(peer_config((), (ep,), tls_settings(pki.ca.cert))) as pub_s:
            assert_delivers(pub_s, inbox, b"over tls")


def test_tls_client_with_another_ca_cannot_connect(pki: Pki) -> None:
    ep = f"tls/localhost:{free_port()}"
    with opened(
        peer_config((ep,), (), tls_settings(pki.ca.cert, pki.slave.cert, pki.slave.key))
    ) as sub_s:
        inbox = Inbox(sub_s, CMD_ALL)
        with opened(peer_config((), (ep,), tls_settings(pki.other_ca.cert))) as bad:
            assert_refused(sub_s, bad, inbox)
        # Control: the same listener accepts a client that trusts the right CA.
        with opened(peer_config((), (ep,), tls_settings(pki.ca.cert))) as good:
            assert_delivers(good, inbox, b"control")


def test_tls_server_name_is_verified(pki: Pki) -> None:
    # The listener's cert is valid (same CA) but for elsewhere.example, not localhost.
    ep = f"tls/localhost:{free_port()}"
    server = tls_settings(pki.ca.cert, pki.wrong_host.cert, pki.wrong_host.key)
    with opened(peer_config((ep,), (), server)) as sub_s:
        inbox = Inbox(sub_s, CMD_ALL)
        with opened(peer_config((), (ep,), tls_settings(pki.ca.cert))) as client:
            assert_refused(sub_s, client, inbox)


def test_tls_only_refuses_plaintext(pki: Pki) -> None:
    port = free_port()
    plain_listener = peer_config(
        (f"tcp/127.0.0.1:{port}",), (), tls_settings(pki.ca.cert, pki.slave.cert, pki.slave.key)
    )
    with pytest.raises(zenoh.ZError, match=r"(?i)unsupported protocol"), opened(plain_listener):
        pass
    ep_port = free_port()
    server = tls_settings(pki.ca.cert, pki.slave.cert, pki.slave.key)
    with opened(peer_config((f"tls/localhost:{ep_port}",), (), server)) as sub_s:
        inbox = Inbox(sub_s, CMD_ALL)
        with opened(peer_config((), (f"tcp/127.0.0.1:{ep_port}",))) as plain:
            assert_refused(sub_s, plain, inbox)


def test_tls_settings_validation(pki: Pki, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.pem"):
        tls_settings(str(tmp_path / "nope.pem"))
    with pytest.raises(ConfigError, match="mutual"):
        tls_settings(pki.ca.cert, mutual=True)
    with pytest.raises(ConfigError, match="both"):
        tls_settings(pki.ca.cert, pki.slave.cert, None)


# --- b) mutual TLS ----------------------------------------------------------------------


def mtls_listener(pki: Pki, ep: str, extra: Mapping[str, str] | None = None) -> zenoh.Config:
    settings = tls_settings(pki.ca.cert, pki.slave.cert, pki.slave.key, mutual=True)
    return peer_config((ep,), (), {**settings, **(extra or {})})


def test_mtls_client_with_a_ca_signed_cert_connects(pki: Pki) -> None:
    ep = f"tls/localhost:{free_port()}"
    with opened(mtls_listener(pki, ep)) as sub_s:
        inbox = Inbox(sub_s, CMD_ALL)
        client = tls_settings(pki.ca.cert, pki.therapist.cert, pki.therapist.key, mutual=True)
        with opened(peer_config((), (ep,), client)) as pub_s:
            assert_delivers(pub_s, inbox, b"over mtls")


@pytest.mark.parametrize(
    "client_kind",
    ["no-cert", "cert-but-mtls-off", "cert-from-other-ca"],
)
def test_mtls_client_without_an_acceptable_cert_is_refused(pki: Pki, client_kind: str) -> None:
    client = {
        "no-cert": lambda: tls_settings(pki.ca.cert),
        # zenoh 1.10 only presents connect_certificate when enable_mtls is true locally.
        "cert-but-mtls-off": lambda: tls_settings(
            pki.ca.cert, pki.therapist.cert, pki.therapist.key, mutual=False
        ),
        "cert-from-other-ca": lambda: tls_settings(
            pki.ca.cert, pki.foreign.cert, pki.foreign.key, mutual=True
        ),
    }[client_kind]()
    ep = f"tls/localhost:{free_port()}"
    with opened(mtls_listener(pki, ep)) as sub_s:
        inbox = Inbox(sub_s, CMD_ALL)
        with opened(peer_config((), (ep,), client)) as bad:
            assert_refused(sub_s, bad, inbox)


# --- c) access control on the slave -----------------------------------------------------


def _run_master_against_slave(
    slave: zenoh.Session, master: zenoh.Session, name: str
) -> tuple[bool, list[bytes], bool, bool]:
    """(master matched the slave's command subscriber, commands the slave got,
    state reached the master, the master's liveliness token was seen by the slave)."""
    inbox = Inbox(slave, CMD_ALL)
    state_pub = slave.declare_publisher(STATE_TX)
    feedback = Inbox(master, STATE_ALL)
    token = master.liveliness().declare_token(f"telerehab/{SESSION}/alive/{name}")
    try:
        cmd_pub = master.declare_publisher(CMD_TX)
        matched = wait_matching(cmd_pub, MATCH_TIMEOUT_S)
        sent = [f"{name}-{i}".encode() for i in range(5)]
        for payload in sent:
            cmd_pub.put(payload)
        got = inbox.collect(QUIET_S if name == "rogue" else MATCH_TIMEOUT_S, len(sent))
        state_ok = wait_matching(state_pub, QUIET_S)
        state_pub.put(b"state")
        state_seen = feedback.get(QUIET_S) is not None
        replies = slave.liveliness().get(ALIVE, timeout=QUIET_S)
        alive = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        return matched, got, state_ok and state_seen, any(a.endswith(name) for a in alive)
    finally:
        token.undeclare()
        inbox.sub.undeclare()
        feedback.sub.undeclare()
        state_pub.undeclare()


@pytest.mark.parametrize("slave_listens", [True, False], ids=["slave-listens", "slave-dials"])
def test_acl_by_cert_cn_only_the_therapist_drives_the_arm(pki: Pki, slave_listens: bool) -> None:
    acl = acl_settings(
        SESSION,
        AclSubject(cert_common_names=("therapist",)),
        announce_to_anyone=True,  # the rogue sees the subscriber, so its puts are really sent
        liveliness_keys=(ALIVE,),
    )
    slave_tls = tls_settings(pki.ca.cert, pki.slave.cert, pki.slave.key, mutual=True)
    for name, leaf in (("therapist", pki.therapist), ("rogue", pki.rogue)):
        ep = f"tls/localhost:{free_port()}"
        master_tls = tls_settings(pki.ca.cert, leaf.cert, leaf.key, mutual=True)
        if slave_listens:
            slave_conf = peer_config((ep,), (), {**slave_tls, **acl})
            master_conf = peer_config((), (ep,), master_tls)
            first, second = slave_conf, master_conf
        else:
            slave_conf = peer_config((), (ep,), {**slave_tls, **acl})
            master_conf = peer_config((ep,), (), master_tls)
            first, second = master_conf, slave_conf
        with opened(first) as a, opened(second) as b:
            slave, master = (a, b) if slave_listens else (b, a)
            assert wait_peers(slave, MATCH_TIMEOUT_S), f"{name}: TLS link not up"
            matched, got, state_ok, alive = _run_master_against_slave(slave, master, name)
        assert matched, f"{name}: never saw the slave's command subscriber"
        if name == "therapist":
            assert got == [f"therapist-{i}".encode() for i in range(5)]
            assert state_ok and alive
        else:
            assert got == [], "a rogue peer's commands reached the slave"
            assert not state_ok, "the rogue received the patient's state"
            assert not alive, "the rogue's liveliness token was accepted"


def test_acl_default_does_not_announce_commands_to_a_rogue(pki: Pki) -> None:
    acl = acl_settings(SESSION, AclSubject(cert_common_names=("therapist",)))
    ep = f"tls/localhost:{free_port()}"
    slave_tls = tls_settings(pki.ca.cert, pki.slave.cert, pki.slave.key, mutual=True)
    rogue_tls = tls_settings(pki.ca.cert, pki.rogue.cert, pki.rogue.key, mutual=True)
    with opened(peer_config((ep,), (), {**slave_tls, **acl})) as slave:
        inbox = Inbox(slave, CMD_ALL)
        with opened(peer_config((), (ep,), rogue_tls)) as rogue:
            assert wait_peers(slave, MATCH_TIMEOUT_S)  # TLS is fine: same CA
            pub = rogue.declare_publisher(CMD_TX)
            assert not wait_matching(pub, QUIET_S)
            pub.put(b"blind put")
            assert inbox.collect(QUIET_S) == []


@pytest.mark.parametrize("subject_kind", ["usernames", "zids"])
def test_acl_other_subjects_over_tcp(tmp_path: Path, subject_kind: str) -> None:
    """usernames (zenoh user/password auth) and zids (NOT authenticated) also work in 1.10."""
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("therapist:pw-therapist\nrogue:pw-rogue\n")
    if subject_kind == "usernames":
        subject = AclSubject(usernames=("therapist",))
        slave_extra = {"transport/auth/usrpwd/dictionary_file": json.dumps(str(dictionary))}

        def master_extra(name: str) -> dict[str, str]:
            return {
                "transport/auth/usrpwd/user": json.dumps(name),
                "transport/auth/usrpwd/password": json.dumps(f"pw-{name}"),
            }
    else:
        subject = AclSubject(zids=("a1b2c3d4",))
        slave_extra = {}

        def master_extra(name: str) -> dict[str, str]:
            return {"id": json.dumps("a1b2c3d4" if name == "therapist" else "e5f6a7b8")}

    acl = acl_settings(SESSION, subject, announce_to_anyone=True)
    for name in ("therapist", "rogue"):
        ep = f"tcp/127.0.0.1:{free_port()}"
        with (
            opened(peer_config((ep,), (), {**slave_extra, **acl})) as slave,
            opened(peer_config((), (ep,), master_extra(name))) as master,
        ):
            inbox = Inbox(slave, CMD_ALL)
            pub = master.declare_publisher(CMD_TX)
            assert wait_matching(pub, MATCH_TIMEOUT_S), f"{name}: not connected"
            pub.put(name.encode())
            got = inbox.collect(QUIET_S)
        assert got == ([b"therapist"] if name == "therapist" else [])


def test_acl_subject_validation() -> None:
    with pytest.raises(ConfigError, match="at least one"):
        AclSubject()
    with pytest.raises(ConfigError, match="cert_common_names"):
        AclSubject(cert_common_names="therapist")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="cert_common_names"):
        AclSubject(cert_common_names=("",))


# --- end-to-end MAC on top of the secured transport -------------------------------------


def test_hmac_attachment_survives_zenoh_and_a_rogue_key_is_rejected(pki: Pki) -> None:
    key, rogue_key = bytes(range(32)), bytes(32)
    ep = f"tls/localhost:{free_port()}"
    with opened(mtls_listener(pki, ep)) as slave:
        inbox = Inbox(slave, CMD_ALL)
        client = tls_settings(pki.ca.cert, pki.therapist.cert, pki.therapist.key, mutual=True)
        with opened(peer_config((), (ep,), client)) as master:
            pub = master.declare_publisher(CMD_TX)
            assert wait_matching(pub, MATCH_TIMEOUT_S)
            for seq, k in ((0, key), (1, rogue_key), (0, key)):
                payload = f"cmd {seq}".encode()
                pub.put(payload, attachment=Signer(k, SESSION).attachment(CMD_TX, 7, seq, payload))
            verifier = Verifier(key, SESSION)
            outcomes: list[str] = []
            for _ in range(3):
                sample = inbox.get(MATCH_TIMEOUT_S)
                assert sample is not None
                att = sample.attachment.to_bytes() if sample.attachment is not None else None
                try:
                    verifier.verify(str(sample.key_expr), sample.payload.to_bytes(), att)
                    outcomes.append("ok")
                except AuthError as e:
                    outcomes.append(e.reason)
    assert outcomes == ["ok", "auth_bad_mac", "auth_replay"]
