"""Authentication of the control plane: which key signs what, the start handshake, and the
checks of every control message (start, grants, hellos, the relay's queries).

Two keys (docs/SECURITY.md has the table of who holds which):

- the **session key**, master and slave only: signs the state samples (telerehab_runtime/
  auth.py), the realtime `start` announcement and the sites' hellos, end to end;
- the **relay key**, the relay and the operator (the sites derive it from the session key):
  signs the relay's grants, hellos and query replies, the operator's `netem/config` and
  `netem/stats` queries, and the *hop tag* of the sites' states and hellos, which is what
  the relay checks. It cannot make a session-key tag: the relay still cannot forge or alter
  a state sample, nor announce a start.

Every signed control message carries the attachment of auth.py, made over its own key
expression (`telerehab/S/control/start`, `.../clock/grant/<role>`, `.../control/hello/<role>`,
`.../netem/config`, and `reply:` + the query key for a reply), so a message of one kind or
for one role never verifies as another. Replay protection is the state samples' window per
sender (start, grants, hellos), with the sender's boot pinned by the handshake; the queries,
which come from short-lived operator commands, carry their wall-clock time and a random nonce
as boot and seq and are accepted once, within QUERY_SKEW_S of the relay's clock.

The start handshake: before tick 0 every process publishes `hello` (its role, boot, a fresh
nonce, the nonces it has seen of the others) and waits until each process it needs has
answered with a hello that verifies and echoes its nonce. A process that already finished
its own handshake still answers newcomers (a master restarted mid-run). Hellos that do not
verify are counted and ignored while a good one may still come; when none has come
GRACE_S after the first bad one, the process refuses to start with one line naming the
problem (`the master sends no authentication`, `the master's key differs`, ...).

Everything here but `HelloLink` is pure (no Zenoh); the counters are thread-safe.
"""

from __future__ import annotations

import contextlib
import secrets
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack

from common.errors import (
    AuthError,
    ConfigError,
    Interrupted,
    KeyMismatch,
    ProtocolError,
    TransportError,
)
from common.protocol import DIRECTIONS, NONCE_BYTES, Hello, Keys, Start, decode, encode
from telerehab_runtime.auth import (
    HopVerifier,
    Signer,
    TagCheck,
    Verifier,
    derive_relay_key,
    key_id,
)

# how long a process waits for a good hello after the first bad one before it refuses [s]
GRACE_S = 2.0
# a process in its handshake publishes its hello this often [s]
RESEND_S = 0.05
# the fastest it answers one other process's hellos [s]
REPLY_EVERY_S = 0.02
# queries: how far the request's clock may be from the relay's [s]; a nonce is remembered
# twice as long, and at most this many
QUERY_SKEW_S = 30.0
QUERY_MEMORY = 4096
# the reply to a query is signed over this prefix and the query's key expression
REPLY_PREFIX = "reply:"


@dataclass(frozen=True, slots=True)
class KeyRing:
    """The keys one process holds: a site the session key and its relay key, the relay (and
    an operator) the relay key only, a lab process none."""

    session: bytes | None = None
    relay: bytes | None = None

    @classmethod
    def for_site(cls, session_key: bytes | None) -> KeyRing:
        if session_key is None:
            return cls()
        return cls(session_key, derive_relay_key(session_key))

    @classmethod
    def for_relay(cls, relay_key: bytes | None) -> KeyRing:
        return cls(None, relay_key)

    @property
    def on(self) -> bool:
        return self.session is not None or self.relay is not None

    def ids(self) -> dict[str, str]:
        """Key ids (never the keys) by name: session_key, relay_key."""
        out = {}
        if self.session is not None:
            out["session_key"] = key_id(self.session)
        if self.relay is not None:
            out["relay_key"] = key_id(self.relay)
        return out

    def describe(self) -> str:
        """'session key 1a2b3c4d, relay key 5e6f7a8b', or 'off'."""
        ids = self.ids()
        if not ids:
            return "off"
        return ", ".join(f"{name.replace('_', ' ')} {ident}" for name, ident in ids.items())

    def ready_fields(self) -> dict[str, str]:
        """What the telerehab-ready line says about authentication."""
        return {"auth": "on", **self.ids()} if self.on else {"auth": "off"}


class Tally:
    """Accepted and rejected control messages per channel (and reason); thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.accepted: Counter[str] = Counter()
        self.rejected: dict[str, Counter[str]] = {}

    def ok(self, channel: str) -> None:
        with self._lock:
            self.accepted[channel] += 1

    def bad(self, channel: str, reason: str) -> None:
        with self._lock:
            self.rejected.setdefault(channel, Counter())[reason] += 1

    def report(self) -> dict[str, Any]:
        with self._lock:
            return {
                "accepted": dict(self.accepted),
                "rejected": {ch: dict(c) for ch, c in self.rejected.items()},
            }


def _peek_key_ids(payload: bytes) -> dict[str, str]:
    """The key ids a hello claims, for an error message only (never trusted)."""
    with contextlib.suppress(Exception):
        body = msgpack.unpackb(payload, raw=False)
        ids = body.get("key_ids") if isinstance(body, dict) else None
        if isinstance(ids, dict):
            return {str(k): str(v)[:16] for k, v in ids.items()}
    return {}


class Handshake:
    """One process's side of the start handshake (pure: no Zenoh; thread-safe).

    `parties` are the processes it needs before tick 0. A site signs its hello with the
    session key (and, through a relay, the hop tag); the relay with the relay key. A site
    checks a site's hello with the session key and the relay's with the relay key; the relay
    checks the sites' hop tags. `on_pin(role, boot)` is called whenever a party's hello that
    verifies shows a later boot: the caller pins that party's replay windows to it.
    """

    def __init__(
        self,
        role: str,
        session: str,
        boot: int,
        ring: KeyRing,
        parties: tuple[str, ...],
        *,
        via_relay: bool,
        tally: Tally | None = None,
        grace_s: float = GRACE_S,
        clock: Callable[[], float] = time.monotonic,
        run: tuple[int, int] | None = None,
    ) -> None:
        self.role = role
        self.parties = parties
        self.run = run  # (n_ticks, dt_ns) of a site's run; None for the relay
        self.boot = boot
        self.ring = ring
        self.keys = Keys(session)
        self.tally = tally or Tally()
        self.nonce = secrets.token_bytes(NONCE_BYTES)
        self.on_pin: list[Callable[[str, int], None]] = []
        self._grace_s = grace_s
        self._clock = clock
        self._lock = threading.Lock()
        self._seq = 0
        self._signer: Signer | None = None
        if role == "netem":
            if ring.relay is not None:
                self._signer = Signer(ring.relay, session)
        elif ring.session is not None:
            self._signer = Signer(ring.session, session, ring.relay if via_relay else None)
        self._verifiers: dict[str, Verifier | HopVerifier | None] = {}
        for party in parties:
            if role == "netem":
                v = HopVerifier(ring.relay, session) if ring.relay is not None else None
            elif party == "netem":
                v = Verifier(ring.relay, session) if ring.relay is not None else None
            elif ring.session is not None:  # through a relay: both tags, as for states
                v = Verifier(ring.session, session, hop_key=ring.relay if via_relay else None)
            else:
                v = None
            self._verifiers[party] = v
        self._seen: dict[str, bytes] = {}  # party -> its nonce
        self.peer_boot: dict[str, int] = {}  # party -> highest boot of a good hello
        self._complete: set[str] = set()  # parties that echoed our nonce
        self._problem: dict[str, tuple[float, str]] = {}  # party -> (first bad, message)
        self._replied: dict[tuple[str, bytes], float] = {}
        self._begun: float | None = None
        self._runs: dict[str, tuple[int, int]] = {}  # site -> its run, from its hello
        self._refusal: str | None = None  # the sites' runs differ: refuse at once

    # -- what we send ----------------------------------------------------------------------

    @property
    def key_expr(self) -> str:
        return self.keys.hello(self.role)

    def make_hello(self) -> tuple[bytes, bytes | None]:
        """This process's hello now: payload and attachment (None without keys)."""
        with self._lock:
            hello = Hello(
                self.role,
                self.boot,
                self.nonce,
                dict(self._seen),
                self._done_locked(),
                self.ring.on,
                self.ring.ids(),
                self.run,
            )
            payload = encode(hello)
            self._seq += 1
            att = (
                self._signer.attachment(self.key_expr, self.boot, self._seq, payload)
                if self._signer is not None
                else None
            )
        return payload, att

    # -- what we receive -------------------------------------------------------------------

    def offer(self, key_expr: str, payload: bytes, attachment: bytes | None) -> bool:
        """Take one hello; True when its sender still waits for ours (answer it now)."""
        role = key_expr.rsplit("/", 1)[-1]
        if role == self.role:
            return False  # our own, delivered locally
        if role not in self.parties:
            self.tally.bad("hello", "not_a_party")
            return False
        verifier = self._verifiers[role]
        try:
            ids = None
            if verifier is not None:
                ids = verifier.verify(key_expr, payload, attachment)
            elif attachment:
                raise AuthError("auth_unexpected", "a signed hello, and this process has no key")
            hello = decode(payload, Hello)
            if hello.role != role:
                raise ProtocolError("wrong_role", f"{hello.role} hello on the {role} key")
            if ids is not None and hello.boot != ids[0]:
                raise AuthError("auth_mismatch", "payload boot differs from the attachment's")
        except ProtocolError as exc:
            self.tally.bad("hello", exc.reason)
            with self._lock:
                if role not in self._problem:
                    self._problem[role] = (self._clock(), self._message(role, exc, payload))
            return False
        self.tally.ok("hello")
        pinned = None
        with self._lock:
            if hello.boot > self.peer_boot.get(role, -1):
                self.peer_boot[role] = pinned = hello.boot
            self._seen[role] = hello.nonce
            # runs are compared while both are starting: a newcomer to a running session (a
            # master restarted mid-run) joins it whatever its own length
            if hello.run is not None and not hello.done and not self._done_locked():
                self._runs[role] = hello.run
                if self._refusal is None:
                    self._refusal = self._runs_differ()
            if hello.echo.get(self.role) == self.nonce and self._refusal is None:
                self._complete.add(role)
            # answer at most every REPLY_EVERY_S per process instance (a newcomer at once)
            now = self._clock()
            last = self._replied.get((role, hello.nonce), -1e9)
            reply = not hello.done and now - last >= REPLY_EVERY_S
            if reply:
                if len(self._replied) >= 64:
                    self._replied.clear()
                self._replied[(role, hello.nonce)] = now
        if pinned is not None:
            for pin in self.on_pin:
                pin(role, pinned)
        return reply

    # -- where we are ----------------------------------------------------------------------

    def begin(self) -> None:
        """The handshake proper starts (the others are alive): the grace is counted from here."""
        with self._lock:
            if self._begun is None:
                self._begun = self._clock()

    def _done_locked(self) -> bool:
        return all(p in self._complete for p in self.parties)

    @property
    def done(self) -> bool:
        with self._lock:
            return self._done_locked()

    def missing(self) -> list[str]:
        with self._lock:
            return [p for p in self.parties if p not in self._complete]

    def _runs_differ(self) -> str | None:
        """One line when the two sites' runs differ (a site compares the other's with its
        own, the relay the two it has seen), else None."""
        runs = dict(self._runs)
        if self.run is not None:
            runs[self.role] = self.run
        if len(set(runs.values())) < 2:
            return None

        def shape(run: tuple[int, int]) -> str:
            return f"{run[0]} ticks of {run[1] / 1e6:g} ms"

        me = "relay" if self.role == "netem" else self.role
        if self.run is not None:
            other = next(r for r in runs if r != self.role)
            said = f"the {other} runs {shape(runs[other])}, this {me} {shape(self.run)}"
        else:
            said = f"the master runs {shape(runs['master'])}, the slave {shape(runs['slave'])}"
        return (
            f"{me}: {said}: give both sites the same run.duration_s and run.dt_s "
            "(the same config file)"
        )

    @property
    def refusal(self) -> str | None:
        """Why this process must not start whatever the keys: the sites' runs differ."""
        with self._lock:
            return self._refusal

    def failure(self) -> str | None:
        """The message to refuse with, once a party sent only bad hellos for GRACE_S."""
        now = self._clock()
        with self._lock:
            begun = self._begun if self._begun is not None else now
            for party in self.parties:
                if party in self._complete or party not in self._problem:
                    continue
                first, message = self._problem[party]
                if now - max(first, begun) >= self._grace_s:
                    return message
        return None

    def _message(self, party: str, exc: ProtocolError, payload: bytes) -> str:
        """One line: what is wrong between this process and `party`, and what to do."""
        me = "relay" if self.role == "netem" else self.role
        them = "relay" if party == "netem" else party
        claimed = _peek_key_ids(payload)
        mine = self.ring.ids()
        # the key the two should share: the session key between sites, else the relay key
        name = "session_key" if "netem" not in (self.role, party) else "relay_key"
        what = name.replace("_", " ")
        theirs = claimed.get(name, "?")
        if exc.reason == "auth_missing":
            fix = (
                f"start the {them} with the same --key-file"
                if name == "session_key"
                else "start the relay with --key-file RELAY_KEY (`telerehab keygen --relay-of "
                "SESSION_KEY`)"
                if party == "netem"
                else "give the sites the session key this relay key was made from"
            )
            held = f"{what} {mine[name]}"
            return f"the {them} sends no authentication, but this {me} holds {held}: {fix}"
        if exc.reason == "auth_bad_mac":
            return (
                f"the {them}'s key differs: it holds {what} {theirs}, this {me} {mine[name]} "
                "(give both keys of the same `telerehab keygen`)"
            )
        if exc.reason == "auth_unexpected":
            return (
                f"the {them} authenticates its messages ({what} {theirs}) but this {me} holds no "
                f"key: start it with the matching --key-file"
            )
        return (
            f"the {them}'s hellos are rejected ({exc.reason}: {exc.detail}); is it the same "
            "telerehab version?"
        )


class HelloLink:
    """The handshake over Zenoh: publish and answer hellos, wait until it is complete."""

    def __init__(self, handshake: Handshake) -> None:
        self.handshake = handshake
        self._pub: Any = None
        self._sub: Any = None
        self._lock = threading.Lock()

    def declare(self, session: Any) -> None:
        """Declare the hello publisher and subscriber (before the liveliness token)."""
        hs = self.handshake
        self._pub = session.declare_publisher(hs.key_expr)
        self._sub = session.declare_subscriber(hs.keys.hello("*"), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        att = sample.attachment
        payload = sample.payload.to_bytes()
        if self.handshake.offer(
            str(sample.key_expr), payload, att.to_bytes() if att is not None else None
        ):
            self.publish()

    def publish(self) -> None:
        with self._lock:
            payload, att = self.handshake.make_hello()
            self._pub.put(payload, attachment=att)

    def run(self, timeout_s: float, stop: threading.Event | None = None) -> None:
        """Until every party answered: ConfigError when the sites' runs differ, KeyMismatch
        when one only sends bad hellos, TransportError when none answers within timeout_s,
        Interrupted on stop."""
        hs = self.handshake
        hs.begin()
        deadline = time.monotonic() + timeout_s
        wake = stop or threading.Event()
        while True:
            if stop is not None and stop.is_set():
                raise Interrupted(f"{hs.role} handshake: stopped before the run began")
            refusal = hs.refusal
            if refusal is not None:
                raise ConfigError(refusal)
            problem = hs.failure()
            if problem is not None:
                raise KeyMismatch(problem)
            if hs.done:
                self.publish()  # says done, and echoes every nonce: the others may finish too
                return
            if time.monotonic() > deadline:
                raise TransportError(
                    f"{hs.role}: no answer to its start handshake from {hs.missing()} within "
                    f"{timeout_s:g} s (a telerehab without the handshake, or a link that drops "
                    "its control messages?)"
                )
            self.publish()
            wake.wait(RESEND_S)


class SiteAuth:
    """A site's keys and control-plane checks: its state signer and verifier, the start
    announcement, the grants, the handshake, and what it tells the user."""

    def __init__(
        self,
        session_key: bytes | None,
        role: str,
        peer: str,
        keys: Keys,
        *,
        direct: bool,
        boot: int,
        run: tuple[int, int] | None = None,
    ) -> None:
        self.ring = ring = KeyRing.for_site(session_key)
        self.keys = keys
        self.role, self.peer = role, peer
        self.boot = boot
        self.direct = direct
        self.tally = Tally()
        parties = (peer,) if direct else (peer, "netem")
        self.handshake = Handshake(
            role, keys.session, boot, ring, parties, via_relay=not direct, tally=self.tally, run=run
        )
        self.hello = HelloLink(self.handshake)
        session = keys.session
        self._hop_key = None if direct else ring.relay
        self._state: Verifier | None = None
        self._start_signer = Signer(ring.session, session) if ring.session else None
        self._start = Verifier(ring.session, session) if ring.session else None
        self._grant = Verifier(ring.relay, session) if ring.relay and not direct else None
        self.handshake.on_pin.append(self._pin)

    def _pin(self, party: str, boot: int) -> None:
        """A party's boot learnt in the handshake: older boots are replays from now on."""
        windows = (self._state, self._start) if party == self.peer else (self._grant,)
        for window in windows:
            if window is not None:
                window.pin(boot)

    # -- state samples ---------------------------------------------------------------------

    def state_signer(self) -> Signer | None:
        if self.ring.session is None:
            return None
        return Signer(self.ring.session, self.keys.session, self._hop_key)

    def state_verify(self, in_key: str) -> Callable[[bytes, bytes | None], tuple[int, int]] | None:
        """The inbox's verifier of the peer's samples arriving on `in_key` (None: no key)."""
        if self.ring.session is None:
            return None
        self._state = v = Verifier(self.ring.session, self.keys.session, hop_key=self._hop_key)
        if self.peer in self.handshake.peer_boot:
            v.pin(self.handshake.peer_boot[self.peer])

        def verify(payload: bytes, attachment: bytes | None) -> tuple[int, int]:
            return v.verify(in_key, payload, attachment)

        return verify

    # -- start and grants ------------------------------------------------------------------

    def start_attachment(self, payload: bytes) -> bytes | None:
        """The master's signature of its start announcement (None without a key)."""
        if self._start_signer is None:
            return None
        return self._start_signer.attachment(self.keys.start, self.boot, 0, payload)

    def check_start(self, payload: bytes, attachment: bytes | None) -> bool:
        """Whether a start announcement may be adopted; a bad one is counted, never used."""
        try:
            if self._start is not None:
                self._start.verify(self.keys.start, payload, attachment)
            decode(payload, Start)
        except ProtocolError as exc:
            self.tally.bad("start", exc.reason)
            return False
        self.tally.ok("start")
        return True

    def check_grant(self, payload: bytes, attachment: bytes | None) -> bool:
        """Whether a grant came from the session's relay (always True without keys: the
        lockstep loop then checks it as before); a forged one is counted, never used."""
        if self._grant is None:
            return True
        try:
            self._grant.verify(self.keys.grant(self.role), payload, attachment)
        except AuthError as exc:
            self.tally.bad("grant", exc.reason)
            return False
        self.tally.ok("grant")
        return True

    # -- what the user sees ----------------------------------------------------------------

    def ready_fields(self) -> dict[str, str]:
        return self.ring.ready_fields()

    def report(self) -> dict[str, Any]:
        """The `auth` section of the site's metrics."""
        return {
            "on": self.ring.on,
            **self.ring.ids(),
            "peer_boot_ns": dict(self.handshake.peer_boot),
            **self.tally.report(),
        }


class FreshnessGuard:
    """Replay protection of queries: (time, nonce) accepted once, within QUERY_SKEW_S."""

    def __init__(self, skew_s: float = QUERY_SKEW_S, memory: int = QUERY_MEMORY) -> None:
        self._skew_ns = int(skew_s * 1e9)
        self._memory = memory
        self._seen: dict[tuple[int, int], int] = {}
        self._lock = threading.Lock()

    def accept(self, sent_ns: int, nonce: int, now_ns: int) -> None:
        off = sent_ns - now_ns
        if abs(off) > self._skew_ns:
            raise AuthError(
                "auth_replay",
                f"request time is {off / 1e9:+.1f} s from this relay's clock "
                f"(more than {self._skew_ns / 1e9:g} s: a replay, or clocks out of sync)",
            )
        with self._lock:
            if (sent_ns, nonce) in self._seen:
                raise AuthError("auth_replay", "this request was seen already")
            if len(self._seen) >= self._memory:
                horizon = now_ns - 2 * self._skew_ns
                self._seen = {k: t for k, t in self._seen.items() if t >= horizon}
                while len(self._seen) >= self._memory:
                    self._seen.pop(next(iter(self._seen)))
            self._seen[(sent_ns, nonce)] = sent_ns


class RelayAuth:
    """The relay's keys and checks: the hop tags of the sites' states, its grants, its
    queries (who may reconfigure it or read it), the handshake."""

    def __init__(
        self, relay_key: bytes | None, keys: Keys, *, boot: int, live_config: bool = True
    ) -> None:
        self.ring = ring = KeyRing.for_relay(relay_key)
        self.keys = keys
        self.boot = boot
        self.live_config = live_config
        self.tally = Tally()
        self.handshake = Handshake(
            "netem", keys.session, boot, ring, ("master", "slave"), via_relay=True, tally=self.tally
        )
        self.hello = HelloLink(self.handshake)
        session = keys.session
        self._hop = {d: HopVerifier(relay_key, session) for d in DIRECTIONS} if relay_key else None
        self._signer = Signer(relay_key, session) if relay_key else None
        self._queries = TagCheck(relay_key, session) if relay_key else None
        self._fresh = FreshnessGuard()
        self._tx = {"m2s": keys.m2s_tx, "s2m": keys.s2m_tx}
        self.handshake.on_pin.append(self._pin)

    def _pin(self, party: str, boot: int) -> None:
        if self._hop is not None:
            self._hop["m2s" if party == "master" else "s2m"].pin(boot)

    def check_state(self, direction: str, payload: bytes, attachment: bytes | None) -> bool:
        """Whether a state sample came from its site (hop tag, fresh); else counted, dropped."""
        if self._hop is None:
            return True
        try:
            self._hop[direction].verify(self._tx[direction], payload, attachment)
        except AuthError as exc:
            self.tally.bad(direction, exc.reason)
            return False
        return True

    def grant_attachment(self, role: str, tick: int, payload: bytes) -> bytes | None:
        if self._signer is None:
            return None
        return self._signer.attachment(self.keys.grant(role), self.boot, tick, payload)

    def check_query(
        self, channel: str, key: str, payload: bytes, attachment: bytes | None, now_ns: int
    ) -> tuple[int, int] | None:
        """(time, nonce) of an authentic, fresh query, None without keys; AuthError (counted)
        otherwise. A signed query to a relay without keys is refused too."""
        try:
            if self._queries is None:
                if attachment:
                    raise AuthError(
                        "auth_unexpected",
                        f"{channel}: this relay holds no key, so it cannot check a signed "
                        "request (start it with --key-file)",
                    )
                return None
            if not attachment:
                raise AuthError(
                    "auth_missing",
                    f"{channel}: refused, this relay requires authentication (relay key "
                    f"{key_id(self.ring.relay or b'')}): give the command --key-file",
                )
            try:
                ids = self._queries.check(key, payload, attachment)
                self._fresh.accept(ids[0], ids[1], now_ns)
            except AuthError as exc:
                mine = key_id(self.ring.relay or b"")
                why = {
                    "auth_bad_mac": f"it is signed with another key (this relay holds relay "
                    f"key {mine})",
                    "auth_replay": f"a replayed or stale request ({exc.detail})",
                }.get(exc.reason, f"its authentication is malformed ({exc.detail})")
                raise AuthError(exc.reason, f"{channel}: refused, {why}") from None
        except AuthError as exc:
            self.tally.bad(channel, exc.reason)
            raise
        self.tally.ok(channel)
        return ids

    def reply_attachment(
        self, key: str, ids: tuple[int, int] | None, payload: bytes
    ) -> bytes | None:
        """The signature of a reply, bound to its request's (time, nonce)."""
        if self._signer is None or ids is None:
            return None
        return self._signer.attachment(REPLY_PREFIX + key, ids[0], ids[1], payload)

    def ready_fields(self) -> dict[str, str]:
        return {**self.ring.ready_fields(), "live_config": "on" if self.live_config else "off"}

    def report(self) -> dict[str, Any]:
        """The `auth` section of the relay's metrics."""
        return {
            "on": self.ring.on,
            **self.ring.ids(),
            "live_config": self.live_config,
            "peer_boot_ns": dict(self.handshake.peer_boot),
            **self.tally.report(),
        }


class OperatorAuth:
    """`telerehab netem set/stats`: sign a query with the relay key, check its reply."""

    def __init__(self, relay_key: bytes, session: str) -> None:
        self._signer = Signer(relay_key, session)
        self._check = TagCheck(relay_key, session)

    def request(self, key: str, payload: bytes) -> tuple[bytes, tuple[int, int]]:
        """The attachment of a query on `key` and its (time, nonce)."""
        ids = (time.time_ns(), secrets.randbits(63))
        return self._signer.attachment(key, ids[0], ids[1], payload), ids

    def reply_ok(self, key: str, ids: tuple[int, int], payload: bytes, att: bytes | None) -> bool:
        """Whether a reply is the relay's answer to this very request."""
        try:
            return self._check.check(REPLY_PREFIX + key, payload, att) == ids
        except AuthError:
            return False
