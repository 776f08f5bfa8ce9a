"""The wire protocol: key expressions, message records, msgpack encoding and validation.

Everything that crosses Zenoh is defined here and documented in docs/PROTOCOL.md. A payload is
one msgpack map with string keys; `v` is the schema version and `kind` names the record.
Decoding validates every field before anything is used: a failure raises `ProtocolError`
whose `reason` is a short code the receivers count per reason (never a crash).
"""

from __future__ import annotations

import math
import re
from array import array
from collections import Counter
from collections.abc import Callable
from enum import StrEnum
from typing import Any, NamedTuple

import msgpack

from common.errors import ConfigError, ProtocolError

SCHEMA_VERSION = 1
# payloads larger than this are dropped unread [bytes]
MAX_PAYLOAD_BYTES = 2048
ROOT = "telerehab"
ROLES = ("master", "slave", "netem")
# the two directions of the link: master -> slave and slave -> master
DIRECTIONS = ("m2s", "s2m")


class SafetyState(StrEnum):
    """The slave's safety state (slave_site/safety.py); on the wire and in traces by name,
    in the trace's `safety` column by its index in SAFETY_STATES."""

    RUN = "RUN"
    DEGRADED = "DEGRADED"
    HOLD = "HOLD"
    STOPPED = "STOPPED"


SAFETY_STATES = tuple(SafetyState)

_SESSION_RE = re.compile(r"^[A-Za-z0-9_\-.]{1,64}$")


def check_session(name: str) -> str:
    """A session name is one key-expression chunk: letters, digits, '_', '-', '.'."""
    if not _SESSION_RE.match(name) or name in (".", ".."):
        raise ConfigError(
            f"session name {name!r} must be 1-64 characters of letters, digits, '_', '-' or '.'"
        )
    return name


class Keys:
    """Every key expression of one session, all under telerehab/<session>/."""

    __slots__ = ("base", "session")

    def __init__(self, session: str) -> None:
        self.session = check_session(session)
        self.base = f"{ROOT}/{session}"

    # master -> slave state, as sent by the master and as delivered by the relay
    @property
    def m2s_tx(self) -> str:
        return f"{self.base}/m2s/tx"

    @property
    def m2s_rx(self) -> str:
        return f"{self.base}/m2s/rx"

    # slave -> master state
    @property
    def s2m_tx(self) -> str:
        return f"{self.base}/s2m/tx"

    @property
    def s2m_rx(self) -> str:
        return f"{self.base}/s2m/rx"

    def inbound(self, role: str, direct: bool) -> str:
        """The key a site receives its peer's state on: the sender's own key when direct,
        the relay's output key otherwise."""
        if role == "master":
            return self.s2m_tx if direct else self.s2m_rx
        return self.m2s_tx if direct else self.m2s_rx

    def outbound(self, role: str) -> str:
        """The key a site publishes its own state on."""
        return self.m2s_tx if role == "master" else self.s2m_tx

    def grant(self, role: str) -> str:
        """Lockstep tick grants from the relay to one site."""
        return f"{self.base}/clock/grant/{role}"

    def alive(self, role: str) -> str:
        """Liveliness token of a site (declared when it is ready)."""
        return f"{self.base}/alive/{role}"

    def status(self, role: str) -> str:
        """Low-rate status of a site (safety state, counters), about 10 Hz."""
        return f"{self.base}/status/{role}"

    @property
    def start(self) -> str:
        """Realtime start announcement from the master."""
        return f"{self.base}/control/start"

    def hello(self, role: str) -> str:
        """The start handshake of one process (`*`: every process's)."""
        return f"{self.base}/control/hello/{role}"

    @property
    def netem_config(self) -> str:
        """Queryable of the relay: get = current settings, get with a payload = set them."""
        return f"{self.base}/netem/config"

    @property
    def netem_stats(self) -> str:
        """Queryable of the relay's live statistics."""
        return f"{self.base}/netem/stats"

    def telemetry(self, role: str) -> str:
        """Batched trace rows, events and link statistics of one process, for viewers."""
        return f"{self.base}/telemetry/{role}"

    @property
    def telemetry_sync(self) -> str:
        """Queryable of a viewer bridge: the newest telemetry `seq` it holds from a sender."""
        return f"{self.base}/telemetry_sync"

    @property
    def events(self) -> str:
        """Human-readable events (reconfiguration, state changes) from any site."""
        return f"{self.base}/events"


# --- records -------------------------------------------------------------------------------

Pair = tuple[float, float]


class MasterState(NamedTuple):
    """Master → slave, once per tick: the master's end-effector trajectory and joint state."""

    seq: int  # per-sender counter, +1 per tick (the tick index)
    boot: int  # sender start time [ns since the Unix epoch]; grows when a site restarts
    t_sim_s: float  # simulation time of the sample [s]
    t_send_ns: int  # sender's clock at send: wall [ns] in realtime, virtual [ns] in lockstep
    q_rad: Pair  # joint angles
    dq_radps: Pair  # joint velocities
    qd_rad: Pair  # desired joint angles (display)
    x_m: Pair  # end-effector position x_M
    dx_mps: Pair  # end-effector velocity ẋ_M
    ddx_mps2: Pair  # end-effector acceleration ẍ_M
    # bilateral wave coupling only (absent otherwise): the forward wave u [√(N·W)... see docs]
    wave: Pair | None = None
    # cumulative wave energy sent so far [J]
    wave_energy_J: float | None = None
    # bilateral tdpa coupling only (absent otherwise): energy the master port has put into
    # the channel so far, E_in^M [J] (non-decreasing; common/tdpa.py)
    tdpa_energy_J: float | None = None


class SlaveState(NamedTuple):
    """Slave → master, once per tick: the slave's state, contact force and estimate Ĥ."""

    seq: int
    boot: int
    t_sim_s: float
    t_send_ns: int
    x_m: Pair  # end-effector position x_s
    dx_mps: Pair  # end-effector velocity ẋ_s
    x_ref_m: Pair  # impedance reference x_m
    f_e_N: Pair  # contact force measured on the patient
    H_hat_kg: Pair  # inertia estimate Ĥ
    q_rad: Pair  # joint angles of the slave arm (closed-form IK)
    safety: str  # one of SAFETY_STATES
    master_seq: int  # seq of the master sample last applied, -1 before the first
    # bilateral wave coupling only (absent otherwise): the backward wave v
    wave: Pair | None = None
    # cumulative wave energy sent so far [J]
    wave_energy_J: float | None = None
    # bilateral tdpa coupling only (absent otherwise): energy the slave port has put into
    # the channel so far, E_in^S [J]
    tdpa_energy_J: float | None = None


class Start(NamedTuple):
    """Realtime: the master announces when tick 0 is (wall clock) and the tick length."""

    epoch_ns: int  # tick 0 [ns since the Unix epoch, master's clock]
    dt_ns: int  # tick length [ns]
    n_ticks: int  # ticks in the run


class Grant(NamedTuple):
    """Lockstep: the relay allows a site to finish tick `tick`, and hands it the states its
    channel delivers at that tick (one message per site per tick); `delivered` is the running
    count of state messages delivered to that site so far."""

    tick: int
    delivered: int
    # (payload, attachment) of each state delivered at this tick, in delivery order
    states: tuple[tuple[bytes, bytes | None], ...] | None = None


class Hello(NamedTuple):
    """The start handshake (every process, before tick 0, and in reply to a newcomer): who
    it is, a fresh nonce, the nonces of the others it has seen (`echo`, role -> nonce), and
    whether its own handshake is complete. Signed like a state sample when the session has
    keys (telerehab_runtime/control_auth.py)."""

    role: str  # master, slave or netem
    boot: int  # sender start time [ns]; a site's boot is the boot of its state samples
    nonce: bytes  # NONCE_BYTES random bytes, new for every process
    echo: dict[str, bytes]  # role -> the nonce of that process's hello last seen
    done: bool  # this process has every hello it needs
    auth: bool  # whether this process signs its messages
    key_ids: dict[str, str]  # "session_key"/"relay_key" -> key id (never the keys)
    # a site's run: (n_ticks, dt_ns), checked against the other site's before tick 0; the
    # relay sends none (absent on the wire)
    run: tuple[int, int] | None = None


NONCE_BYTES = 16
_KEY_ID_NAMES = ("session_key", "relay_key")


class Telemetry(NamedTuple):
    """A batch of a process's trace rows (and what happened meanwhile), for viewers such as
    `telerehab viz`; best effort, never used for control."""

    role: str  # master | slave | netem
    boot: int  # sender start time [ns since the Unix epoch]
    seq: int  # batch counter of this sender, +1 per batch
    tick: int  # tick index of the first row
    columns: tuple[str, ...]  # names of the row values (the trace columns, with units)
    rows: bytes  # float64 little-endian, row-major: len(columns) values per row
    # the wall clock at each row's tick start [int64 LE ns since the Unix epoch] (realtime)
    wall_ns: bytes | None = None
    # (t_sim_s, text, level) of what happened since the last batch (safety transitions, ...)
    events: tuple[tuple[float, str, str], ...] | None = None
    # netem: (direction, tc netem words) of the current settings
    settings: tuple[tuple[str, str], ...] | None = None
    # the sender's last batch: it is about to leave the session
    final: bool | None = None


# a grant carries the states it delivers, so it may be larger than one state [bytes]
MAX_GRANT_BYTES = 1 << 20
# a telemetry batch carries up to this many rows of up to MAX_TELEMETRY_COLUMNS values
MAX_TELEMETRY_ROWS = 1000
MAX_TELEMETRY_COLUMNS = 64
MAX_TELEMETRY_BYTES = 1 << 20
EVENT_LEVELS = ("INFO", "WARN", "ERROR")

# Per-field validators. Each returns the value in its record form or raises ProtocolError;
# the fast path (well-formed input) is one type test and one chained comparison, which also
# rejects NaN (every comparison with NaN is false); failures take the slow path that names
# the precise reason.
_INT_MAX = 2**63 - 1


def _type_name(value: Any) -> str:
    """The type of a decoded value as a sender knows it (msgpack arrays decode as tuples)."""
    return "list" if type(value) is tuple else type(value).__name__


def _as_float(name: str, value: Any) -> float:
    if type(value) is float:
        return value
    if type(value) is int:
        return float(value)
    raise ProtocolError("wrong_type", f"{name} must be a number, got {_type_name(value)}")


def _bad_number(name: str, value: float, limit: float, low: float) -> ProtocolError:
    if not math.isfinite(value):
        return ProtocolError("not_finite", f"{name} = {value!r}")
    return ProtocolError("out_of_range", f"{name} = {value!r} outside [{low:g}, {limit:g}]")


def _pair(name: str, limit: float) -> Callable[[Any], Pair]:
    """Two finite numbers, each of magnitude <= limit (a msgpack array, decoded as a tuple)."""
    low = -limit

    def check(value: Any) -> Pair:
        if type(value) is tuple and len(value) == 2:
            a, b = value
            if type(a) is float and type(b) is float and low <= a <= limit and low <= b <= limit:
                return value
            a, b = _as_float(name, a), _as_float(name, b)
            for x in (a, b):
                if not low <= x <= limit:
                    raise _bad_number(name, x, limit, low)
            return a, b
        raise ProtocolError("wrong_type", f"{name} must be a list of 2 numbers")

    return check


def _number(name: str, low: float, high: float) -> Callable[[Any], float]:
    def check(value: Any) -> float:
        if type(value) is not float:
            value = _as_float(name, value)
        if low <= value <= high:
            return value
        raise _bad_number(name, value, high, low)

    return check


def _integer(name: str, low: int) -> Callable[[Any], int]:
    def check(value: Any) -> int:
        if type(value) is int and low <= value <= _INT_MAX:
            return value
        if type(value) is not int:
            raise ProtocolError("wrong_type", f"{name} must be an integer, got {_type_name(value)}")
        raise ProtocolError("out_of_range", f"{name} = {value!r}")

    return check


def _choice(name: str, allowed: tuple[str, ...]) -> Callable[[Any], str]:
    def check(value: Any) -> str:
        if type(value) is str and value in allowed:
            return value
        raise ProtocolError("out_of_range", f"{name} must be one of {', '.join(allowed)}")

    return check


def _states(value: Any) -> tuple[tuple[bytes, bytes | None], ...]:
    """A list of [payload, attachment-or-nil] byte strings (the states a grant delivers)."""
    if type(value) is not tuple:
        raise ProtocolError("wrong_type", "states must be a list of [payload, attachment]")
    out = []
    for item in value:
        if type(item) is not tuple or len(item) != 2 or type(item[0]) is not bytes:
            raise ProtocolError("wrong_type", "each state must be [payload bytes, attachment]")
        payload, att = item
        if att is not None and type(att) is not bytes:
            raise ProtocolError("wrong_type", "an attachment must be bytes or nil")
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise ProtocolError("oversized", f"a delivered state of {len(payload)} bytes")
        out.append((payload, att))
    return tuple(out)


def _names(value: Any) -> tuple[str, ...]:
    """Column names: 1-64 short strings."""
    if (
        type(value) is not tuple
        or not 0 < len(value) <= MAX_TELEMETRY_COLUMNS
        or not all(type(v) is str and 0 < len(v) <= 64 for v in value)
    ):
        raise ProtocolError("wrong_type", f"columns must be 1-{MAX_TELEMETRY_COLUMNS} names")
    return value


def _blob(name: str) -> Callable[[Any], bytes]:
    def check(value: Any) -> bytes:
        if type(value) is not bytes or len(value) % 8:
            raise ProtocolError("wrong_type", f"{name} must be bytes of 8-byte values")
        return value

    return check


def _events(value: Any) -> tuple[tuple[float, str, str], ...]:
    """(t_s, text, level) triples."""
    if type(value) is not tuple or len(value) > MAX_TELEMETRY_ROWS:
        raise ProtocolError("wrong_type", "events must be a list of [t_s, text, level]")
    out = []
    for item in value:
        if type(item) is not tuple or len(item) != 3:
            raise ProtocolError("wrong_type", "each event must be [t_s, text, level]")
        t, text, level = item
        t = _number("events.t_s", 0.0, 1e9)(t)
        if type(text) is not str or len(text) > 500 or level not in EVENT_LEVELS:
            raise ProtocolError("wrong_type", "an event's text is a string, its level one of "
                                + ", ".join(EVENT_LEVELS))  # fmt: skip
        out.append((t, text, level))
    return tuple(out)


def _settings(value: Any) -> tuple[tuple[str, str], ...]:
    if type(value) is not tuple or not all(
        type(i) is tuple and len(i) == 2 and i[0] in DIRECTIONS and type(i[1]) is str for i in value
    ):
        raise ProtocolError("wrong_type", "settings must be a list of [direction, text]")
    return value


def _flag(value: Any) -> bool:
    if type(value) is not bool:
        raise ProtocolError("wrong_type", "a flag must be true or false")
    return value


def _nonce(value: Any) -> bytes:
    if type(value) is bytes and len(value) == NONCE_BYTES:
        return value
    raise ProtocolError("wrong_type", f"nonce must be {NONCE_BYTES} bytes")


def _echo(value: Any) -> dict[str, bytes]:
    if type(value) is not dict:
        raise ProtocolError("wrong_type", "echo must be a map of role -> nonce")
    for role, nonce in value.items():
        if role not in ROLES:
            raise ProtocolError("out_of_range", f"echo: unknown role {role!r}")
        _nonce(nonce)
    return value


def _key_ids(value: Any) -> dict[str, str]:
    if type(value) is not dict:
        raise ProtocolError("wrong_type", "key_ids must be a map of name -> key id")
    for name, ident in value.items():
        if name not in _KEY_ID_NAMES:
            raise ProtocolError("out_of_range", f"key_ids: unknown name {name!r}")
        if type(ident) is not str or not 1 <= len(ident) <= 16:
            raise ProtocolError("wrong_type", "a key id must be a short string")
    return value


_run_ticks, _run_dt = _integer("run.n_ticks", 0), _integer("run.dt_ns", 1)


def _run_shape(value: Any) -> tuple[int, int]:
    """[n_ticks, dt_ns] of a site's run."""
    if type(value) is not tuple or len(value) != 2:
        raise ProtocolError("wrong_type", "run must be [n_ticks, dt_ns]")
    return _run_ticks(value[0]), _run_dt(value[1])


# magnitude limits: far beyond anything physical, tight enough to stop garbage
_VALIDATORS: dict[str, Callable[[Any], Any]] = {
    "seq": _integer("seq", 0),
    "boot": _integer("boot", 0),
    "t_send_ns": _integer("t_send_ns", 0),
    "master_seq": _integer("master_seq", -1),
    "tick": _integer("tick", 0),
    "epoch_ns": _integer("epoch_ns", 0),
    "dt_ns": _integer("dt_ns", 1),
    "n_ticks": _integer("n_ticks", 0),
    "delivered": _integer("delivered", 0),
    "t_sim_s": _number("t_sim_s", 0.0, 1e9),
    "q_rad": _pair("q_rad", 1e3),
    "dq_radps": _pair("dq_radps", 1e4),
    "qd_rad": _pair("qd_rad", 1e3),
    "x_m": _pair("x_m", 1e2),
    "dx_mps": _pair("dx_mps", 1e3),
    "ddx_mps2": _pair("ddx_mps2", 1e6),
    "x_ref_m": _pair("x_ref_m", 1e2),
    "f_e_N": _pair("f_e_N", 1e5),
    "H_hat_kg": _pair("H_hat_kg", 1e6),
    "safety": _choice("safety", SAFETY_STATES),
    "states": _states,
    "wave": _pair("wave", 1e6),
    "wave_energy_J": _number("wave_energy_J", 0.0, 1e15),
    "role": _choice("role", ROLES),
    "nonce": _nonce,
    "echo": _echo,
    "done": _flag,
    "auth": _flag,
    "key_ids": _key_ids,
    "run": _run_shape,
    "columns": _names,
    "rows": _blob("rows"),
    "wall_ns": _blob("wall_ns"),
    "events": _events,
    "settings": _settings,
    "final": _flag,
    "tdpa_energy_J": _number("tdpa_energy_J", 0.0, 1e15),
}
# fields a record may leave out (None when absent; encode omits them when None)
_OPTIONAL = frozenset(
    {
        "wave",
        "wave_energy_J",
        "tdpa_energy_J",
        "states",
        "wall_ns",
        "events",
        "settings",
        "final",
        "run",
    }
)

_RECORDS: dict[str, type] = {
    "master_state": MasterState,
    "slave_state": SlaveState,
    "grant": Grant,
    "start": Start,
    "telemetry": Telemetry,
    "hello": Hello,
}
_KIND_OF: dict[type, str] = {v: k for k, v in _RECORDS.items()}
_SCHEMAS = {
    kind: tuple((name, _VALIDATORS[name]) for name in rec._fields if name not in _OPTIONAL)
    for kind, rec in _RECORDS.items()
}
_OPTIONAL_OF = {
    kind: tuple((name, _VALIDATORS[name]) for name in rec._fields if name in _OPTIONAL)
    for kind, rec in _RECORDS.items()
}
_OPTIONAL_NAMES = {
    rec: tuple(name for name in rec._fields if name in _OPTIONAL) for rec in _RECORDS.values()
}

_packer = msgpack.Packer(use_bin_type=True)


def encode(msg: NamedTuple) -> bytes:
    """One record as msgpack bytes (pairs are tuples, which msgpack packs as arrays)."""
    record = type(msg)
    body: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": _KIND_OF[record]}
    body.update(zip(record._fields, msg, strict=True))
    for name in _OPTIONAL_NAMES.get(record, ()):
        if body[name] is None:
            del body[name]
    return _packer.pack(body)


def _unpack(payload: bytes | bytearray | memoryview) -> Any:
    """msgpack to Python, or ProtocolError("undecodable"); arrays as tuples (a valid pair is
    then already in its record form)."""
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=False)
    except (ValueError, msgpack.UnpackException, TypeError) as exc:
        raise ProtocolError("undecodable", type(exc).__name__) from None


def decode(payload: bytes | bytearray | memoryview, expect: type | None = None) -> Any:
    """Validate and decode one payload; raise ProtocolError naming the failed check."""
    limit = MAX_GRANT_BYTES if expect is Grant else MAX_PAYLOAD_BYTES
    if expect is Telemetry:
        limit = MAX_TELEMETRY_BYTES
    if len(payload) > limit:
        raise ProtocolError("oversized", f"{len(payload)} bytes > {limit}")
    body = _unpack(payload)
    if type(body) is not dict:
        raise ProtocolError("not_a_map", _type_name(body))
    version = body.get("v")
    if version != SCHEMA_VERSION or type(version) is not int:
        raise ProtocolError("bad_version", f"v = {version!r}, this build speaks {SCHEMA_VERSION}")
    kind = body.get("kind")
    record = _RECORDS.get(kind) if type(kind) is str else None
    if record is None or (expect is not None and record is not expect):
        want = _KIND_OF[expect] if expect is not None else "a known kind"
        raise ProtocolError("wrong_kind", f"kind = {kind!r}, expected {want}")
    try:
        values = [check(body[name]) for name, check in _SCHEMAS[kind]]
    except KeyError as exc:
        raise ProtocolError("missing_field", str(exc.args[0])) from None
    for name, check in _OPTIONAL_OF[kind]:
        value = body.get(name)
        values.append(None if value is None else check(value))
    if record is Telemetry:
        _check_shape(values)
    return record._make(values)


def _check_shape(values: list[Any]) -> None:
    """A telemetry batch's rows are whole rows, and its wall clock has one value per row."""
    columns, rows, wall_ns = values[4], values[5], values[6]
    n, extra = divmod(len(rows), 8 * len(columns))
    if extra or n > MAX_TELEMETRY_ROWS:
        raise ProtocolError("bad_shape", f"{len(rows)} bytes are not whole rows of {columns}")
    if wall_ns is not None and len(wall_ns) != 8 * n:
        raise ProtocolError("bad_shape", "wall_ns must have one value per row")


# --- receiving -----------------------------------------------------------------------------


class Inbox:
    """Where a site's peer samples arrive: validate, de-duplicate, keep the newest.

    Receivers treat the link as unreliable: the newest sample (highest (boot, seq)) wins; a
    sample equal to the newest is a duplicate, an older one is stale (reordered or replayed).
    Every payload offered is counted exactly once: accepted, or dropped under one reason.
    """

    __slots__ = (
        "_max_age_ns",
        "_record",
        "_verify",
        "accepted",
        "arrived",
        "drops",
        "latency_ms",
        "latest",
    )

    def __init__(
        self,
        record: type,
        verify: Callable[[bytes, bytes | None], tuple[int, int]] | None = None,
        max_age_ns: int | None = None,
    ) -> None:
        self._record = record
        self._max_age_ns = max_age_ns
        self._verify = verify
        self.latest: Any = None
        self.arrived = 0
        self.accepted = 0
        self.drops: Counter[str] = Counter()
        # latency of every valid arrival: receiver clock - t_send_ns [ms]
        self.latency_ms = array("d")

    def set_verifier(self, verify: Callable[[bytes, bytes | None], tuple[int, int]]) -> None:
        """Authenticate every payload first: `verify` returns the authenticated (boot, seq) or
        raises AuthError; the payload's own boot and seq must then match them."""
        self._verify = verify

    def offer(self, payload: bytes, now_ns: int, attachment: bytes | None = None) -> bool:
        """Take one payload; True when it became the newest sample."""
        return self.offer_record(self.check(payload, attachment), now_ns)

    def check(self, payload: bytes, attachment: bytes | None = None) -> Any:
        """Authenticate and decode one payload without taking it: its record, or the
        ProtocolError it is dropped for. It touches no counter: a receiving thread checks
        while the control thread takes (`offer_record`)."""
        try:
            ids = self._verify(payload, attachment) if self._verify is not None else None
            msg = decode(payload, self._record)
        except ProtocolError as exc:
            return exc
        if ids is not None and ids != (msg.boot, msg.seq):
            return ProtocolError("auth_mismatch", f"signed {ids}, carries {(msg.boot, msg.seq)}")
        return msg

    def offer_record(self, msg: Any, now_ns: int) -> bool:
        """Take one checked payload (`check`: a record or the error it is dropped for) or a
        record that never crossed a wire (the in-process engine's, made by the peer core
        itself); `offer` is exactly `offer_record(check(payload))`."""
        self.arrived += 1
        if isinstance(msg, ProtocolError):
            self.drops[msg.reason] += 1
            return False
        return self._take(msg, now_ns)

    def _take(self, msg: Any, now_ns: int) -> bool:
        """The checks after decoding: age, ordering, duplicates; count it, keep the newest."""
        # the link's latency counts every valid arrival, late (stale) ones included
        age_ns = now_ns - msg.t_send_ns
        self.latency_ms.append(age_ns * 1e-6)
        if self._max_age_ns is not None and age_ns > self._max_age_ns:
            self.drops["too_old"] += 1
            return False
        latest = self.latest
        if latest is not None:
            if msg.boot == latest.boot:
                if msg.seq == latest.seq:
                    self.drops["duplicate"] += 1
                    return False
                if msg.seq < latest.seq:
                    self.drops["stale"] += 1
                    return False
            elif msg.boot < latest.boot:
                self.drops["stale"] += 1
                return False
        self.latest = msg
        self.accepted += 1
        return True

    def drain_latency(self) -> array[float]:
        """Take the latency samples recorded so far and forget them (a long live run keeps
        none in memory). Safe while another thread offers: only the samples taken are
        removed, each array operation being atomic under the GIL."""
        n = len(self.latency_ms)
        taken = self.latency_ms[:n]
        del self.latency_ms[:n]
        return taken

    def counters(self) -> dict[str, Any]:
        """arrived, accepted and the drops by reason, for metrics.json."""
        return {"arrived": self.arrived, "accepted": self.accepted, "rejected": dict(self.drops)}


# --- the telemetry sync (a site leaving, and the viewer bridge) --------------------------

# the bridge remembers at most this many missing batch numbers per sender [batches]
MAX_MISSING_BATCHES = 1024


def encode_sync_query(role: str, boot: int, since: int) -> bytes:
    """A site's `telemetry_sync` query: which of my batches from `since` on do you lack?"""
    return msgpack.packb([role, boot, since])


def decode_sync_query(payload: bytes) -> tuple[str, int, int | None]:
    """(role, boot, since) of a sync query; `since` is None in the two-element form."""
    body = _unpack(payload)
    if type(body) is not tuple or len(body) not in (2, 3):
        raise ProtocolError("wrong_type", "expected [role, boot] or [role, boot, since]")
    role, boot, *rest = body
    since = rest[0] if rest else None
    if type(role) is not str or type(boot) is not int or not (since is None or type(since) is int):
        raise ProtocolError("wrong_type", "expected [role: str, boot: int, since: int]")
    return role, boot, since


def encode_sync_reply(newest: int, missing: tuple[int, ...] | list[int]) -> bytes:
    """The bridge's answer: the newest seq it holds (-1: none) and the older ones it lacks."""
    return msgpack.packb([newest, list(missing)])


def decode_sync_reply(payload: bytes) -> tuple[int, tuple[int, ...]]:
    """(newest, missing) of a sync reply; a bare int (an older bridge) has none missing."""
    body = _unpack(payload)
    if type(body) is int:
        return body, ()
    if (
        type(body) is not tuple
        or len(body) != 2
        or type(body[0]) is not int
        or type(body[1]) is not tuple
        or not all(type(s) is int for s in body[1])
    ):
        raise ProtocolError("wrong_type", "expected [newest: int, missing: [int]]")
    return body[0], body[1]


def lacking_batches(kept: dict[int, Any], newest: int, missing: tuple[int, ...]) -> list[int]:
    """Of the batches a sender still keeps (by seq), those a sync reply says the bridge does
    not hold: the missing ones and every one after its newest, oldest first."""
    return sorted({s for s in missing if s in kept} | {s for s in kept if s > newest})


class SeqWindow:
    """Which batches of one sender (one boot) a receiver holds: the newest seq and the older
    ones not seen (at most MAX_MISSING_BATCHES, the newest of them). Pure; not thread-safe."""

    __slots__ = ("missing", "newest")

    def __init__(self, first: int) -> None:
        self.newest = first
        self.missing: set[int] = set()

    def take(self, seq: int) -> bool:
        """Note one arrival: True if it is new (the next one, a later one or one of the
        missing), False for a duplicate (or one older than the window remembers)."""
        if seq > self.newest:
            self.missing.update(range(max(self.newest + 1, seq - MAX_MISSING_BATCHES), seq))
            self.newest = seq
            if len(self.missing) > MAX_MISSING_BATCHES:
                self.missing = set(sorted(self.missing)[-MAX_MISSING_BATCHES:])
            return True
        if seq in self.missing:
            self.missing.discard(seq)
            return True
        return False

    def lacking(self, since: int | None) -> tuple[int, tuple[int, ...]]:
        """The sync reply: (newest, the missing seqs from `since` on, oldest first)."""
        if since is None:
            return self.newest, ()
        return self.newest, tuple(sorted(s for s in self.missing if s >= since))
