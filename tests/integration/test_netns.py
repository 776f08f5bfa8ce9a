"""Two hosts: master and slave in separate Linux network namespaces joined by a veth pair."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.host_probe import host_assert
from tests.support import Processes, assert_same_as_inproc, common_args

pytestmark = [pytest.mark.integration, pytest.mark.netns, pytest.mark.slow]


def test_master_and_slave_on_two_hosts(
    two_hosts: tuple[str, str, str, str], procs: Processes, tmp_path: Path
) -> None:
    """Host B runs the slave (listening) and the relay; host A runs the master, which reaches
    host B only over the veth link: the deployment of the README, in miniature."""
    ns_a, _ip_a, ns_b, ip_b = two_hosts
    relay_ep = f"tcp/{ip_b}:7447"
    in_b = ["ip", "netns", "exec", ns_b]
    in_a = ["ip", "netns", "exec", ns_a]
    relay = procs.start(
        "netem",
        "netem",
        "-l",
        relay_ep,
        *common_args("hosts", tmp_path, "netem"),
        "--duration",
        "1",
        "--m2s",
        "delay 5ms",
        prefix=in_b,
    )
    relay.wait_ready()
    slave = procs.start(
        "slave",
        "slave_site",
        "-e",
        relay_ep,
        *common_args("hosts", tmp_path, "slave"),
        "--duration",
        "1",
        prefix=in_b,
    )
    master = procs.start(
        "master",
        "master_site",
        "-e",
        relay_ep,
        *common_args("hosts", tmp_path, "master"),
        "--duration",
        "1",
        prefix=in_a,
    )
    for p in (master, slave, relay):
        assert p.wait(90) == 0, p.output
    assert_same_as_inproc(tmp_path, ["run.duration_s=1.0", "network.m2s=delay 5ms"])
    slave_json = json.loads((tmp_path / "slave" / "slave.json").read_text())
    assert slave_json["inbox"]["accepted"] == 995


@pytest.mark.host_timing
def test_direct_two_hosts_master_connects_to_the_slave(
    two_hosts: tuple[str, str, str, str], procs: Processes, tmp_path: Path
) -> None:
    """No relay: the slave listens on host B, the master on host A connects to it."""
    ns_a, _ip_a, ns_b, ip_b = two_hosts
    endpoint = f"tcp/{ip_b}:7448"
    slave = procs.start(
        "slave",
        "slave_site",
        "-l",
        endpoint,
        "--direct",
        *common_args("direct", tmp_path, "slave", "realtime"),
        "--duration",
        "1",
        prefix=["ip", "netns", "exec", ns_b],
    )
    slave.wait_ready()
    master = procs.start(
        "master",
        "master_site",
        "-e",
        endpoint,
        "--direct",
        *common_args("direct", tmp_path, "master", "realtime"),
        "--duration",
        "1",
        prefix=["ip", "netns", "exec", ns_a],
    )
    for p in (master, slave):
        assert p.wait(60) == 0, p.output
    slave_json = json.loads((tmp_path / "slave" / "slave.json").read_text())
    assert slave_json["inbox"]["accepted"] > 900
    lat = slave_json["inbox"]["latency_ms"]
    assert lat["p50"] > 0
    host_assert(lat["p50"] < 5, f"latency p50 {lat['p50']} ms")  # a real link: < 1 to a few ms
    master_json = json.loads((tmp_path / "master" / "master.json").read_text())
    assert np.isfinite(master_json["timing"]["deadline_miss_rate"])
