"""Zenoh plumbing shared by the three processes: session config, readiness, peer discovery.

Zenoh always runs embedded. The relay opens its session in router mode, so master and slave
(peers) can reach each other and it through it; with `--direct` the slave listens and the
master connects, peer to peer. Endpoints are always explicit and multicast scouting is off
unless asked for, so tests and deployments never discover strangers by accident.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from common.errors import ConfigError, Interrupted, TransportError
from telerehab_runtime.realtime import make_helper_realtime

log = logging.getLogger(__name__)

READY_PREFIX = "telerehab-ready"


@dataclass(frozen=True, slots=True, kw_only=True)
class ZenohOptions:
    """How a process joins the Zenoh network."""

    # "peer" for the sites, "router" for the relay (it routes between the sites)
    mode: str = "peer"
    # endpoints to listen on, e.g. "tcp/127.0.0.1:7447"
    listen: tuple[str, ...] = ()
    # endpoints to connect to
    connect: tuple[str, ...] = ()
    # Zenoh's low-latency unicast transport, for the sites and the relay (a link is
    # low-latency only when both ends ask for it; see `observer` for everyone else)
    low_latency: bool = True
    # multicast scouting (off: explicit endpoints only)
    multicast_scouting: bool = False
    # Zenoh's shared-memory transport between processes of one host (off: see SHARED_MEMORY)
    shared_memory: bool = False
    # extra config entries (path -> JSON5 value), e.g. from telerehab_runtime.security for TLS
    extra: tuple[tuple[str, str], ...] = ()
    # Zenoh config file applied before everything above (deployment: TLS, ACL, …)
    config_file: str | None = None
    # how long open() keeps trying the connect endpoints (a client fails without a router) [s]
    connect_timeout_s: float = 30.0

    @classmethod
    def observer(cls, **fields: Any) -> ZenohOptions:
        """Options for a process that watches or steers a session but is not on its control
        path: the viewer bridge, the launcher's status table, `telerehab netem`. A client of
        Zenoh's queued transport, not the low-latency one.

        A low-latency link has no queue: the router writes each sample it forwards to the
        link's socket and waits while the socket is full, in the task that reads the link
        the sample came on. The sites' telemetry comes on the links that carry their states,
        so a bridge that fell behind stopped the relay's reading of both sites (and its own
        loop, which puts its statistics there too) until it drained: silences of 0.3-0.9 s
        in both directions on a slow host, each a HOLD (docs/BENCHMARKS.md, "A viewer that
        fell behind held up the link"). On a queued link the router drops what does not fit
        (DROP congestion control: 1 ms of waiting at most, then none while it stays full)."""
        fields.setdefault("mode", "client")
        return cls(**fields, low_latency=False)


# link protocols of zenoh 1.x; the ones whose address is HOST:PORT
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")
_ENDPOINT = re.compile(r"^(?P<proto>[A-Za-z][A-Za-z0-9-]*)/(?P<addr>[^?#]+)(\?[^#]*)?(#.*)?$")


def check_endpoint(text: str, what: str = "endpoint") -> str:
    """A Zenoh endpoint as PROTOCOL/ADDRESS (tcp/HOST:PORT, ...), or one ConfigError line
    saying what is wrong with it (zenoh itself says so only when a process opens it)."""
    match = _ENDPOINT.match(text)
    example = "e.g. tcp/127.0.0.1:7447"
    if match is None:
        raise ConfigError(f"{what} {text!r} is not PROTOCOL/ADDRESS, {example}")
    proto, addr = match.group("proto"), match.group("addr")
    if proto not in _PROTOCOLS:
        raise ConfigError(
            f"{what} {text!r}: unknown protocol {proto!r} (one of {', '.join(_PROTOCOLS)})"
        )
    if proto in _HOST_PORT:
        host, _, port = addr.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ConfigError(f"{what} {text!r}: expected {proto}/HOST:PORT, {example}")
    return text


# Zenoh 1.x, by default, puts every message over 3 kB between two processes of one host into
# a 16 MB shared-memory pool. Nothing we send needs it (the largest, a telemetry batch, is
# 4-30 kB at 100 Hz), and it costs: each process maps and populates its pool on its first
# large message, 11-18 ms of CPU in the putting thread and as much in the relay's receiving
# one, in SCHED_FIFO; the sites' senders then wait for a CPU and the slave saw one 41-104 ms
# gap in the master's samples per run, its only one over 20 ms (off: 8-17 ms longest;
# docs/BENCHMARKS.md, eighth session). Turned off for every session we open.
SHARED_MEMORY = "transport/shared_memory/enabled"


def zenoh_config(opts: ZenohOptions) -> zenoh.Config:
    """A zenoh.Config for these options."""
    conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(opts.mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(opts.multicast_scouting))
        if not opts.multicast_scouting:
            # open() waits this long for scouting to find peers (500 ms for a router): with
            # explicit endpoints only there is nothing to wait for
            conf.insert_json5("scouting/delay", "0")
        if opts.connect:
            conf.insert_json5("connect/timeout_ms", str(int(opts.connect_timeout_s * 1000)))
            # processes start together: retry soon (Zenoh's default first retry is 1 s)
            conf.insert_json5(
                "connect/retry",
                '{"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}',
            )
        if opts.low_latency:
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")
        conf.insert_json5(SHARED_MEMORY, json.dumps(opts.shared_memory))
        for path, value in opts.extra:
            conf.insert_json5(path, value)
    except zenoh.ZError as exc:
        raise TransportError(f"bad Zenoh configuration: {zenoh_message(exc)}") from exc
    return conf


def zenoh_message(exc: BaseException) -> str:
    """A Zenoh error without its Rust source location and debug wrapping."""
    text = str(exc).split(" at /")[0].strip()
    match = re.search(r'msg: "(.*?)"', text)
    return match.group(1) if match else text


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a session; a bad endpoint, a port in use or a peer that never answers is a clear
    TransportError."""
    try:
        return zenoh.open(zenoh_config(opts))
    except zenoh.ZError as exc:
        reason = zenoh_message(exc)
        hint = ""
        if "Unable to connect" in reason or "Timeout" in reason:
            hint = (
                f" (nothing answered at {', '.join(opts.connect)} within "
                f"{opts.connect_timeout_s:g} s: is the relay or the peer running? On a host "
                "whose CPUs realtime loops keep busy, a longer timeout may be needed)"
            )
        elif "No peer specified" in reason:
            hint = " (give -l/--listen or -e/--connect endpoints)"
        raise TransportError(f"cannot open a Zenoh session: {reason}{hint}") from exc


def _check_stop(stop: threading.Event | None, what: str) -> None:
    if stop is not None and stop.is_set():
        raise Interrupted(f"{what}: stopped before the run began")


def wait_matching(
    publishers: Iterable[Any], timeout_s: float, what: str, stop: threading.Event | None = None
) -> None:
    """Block until every publisher has a matching remote subscriber (Zenoh drops puts made
    before that silently), or raise TransportError after timeout_s (Interrupted on stop)."""
    pubs = list(publishers)
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in pubs):
        _check_stop(stop, what)
        if time.monotonic() > deadline:
            missing = [str(p.key_expr) for p in pubs if not p.matching_status.matching]
            raise TransportError(f"{what}: nobody subscribed to {missing} within {timeout_s:g} s")
        time.sleep(0.005)


class PeerWatch:
    """Liveliness of the other processes of a session: which tokens are alive now."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self._alive: set[str] = set()
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        make_helper_realtime()  # beside a realtime loop, this thread holds its GIL now
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self._alive.add(key)
        else:
            self._alive.discard(key)

    def alive(self, key: str) -> bool:
        return key in self._alive

    def wait(
        self, keys: Sequence[str], timeout_s: float, what: str, stop: threading.Event | None = None
    ) -> None:
        """Block until every key's token is alive, or raise TransportError (Interrupted on
        stop)."""
        deadline = time.monotonic() + timeout_s
        while not all(k in self._alive for k in keys):
            _check_stop(stop, what)
            if time.monotonic() > deadline:
                missing = [k for k in keys if k not in self._alive]
                raise TransportError(
                    f"{what}: no sign of {missing} within {timeout_s:g} s "
                    "(is it running, and are the endpoints right?)"
                )
            time.sleep(0.005)

    def close(self) -> None:
        self._sub.undeclare()


def ready_line(role: str, session: str, **fields: Any) -> str:
    """The one line a process prints when it is ready; launchers and tests wait for it."""
    extra = " ".join(
        f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in fields.items()
    )
    return f"{READY_PREFIX} role={role} session={session} {extra}".rstrip()
