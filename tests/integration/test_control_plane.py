"""The control plane under attack and misconfiguration, over real Zenoh and real processes:
a peer without keys against a keyed session (netem reconfiguration, forged starts, grants,
hellos and states), keys that do not match (refused before tick 0), a corrupting relay, a
master whose certificate our CA did not sign, and a fuzz of the control records."""

from __future__ import annotations

import json
import random
import secrets
import signal
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.protocol import Grant, Hello, Keys, MasterState, Start, encode
from telerehab_runtime.auth import (
    MAGIC,
    Signer,
    derive_relay_key,
    read_key_file,
    write_key_pair,
)
from telerehab_runtime.control_auth import RelayAuth, SiteAuth
from telerehab_runtime.security import (
    AclSubject,
    acl_settings,
    generate_ca,
    generate_leaf,
    tls_settings,
)
from telerehab_runtime.session import Member
from telerehab_runtime.tracefile import read_trace
from telerehab_runtime.transport import ZenohOptions, open_session, wait_matching
from tests.host_probe import host_assert
from tests.strategies import MUTANTS, anything, mutate
from tests.support import (
    Processes,
    assert_same_as_inproc,
    common_args,
    free_port,
    procs_output,
)

# multiprocess runs of a few seconds each
pytestmark = [pytest.mark.integration, pytest.mark.slow]


def make_keys(tmp: Path, name: str = "") -> tuple[str, str]:
    session, relay = str(tmp / f"{name}session.key"), str(tmp / f"{name}relay.key")
    write_key_pair(session, relay)
    return session, relay


def site_json(tmp: Path, role: str) -> dict[str, Any]:
    return json.loads((tmp / role / f"{role}.json").read_text())


class Rogue:
    """A Zenoh peer of the session's network that holds no key: it counts what it sends."""

    def __init__(self, endpoint: str, session: str) -> None:
        self.keys = Keys(session)
        self.session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        self.sent: Counter[str] = Counter()
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.status: dict[str, int] = {}
        self.session.declare_subscriber(self.keys.status("*"), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        s = msgpack.unpackb(sample.payload.to_bytes())
        self.status[s["role"]] = s["tick"]

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            wait_matching([pub], 20, f"rogue on {key}")
            self._pubs[key] = pub
        if attachment is None:
            pub.put(payload)
        else:
            pub.put(payload, attachment=attachment)
        self.sent[key] += 1

    def reconfigure(self, request: dict[str, str]) -> list[str]:
        """`get netem/config` with a change: what came back (ok payloads or error texts)."""
        self.sent["netem/config"] += 1
        replies = self.session.get(self.keys.netem_config, payload=json.dumps(request), timeout=5.0)
        return [
            (r.ok or r.err).payload.to_bytes().decode() for r in replies
        ]  # fmt: skip

    def hello(self, role: str) -> bytes:
        return encode(Hello(role, time.time_ns(), secrets.token_bytes(16), {}, False, False, {}))

    def close(self) -> None:
        self.session.close()


@pytest.mark.parametrize("clock", [pytest.param("realtime", marks=pytest.mark.host_timing),
                                   "lockstep"])  # fmt: skip
def test_a_peer_without_keys_changes_nothing(procs: Processes, tmp_path: Path, clock: str) -> None:
    """The issue's rogue against keyed processes: every forged message is counted per
    reason, none is applied: the relay keeps its settings, the slave runs in RUN, and in
    lockstep the traces are the in-process ones bit for bit."""
    session = f"rogue-{clock}"
    session_key, relay_key = make_keys(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    duration = "3" if clock == "realtime" else "4"
    relay = procs.start("netem", "netem", "-l", endpoint, "--key-file", relay_key,
                        "--duration", duration,
                        *common_args(session, tmp_path, "netem", clock))  # fmt: skip
    relay.wait_ready()
    rogue = Rogue(endpoint, session)
    try:
        # started before the sites, as in the issue: refused, nothing changes
        replies = rogue.reconfigure({"m2s": "loss 100%", "s2m": "delay 900ms"})
        assert len(replies) == 1 and "requires authentication" in replies[0], replies
        sites = {
            role: procs.start(
                role,
                f"{role}_site",
                "-e",
                endpoint,
                "--key-file",
                session_key,
                "--duration",
                duration,
                *common_args(session, tmp_path, role, clock),
            )
            for role in ("master", "slave")
        }
        for p in sites.values():
            p.wait_ready()
        keys = rogue.keys
        forged_state = encode(MasterState(5, 1, 0.005, time.time_ns(), *[(0.5, 0.5)] * 6))
        later = time.time_ns() + 1_500_000_000  # a forged start 1.5 s late would hold the arm
        rounds = 0
        stop_at = 300 if clock == "realtime" else 1000
        deadline = time.monotonic() + 60
        # from the sites' readiness (through their handshake) into the run
        while rogue.status.get("slave", -1) < stop_at:
            assert time.monotonic() < deadline, f"the run never reached tick {stop_at}"
            rogue.put(keys.hello("master"), rogue.hello("master"))
            rogue.put(keys.hello("slave"), rogue.hello("slave"))
            rogue.put(keys.m2s_tx, forged_state)
            if clock == "realtime":
                rogue.put(keys.start, encode(Start(later, 1_000_000, 3000)))
                rogue.put(keys.m2s_rx, forged_state)
            else:
                for role in ("master", "slave"):
                    rogue.put(keys.grant(role), encode(Grant(rounds, 0, ())))
            if rounds % 20 == 0:
                assert "requires authentication" in rogue.reconfigure({"m2s": "loss 100%"})[0]
            rounds += 1
            time.sleep(0.01)
        for name, p in {**sites, "netem": relay}.items():
            assert p.wait(90) == 0, procs_output(procs, name)
    finally:
        rogue.close()
    n = rounds
    netem = json.loads((tmp_path / "netem" / "netem.json").read_text())
    assert (netem["stats"]["m2s"]["netem"], netem["stats"]["s2m"]["netem"]) == ("", "")
    assert netem["events"] == []
    assert netem["auth"]["rejected"] == {
        "netem/config": {"auth_missing": rogue.sent["netem/config"]},
        "hello": {"auth_missing": 2 * n},
        "m2s": {"auth_missing": n},
    }
    slave, master = site_json(tmp_path, "slave"), site_json(tmp_path, "master")
    expected_slave = {"hello": {"auth_missing": n}}
    expected_master = {"hello": {"auth_missing": n}}
    if clock == "realtime":
        expected_slave["start"] = {"auth_missing": n}
        assert slave["inbox"]["rejected"] == {"auth_missing": n}
    else:
        expected_slave["grant"] = {"auth_missing": n}
        expected_master["grant"] = {"auth_missing": n}
        assert slave["inbox"]["rejected"] == {}
    assert slave["auth"]["rejected"] == expected_slave
    assert master["auth"]["rejected"] == expected_master
    ticks, total = slave["safety"]["ticks"], slave["ticks"]
    assert ticks["STOPPED"] == 0 and sum(ticks.values()) == total
    if clock == "lockstep":
        assert ticks["RUN"] == total  # exactly as without the rogue
        assert_same_as_inproc(tmp_path, [f"run.duration_s={duration}"])
        return
    assert slave["auth"]["accepted"]["start"] == 1
    # the slave ran on the master's tick 0, not the forged one 1.5 s later: each tick applies
    # the master's sample of about the same tick
    s = read_trace(tmp_path / "slave" / "slave")
    seq, k = s.column("master_seq").to_numpy(), np.arange(s.num_rows)
    lag = (k - seq)[seq >= 0]
    host_assert(
        len(lag) > 0.9 * total and abs(np.median(lag)) < 50,
        f"{len(lag)} of {total} ticks applied a sample, the median {np.median(lag)} ticks old",
    )
    misses = max(
        site_json(tmp_path, r)["timing"]["deadline_miss_rate"] for r in ("master", "slave")
    )
    if misses < 0.01:
        # a machine that kept 1 kHz: the run is as without the rogue. (On a shared 2-vCPU
        # VM whose loops miss their deadlines the slave holds by watchdog with or without a
        # rogue: measured with an idle one; the checks above do not depend on the load.)
        assert ticks["HOLD"] == 0 and ticks["RUN"] >= 0.98 * total, ticks


KEY_CASES = {
    # master --key-file, slave --key-file: what the master says, what the slave says
    "slave-only": ("", "s", "the slave authenticates its messages", "the master sends no auth"),
    "master-only": ("s", "", "the slave sends no authentication", "holds no key"),
    "other-keys": ("o", "s", "the slave's key differs", "the master's key differs"),
}


@pytest.mark.parametrize("case", list(KEY_CASES))
def test_keys_that_do_not_match_are_refused_before_tick_0(
    procs: Processes, tmp_path: Path, case: str
) -> None:
    master_key, slave_key, master_says, slave_says = KEY_CASES[case]
    files = {"s": make_keys(tmp_path)[0], "o": make_keys(tmp_path, "other-")[0]}
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def key_args(which: str) -> list[str]:
        return ["--key-file", files[which]] if which else []

    slave = procs.start("slave", "slave_site", "-l", endpoint, "--direct", *key_args(slave_key),
                        *common_args("k", tmp_path, "slave", "realtime"))  # fmt: skip
    slave.wait_ready()
    master = procs.start("master", "master_site", "-e", endpoint, "--direct",
                         *key_args(master_key),
                         *common_args("k", tmp_path, "master", "realtime"))  # fmt: skip
    master.wait_ready()
    started = time.monotonic()
    assert master.wait(30) == 2 and slave.wait(30) == 2
    assert time.monotonic() - started < 10  # the grace, not the 20 s peer timeout
    for proc, says in ((master, master_says), (slave, slave_says)):
        errors = [line for line in proc.lines if "error" in line]
        assert len(errors) == 1 and says in errors[0], proc.output
        assert "Traceback" not in proc.output
    assert not (tmp_path / "slave").exists() and not (tmp_path / "master").exists()


def test_a_relay_without_the_relay_key_is_refused_by_keyed_sites(
    procs: Processes, tmp_path: Path
) -> None:
    session_key, _ = make_keys(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    relay = procs.start("netem", "netem", "-l", endpoint,
                        *common_args("r", tmp_path, "netem"))  # fmt: skip
    relay.wait_ready()
    sites = [
        procs.start(
            role,
            f"{role}_site",
            "-e",
            endpoint,
            "--key-file",
            session_key,
            *common_args("r", tmp_path, role),
        )
        for role in ("master", "slave")
    ]
    for p in (*sites, relay):
        assert p.wait(40) == 2, p.output
    for p in sites:
        assert "error: the relay sends no authentication" in p.output, p.output
    assert "the master authenticates its messages" in relay.output or (
        "the slave authenticates its messages" in relay.output
    ), relay.output
    # and the relay never takes the session key
    bad = procs.start("netem2", "netem", "-l", f"tcp/127.0.0.1:{free_port()}",
                      "--key-file", session_key)  # fmt: skip
    assert bad.wait(30) == 2 and "relay must not" in bad.output, bad.output


def test_keyed_sites_through_a_corrupting_relay(procs: Processes, tmp_path: Path) -> None:
    """corrupt 5% both ways: every corrupted sample is rejected by the authentication (a
    bit in the tag, the payload or the ids is a bad MAC; one in the frame's length byte or
    the magic, a malformed attachment), every other one is accepted."""
    session_key, relay_key = make_keys(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    relay = procs.start("netem", "netem", "-l", endpoint, "--key-file", relay_key,
                        "--m2s", "corrupt 5%", "--s2m", "corrupt 5%", "--duration", "3",
                        *common_args("c", tmp_path, "netem"))  # fmt: skip
    relay.wait_ready()
    sites = {
        role: procs.start(
            role,
            f"{role}_site",
            "-e",
            endpoint,
            "--key-file",
            session_key,
            "--duration",
            "3",
            *common_args("c", tmp_path, role),
        )
        for role in ("master", "slave")
    }
    for name, p in {**sites, "netem": relay}.items():
        assert p.wait(90) == 0, procs_output(procs, name)
    stats = json.loads((tmp_path / "netem" / "netem.json").read_text())["stats"]
    for direction, receiver in (("m2s", "slave"), ("s2m", "master")):
        inbox = site_json(tmp_path, receiver)["inbox"]
        corrupted = stats[direction]["corrupted"]
        assert 100 < corrupted < 200  # 5 % of 3000
        rejected = inbox["rejected"]
        assert set(rejected) <= {"auth_bad_mac", "auth_malformed"}, rejected
        assert sum(rejected.values()) == corrupted
        assert rejected["auth_bad_mac"] >= 0.9 * corrupted
        assert inbox["accepted"] == inbox["arrived"] - corrupted == 3000 - corrupted
        print(direction, "corrupted", corrupted, "rejected", rejected)


def tls_config(path: Path, settings: dict[str, str]) -> str:
    """A Zenoh JSON5 config file holding these `path -> value` settings."""
    conf: dict[str, Any] = {}
    for key, value in settings.items():
        *parents, leaf = key.split("/")
        node = conf
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = json.loads(value)
    path.write_text(json.dumps(conf, indent=2))
    return str(path)


def test_mtls_sites_refuse_a_master_whose_certificate_the_ca_did_not_sign(
    procs: Processes, tmp_path: Path
) -> None:
    pki = str(tmp_path / "pki")
    ca, other_ca = generate_ca(pki, "telerehab test CA"), generate_ca(pki, "other CA")
    slave_cert = generate_leaf(pki, ca, "slave")
    therapist = generate_leaf(pki, ca, "therapist")
    foreign = generate_leaf(pki, other_ca, "therapist-foreign")
    # the patient's peer: mutual TLS, and the ACL that lets only CN=therapist drive it
    acl = acl_settings(
        "tls",
        AclSubject(cert_common_names=("therapist",)),
        liveliness_keys=("telerehab/tls/alive/**",),
    )
    slave_conf = tls_config(
        tmp_path / "slave.json5",
        {**tls_settings(ca.cert, slave_cert.cert, slave_cert.key, True), **acl},
    )
    session_key, _ = make_keys(tmp_path)
    endpoint = f"tls/localhost:{free_port()}"

    def start_pair(name: str, leaf: Any, out: Path) -> tuple[Any, Any]:
        master_conf = tls_config(
            tmp_path / f"{name}.json5", tls_settings(ca.cert, leaf.cert, leaf.key, True)
        )
        slave = procs.start(f"slave-{name}", "slave_site", "-l", endpoint, "--direct",
                            "--zenoh-config", slave_conf, "--key-file", session_key,
                            "--duration", "0.5", *common_args("tls", out, "slave"),
                            "--peer-timeout", "8")  # fmt: skip
        slave.wait_ready()
        master = procs.start(f"master-{name}", "master_site", "-e", endpoint, "--direct",
                             "--zenoh-config", master_conf, "--key-file", session_key,
                             "--duration", "0.5", *common_args("tls", out, "master"),
                             "--peer-timeout", "8")  # fmt: skip
        return slave, master

    slave, master = start_pair("foreign", foreign, tmp_path / "refused")
    assert master.wait(40) == 2, master.output
    assert "cannot open a Zenoh session" in master.output, master.output
    assert slave.wait(40) == 2, slave.output
    assert "no sign of" in slave.output and "alive/master" in slave.output, slave.output
    assert not (tmp_path / "refused" / "slave").exists()  # it never ran a tick
    # control: the same slave configuration runs with the therapist's CA-signed certificate
    slave, master = start_pair("therapist", therapist, tmp_path / "ok")
    assert master.wait(60) == 0, master.output
    assert slave.wait(60) == 0, slave.output
    assert site_json(tmp_path / "ok", "slave")["completed"]
    assert site_json(tmp_path / "ok", "slave")["auth"]["on"]


# --- a fuzz of the control records at a parked slave -------------------------------------


class FakeRelay:
    """A router the slave connects to, playing the session's relay (and, in a second
    session, its master) with the right keys: it never grants tick 0 until told to."""

    def __init__(self, endpoint: str, session: str, session_key: bytes) -> None:
        self.keys = keys = Keys(session)
        self.relay_key = derive_relay_key(session_key)
        self.router = open_session(ZenohOptions(mode="router", listen=(endpoint,)))
        self.boot = time.time_ns()
        self.auth = RelayAuth(self.relay_key, keys, boot=self.boot)
        self.member = Member(self.router, keys, "netem", self.auth.hello)
        self.slave_states: list[int] = []
        self.router.declare_subscriber(keys.s2m_tx, self._on_state)
        self.grant_pub = self.router.declare_publisher(
            keys.grant("slave"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.member.ready()
        self.master_session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        self.master_boot = time.time_ns()
        self.master_auth = SiteAuth(
            session_key, "master", "slave", keys, direct=False, boot=self.master_boot
        )
        self.master = Member(self.master_session, keys, "master", self.master_auth.hello)
        self.master_pub = self.master_session.declare_publisher(keys.m2s_tx)
        self.router.declare_subscriber(keys.m2s_tx, lambda _s: None)
        self.master.ready()

    def _on_state(self, sample: zenoh.Sample) -> None:
        self.slave_states.append(msgpack.unpackb(sample.payload.to_bytes())["seq"])

    def handshake(self) -> None:
        errors: list[BaseException] = []

        def master() -> None:
            try:
                self.master.wait_for(["slave", "netem"], [self.master_pub], 20)
            except BaseException as exc:  # reported below
                errors.append(exc)

        t = threading.Thread(target=master)
        t.start()
        self.member.wait_for(["master", "slave"], [self.grant_pub], 20)
        t.join(30)
        assert not errors, errors

    def grant(self, tick: int) -> None:
        payload = encode(Grant(tick, 0, ()))
        self.grant_pub.put(payload, attachment=self.auth.grant_attachment("slave", tick, payload))

    def close(self) -> None:
        self.master_session.close()
        self.router.close()


def flipped(data: bytes, bit: int) -> bytes:
    out = bytearray(data)
    out[(bit // 8) % len(out)] ^= 1 << (bit % 8)
    return bytes(out)


grants = st.builds(
    lambda tick, delivered, states: encode(Grant(tick, delivered, tuple(states))),
    st.integers(0, 2**40),
    st.integers(0, 2**40),
    st.lists(st.tuples(st.binary(max_size=64), st.none() | st.binary(max_size=84)), max_size=3),
)
hellos = st.builds(
    lambda role, boot, nonce, done: encode(Hello(role, boot, nonce, {}, done, True, {})),
    st.sampled_from(["master", "slave", "netem"]),
    st.integers(0, 2**63 - 1),
    st.binary(min_size=16, max_size=16),
    st.booleans(),
)
control_payloads = (
    grants
    | hellos
    | st.binary(max_size=600)
    | anything.map(lambda o: msgpack.packb(o, use_bin_type=True))
)
# how each message is "signed": every way but a genuine, fresh signature
SIGNINGS = ("none", "empty", "random", "trh1-random", "wrong-key", "old-boot", "flipped")


def test_fuzz_the_control_plane_of_a_parked_slave(procs: Processes, tmp_path: Path) -> None:
    """10 000 random, mutated and wrongly signed grants and hellos at a keyed lockstep slave
    waiting for its tick-0 grant: each one is counted by reason, none is applied (the slave
    stays at tick 0 until the genuine grant, then steps once)."""
    session_key_file, _ = make_keys(tmp_path)
    key = read_key_file(session_key_file)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fake = FakeRelay(endpoint, "fz", key)
    try:
        # it waits for its tick-0 grant up to --peer-timeout: longer than the fuzz takes
        args = common_args("fz", tmp_path, "slave")
        slave = procs.start("slave", "slave_site", "-e", endpoint, "--key-file", session_key_file,
                            *args, "--peer-timeout", "300")  # fmt: skip
        slave.wait_ready()
        fake.handshake()
        deadline = time.monotonic() + 20
        while not fake.slave_states:
            assert time.monotonic() < deadline, "the slave never published tick 0"
            time.sleep(0.01)
        keys = fake.keys
        pubs = {
            "grant": fake.grant_pub,
            "hello/master": fake.router.declare_publisher(
                keys.hello("master"), congestion_control=zenoh.CongestionControl.BLOCK
            ),
            "hello/netem": fake.router.declare_publisher(
                keys.hello("netem"), congestion_control=zenoh.CongestionControl.BLOCK
            ),
        }
        key_exprs = {
            "grant": keys.grant("slave"),
            "hello/master": keys.hello("master"),
            "hello/netem": keys.hello("netem"),
        }
        right = {
            "grant": Signer(fake.relay_key, "fz"),
            "hello/netem": Signer(fake.relay_key, "fz"),
            "hello/master": Signer(key, "fz", fake.relay_key),
        }
        boots = {"grant": fake.boot, "hello/netem": fake.boot, "hello/master": fake.master_boot}
        wrong = Signer(bytes(32), "fz", bytes(32))
        sent: Counter[str] = Counter()

        message = st.tuples(
            st.sampled_from(list(pubs)),
            control_payloads,
            st.sampled_from(SIGNINGS),
            st.binary(max_size=100),
            st.integers(0, 2**16),
        )

        # 40 messages to an example: 8 drawn, each sent as it is and then as MUTANTS mutants
        # of its payload, signed the same way (hypothesis costs ~5 ms per example and ~2.5 ms
        # per message drawn on a slow VM: 10 000 drawn took 28 s there)
        drawn = 8

        @settings(
            max_examples=10_000 // (drawn * (1 + MUTANTS)),
            deadline=None,
            suppress_health_check=list(HealthCheck),
            database=None,
        )
        @given(st.lists(message, min_size=drawn, max_size=drawn), st.integers(0, 2**32 - 1))
        def send_all(batch: list[tuple[str, bytes, str, bytes, int]], seed: int) -> None:
            rng = random.Random(seed)
            for channel, payload, signing, noise, n in batch:
                send(channel, payload, signing, noise, n)
                for k in range(1, MUTANTS + 1):
                    send(channel, mutate(payload, rng), signing, noise, n + k)

        def send(channel: str, payload: bytes, signing: str, noise: bytes, n: int) -> None:
            ke = key_exprs[channel]
            att: bytes | None = {
                "none": None,
                "empty": b"",
                "random": noise,
                "trh1-random": MAGIC + (noise * 48)[:48] if noise else MAGIC + bytes(48),
            }.get(signing)
            if signing == "wrong-key":
                att = wrong.attachment(ke, boots[channel], n, payload)
            elif signing == "old-boot":  # the right key, a boot before the pinned one
                att = right[channel].attachment(ke, boots[channel] - 1 - n, n, payload)
            elif signing == "flipped":  # the right key and a fresh boot, one bit flipped
                good = right[channel].attachment(ke, boots[channel], 10**6 + n, payload)
                att = flipped(good, n)
            if att:
                pubs[channel].put(payload, attachment=att)
            else:
                pubs[channel].put(payload)
            sent[channel] += 1

        send_all()
        fake.grant(0)  # after every fuzz message on the same session: processed in order
        deadline = time.monotonic() + 30
        while max(fake.slave_states) < 1:
            assert time.monotonic() < deadline, "the genuine grant was never applied"
            time.sleep(0.01)
        slave.signal(signal.SIGTERM)
        assert slave.wait(30) == 0, slave.output
    finally:
        fake.close()
    total = sum(sent.values())
    assert total >= 10_000
    auth = site_json(tmp_path, "slave")["auth"]
    rejected = auth["rejected"]
    counted = sum(sum(reasons.values()) for reasons in rejected.values())
    assert counted == total, (rejected, sent)
    assert auth["accepted"]["grant"] == 1  # only the genuine one
    assert set(rejected["grant"]) >= {"auth_missing", "auth_malformed", "auth_bad_mac"}
    assert "auth_replay" in rejected["grant"] and "auth_replay" in rejected["hello"]
    # tick 0 until the genuine grant, then tick 1: nothing forged moved it
    assert fake.slave_states[:2] == [0, 1]
    trace = read_trace(tmp_path / "slave" / "slave")
    assert np.all(np.isfinite(trace.column("xs_x_m").to_numpy()))


def netem_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    from telerehab.cli import main

    code = main(["netem", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_netem_set_and_stats_need_the_relay_key(
    procs: Processes, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    session_key, relay_key = make_keys(tmp_path)
    other_key, _ = make_keys(tmp_path, "other-")
    live, frozen = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    relays = [
        procs.start("netem-live", "netem", "-l", live, "--key-file", relay_key, "--m2s",
                    "delay 5ms", *common_args("op", tmp_path / "live", "netem", "realtime"),
                    "--peer-timeout", "120"),
        procs.start("netem-frozen", "netem", "-l", frozen, "--key-file", relay_key,
                    "--no-live-config", "--m2s", "delay 5ms",
                    *common_args("op", tmp_path / "frozen", "netem", "realtime"),
                    "--peer-timeout", "120"),
    ]  # fmt: skip
    for relay in relays:
        relay.wait_ready()
    assert "live_config=off" in relays[1].output and "auth=on" in relays[1].output
    where = ["--session", "op", "-e", live]
    # an impostor answers stats too: a keyed command ignores its unsigned reply
    impostor = open_session(ZenohOptions(mode="client", connect=(live,)))
    impostor.declare_queryable(
        Keys("op").netem_stats,
        lambda q: q.reply(q.key_expr, json.dumps({"m2s": {"netem": "fake"}})),
    )
    try:
        code, _, err = netem_cli(capsys, "set", *where, "--m2s", "loss 100%")
        assert code == 2 and "requires authentication" in err, err
        code, _, err = netem_cli(capsys, "set", *where, "--m2s", "loss 100%", "--key-file",
                                 other_key)  # fmt: skip
        assert code == 2 and "signed with another key" in err, err
        code, _, err = netem_cli(capsys, "stats", *where, "--json")
        assert code == 2 and "requires authentication" in err, err
        for key in (relay_key, session_key):  # the relay key, or the session key it comes from
            code, out, err = netem_cli(capsys, "set", *where, "--m2s", "delay 7ms",
                                       "--key-file", key)  # fmt: skip
            assert code == 0 and json.loads(out)["m2s"] == "delay 7ms", err
            code, out, err = netem_cli(capsys, "stats", *where, "--json", "--key-file", key)
            assert code == 0 and json.loads(out)["m2s"]["netem"] == "delay 7ms", err
        code, _, err = netem_cli(capsys, "set", *where, "--m2s", "delay fast",
                                 "--key-file", relay_key)  # fmt: skip
        assert code == 2 and "fast" in err  # the relay's signed refusal, with the reason
        # started with --no-live-config: no change, even with the key; stats still served
        frozen_where = ["--session", "op", "-e", frozen, "--key-file", relay_key]
        code, _, err = netem_cli(capsys, "set", *frozen_where, "--m2s", "loss 100%")
        assert code == 2 and "--no-live-config" in err, err
        code, out, _ = netem_cli(capsys, "stats", *frozen_where, "--json")
        frozen_stats = json.loads(out)
        assert code == 0 and frozen_stats["m2s"]["netem"] == "delay 5ms"
        code, out, _ = netem_cli(capsys, "stats", *where, "--json", "--key-file", relay_key)
        live_stats = json.loads(out)
    finally:
        impostor.close()
    # every refused query counted by reason (the stats carry the relay's auth counters)
    assert live_stats["auth"]["rejected"] == {
        "netem/config": {"auth_missing": 1, "auth_bad_mac": 1},
        "netem/stats": {"auth_missing": 1},
    }
    assert frozen_stats["auth"]["rejected"] == {"netem/config": {"live_config_off": 1}}
    assert frozen_stats["auth"]["live_config"] is False
