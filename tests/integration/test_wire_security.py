"""Bad input and rogue publishers against a running slave process, over real Zenoh.

A test process plays the master: it declares the master's liveliness token, answers the
start handshake (with the session key when the slave has one), announces the start, and
publishes on the master's key (`--direct`, so nothing sits in between)."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings

from common.protocol import Keys, MasterState, Start, encode
from telerehab_runtime.auth import Signer, generate_key, read_key_file, write_key_file
from telerehab_runtime.control_auth import SiteAuth
from telerehab_runtime.session import Member
from telerehab_runtime.tracefile import read_trace
from telerehab_runtime.transport import ZenohOptions, open_session
from tests.strategies import MUTANTS, mutated_batches, payloads
from tests.support import Process, Processes, common_args, free_port

# multiprocess runs of a few seconds each
pytestmark = [pytest.mark.integration, pytest.mark.slow]


class FakeMaster:
    """A Zenoh session that looks like a master to the slave (holding `key` for the start
    handshake and the start announcement; what it publishes as state is up to the test)."""

    def __init__(self, endpoint: str, session: str, key: bytes | None = None) -> None:
        self.keys = Keys(session)
        self.session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        self.auth = SiteAuth(key, "master", "slave", self.keys, direct=True, boot=time.time_ns())
        self.member = Member(self.session, self.keys, "master", self.auth.hello)
        self.pub = self.session.declare_publisher(
            self.keys.m2s_tx, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.start_pub = self.session.declare_publisher(self.keys.start)
        # the slave waits for someone to hear its state before it starts
        self.feedback = self.session.declare_subscriber(self.keys.s2m_tx, lambda _s: None)
        self.member.ready()  # the hello link and the liveliness token
        self.sent = 0
        # the slave's newest status message (it counts what it received, about 10 Hz)
        self.status: dict = {}
        self.status_sub = self.session.declare_subscriber(
            self.keys.status("slave"),
            lambda s: self.status.update(msgpack.unpackb(s.payload.to_bytes())),
        )

    def wait_counted(self, timeout_s: float = 20.0) -> None:
        """Until the slave's status counts every payload sent (accepted or rejected)."""
        deadline = time.monotonic() + timeout_s
        while self.status.get("received", 0) + self.status.get("rejected", 0) < self.sent:
            assert time.monotonic() < deadline, f"slave counted {self.status} of {self.sent}"
            time.sleep(0.01)

    def start(self) -> None:
        self.member.wait_for(["slave"], [self.pub, self.start_pub], 20)  # and the handshake
        payload = encode(Start(time.time_ns() + 100_000_000, 1_000_000, 60_000))
        att = self.auth.start_attachment(payload)
        self.start_pub.put(payload, **({} if att is None else {"attachment": att}))

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        if attachment is None:
            self.pub.put(payload)
        else:
            self.pub.put(payload, attachment=attachment)
        self.sent += 1

    def close(self) -> None:
        self.session.close()


def start_slave(procs: Processes, tmp: Path, session: str, endpoint: str, *extra: str) -> Process:
    slave = procs.start("slave", "slave_site", "-l", endpoint, "--direct", "--duration", "60",
                        *common_args(session, tmp, "slave", "realtime"), *extra)  # fmt: skip
    slave.wait_ready()
    return slave


def stop_slave(slave: Process, tmp: Path) -> dict:
    slave.signal(signal.SIGTERM)
    assert slave.wait(30) == 0, slave.output
    return json.loads((tmp / "slave" / "slave.json").read_text())


def valid_payload(seq: int) -> bytes:
    return encode(
        MasterState(
            seq,
            1,
            seq * 1e-3,
            time.time_ns(),
            (0.3, 0.3),
            (0.0, 0.0),
            (0.3, 0.3),
            (1.2, 0.9),
            (0.0, 0.0),
            (0.0, 0.0),
        )
    )


def fuzz_payloads(n: int = 10_000, drawn: int = 8) -> list[bytes]:
    """n payloads: `drawn` from `payloads` to an example, each with its MUTANTS. Hypothesis
    costs ~5 ms per example and ~2 ms per payload drawn on a slow VM (10 000 single draws
    took 57 s there, 40 to an example 13-17 s); a list of them mixes the rejection reasons
    as widely."""
    drawn_all: list[bytes] = []
    per_example = drawn * (1 + MUTANTS)

    @settings(
        max_examples=n // per_example,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        database=None,
    )
    @given(mutated_batches(payloads, drawn))
    def draw(batch: list[bytes]) -> None:
        drawn_all.extend(batch)

    draw()
    return drawn_all


def test_fuzz_a_running_slave(procs: Processes, tmp_path: Path) -> None:
    """10 000 random and mutated payloads at a running slave: it survives, counts every one
    (accepted or rejected by reason), and its arm stays finite. They are drawn before the
    slave starts, so that its run outlasts the sending on any machine."""
    fuzz = fuzz_payloads()
    slave = start_slave(procs, tmp_path, "fuzz", f"tcp/127.0.0.1:{free_port()}")
    endpoint = slave.args[slave.args.index("-l") + 1]
    fake = FakeMaster(endpoint, "fuzz")
    try:
        fake.start()
        for payload in fuzz:
            fake.put(payload)
        fake.wait_counted()
        site = stop_slave(slave, tmp_path)
    finally:
        fake.close()
    assert fake.sent >= 10_000
    inbox = site["inbox"]
    assert inbox["arrived"] == fake.sent  # nothing lost, nothing invented
    assert inbox["accepted"] + sum(inbox["rejected"].values()) == inbox["arrived"]
    assert set(inbox["rejected"]) >= {"undecodable", "missing_field", "wrong_type"}
    trace = read_trace(tmp_path / "slave" / "slave")
    assert np.all(np.isfinite(trace.column("xs_x_m").to_numpy()))


@pytest.mark.parametrize("rogue", ["no-key", "wrong-key"])
def test_rogue_publisher_is_rejected_and_the_arm_does_not_move(
    procs: Processes, tmp_path: Path, rogue: str
) -> None:
    key_file = str(tmp_path / "session.key")
    write_key_file(key_file)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    slave = start_slave(procs, tmp_path, "auth", endpoint, "--key-file", key_file)
    # the master's handshake and start are genuine; the state samples are the rogue's
    fake = FakeMaster(endpoint, "auth", read_key_file(key_file))
    try:
        fake.start()
        signer = Signer(bytes.fromhex(generate_key()), "auth")  # not the session's key
        for seq in range(2000):
            payload = valid_payload(seq)
            att = (
                None if rogue == "no-key" else signer.attachment(fake.keys.m2s_tx, 1, seq, payload)
            )
            fake.put(payload, att)
            time.sleep(0.0005)
        fake.wait_counted()  # every one of them rejected or taken, by the slave's own count
        site = stop_slave(slave, tmp_path)
    finally:
        fake.close()
    inbox = site["inbox"]
    reason = "auth_missing" if rogue == "no-key" else "auth_bad_mac"
    assert inbox["accepted"] == 0
    assert inbox["rejected"] == {reason: 2000} and inbox["arrived"] == 2000
    trace = read_trace(tmp_path / "slave" / "slave")
    for axis in ("xs_x_m", "xs_y_m"):
        x = trace.column(axis).to_numpy()
        assert np.all(x == x[0])  # the arm never moved from its start pose


def test_replayed_messages_are_rejected_during_a_live_run(procs: Processes, tmp_path: Path) -> None:
    """Capture the master's signed samples, replay them while it runs: all rejected."""
    key_file = str(tmp_path / "session.key")
    write_key_file(key_file)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    slave = procs.start("slave", "slave_site", "-l", endpoint, "--direct", "--duration", "4",
                        "--key-file", key_file,
                        *common_args("replay", tmp_path, "slave", "realtime"))  # fmt: skip
    slave.wait_ready()
    master = procs.start("master", "master_site", "-e", endpoint, "--direct", "--duration", "4",
                         "--key-file", key_file,
                         *common_args("replay", tmp_path, "master", "realtime"))  # fmt: skip
    master.wait_ready()
    keys = Keys("replay")
    captured: list[tuple[bytes, bytes]] = []
    spy = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
    try:
        spy.declare_subscriber(
            keys.m2s_tx,
            lambda s: (
                captured.append((s.payload.to_bytes(), s.attachment.to_bytes()))
                if len(captured) < 500
                else None
            ),
        )
        deadline = time.monotonic() + 20
        while len(captured) < 500 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(captured) == 500
        pub = spy.declare_publisher(keys.m2s_tx, congestion_control=zenoh.CongestionControl.BLOCK)
        for payload, att in captured:
            pub.put(payload, attachment=att)
        assert master.wait(60) == 0, master.output
        assert slave.wait(60) == 0, slave.output
    finally:
        spy.close()
    site = json.loads((tmp_path / "slave" / "slave.json").read_text())
    inbox = site["inbox"]
    assert inbox["rejected"].get("auth_replay", 0) == 500
    assert inbox["accepted"] > 3000  # the real master got through all along
