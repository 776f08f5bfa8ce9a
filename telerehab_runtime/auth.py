"""End-to-end HMAC-SHA256 message authentication with a pre-shared per-session key.

Wire format (version 1)
=======================

The payload stays a plain msgpack map; the MAC travels in the Zenoh *attachment*, which a
relay forwards unchanged together with the payload bytes. The attachment is exactly 52
bytes::

    offset  size  field
    0       4     magic   b"TRH1" (0x54 0x52 0x48 0x31)
    4       8     boot    unsigned 64-bit big-endian: sender start time in ns
    12      8     seq     unsigned 64-bit big-endian: per-sender message counter
    20      32    tag     HMAC-SHA256(key, mac_input)

    mac_input = b"telerehab-mac-v1" 0x00
                session (UTF-8)     0x00
                sender_key_expr (UTF-8) 0x00
                boot (8 B big-endian) seq (8 B big-endian)
                payload bytes (the exact Zenoh payload, any length)

``key`` is the 32-byte session key (64 hex digits in the key file). ``session`` is the
session name S. ``sender_key_expr`` is the key expression the SENDER published on, e.g.
``telerehab/S/m2s/tx``; a receiver that got the sample on ``telerehab/S/m2s/rx`` (through
the relay) maps the trailing ``/rx`` back to ``/tx`` before verifying
(:func:`sender_key_expr`). Because the key expression is under the MAC, a message signed
for one direction (``m2s``) is rejected in the other (``s2m``): no reflection. None of the
strings may contain a NUL byte, so the 0x00 separators make the encoding unambiguous.

Through a relay that holds the relay key (see "Two keys" below) the sites send an 84-byte
attachment instead: magic ``b"TRH2"``, the same boot, seq and session-key tag, then a second
32-byte *hop tag* over the same mac_input with the relay key. The relay checks the hop tag
(so a stranger cannot feed its lockstep clock or fill its queues) and forwards payload and
attachment unchanged; it cannot make the session-key tag, so it still cannot forge or alter
a state sample. The receiving site checks both tags.

Receiver checks, in this order (each failure raises ``AuthError`` with ``.reason``):

1. attachment absent or empty                      -> ``auth_missing``
2. length/magic not 52/b"TRH1" (or 84/b"TRH2")     -> ``auth_malformed``
3. tag mismatch (constant-time compare)            -> ``auth_bad_mac``
4. replay window (below)                           -> ``auth_replay``

The window is updated only after the MAC checks out, so forged traffic cannot move it.
After decoding the payload the receiver calls :meth:`Verifier.check_payload_ids` to make
sure the payload's own ``boot``/``seq`` equal the authenticated ones (``auth_mismatch``);
the payload is decoded elsewhere (messages module), which is why this is a separate step.

Anti-replay (as IPsec's sliding bitmap, RFC 4303 §3.4.3), one :class:`Verifier` per
incoming stream: within one ``boot``, a ``seq`` above the highest seen is accepted and
slides the window; a ``seq`` inside the window (``highest - seq < window``) is accepted
once; an older or already-seen ``seq`` is rejected. A larger ``boot`` (the sender restarted)
starts a fresh window; a smaller ``boot`` is a replay of an earlier run. Limitation: a
fresh Verifier (the receiver restarted) accepts any first ``boot``, so a message captured
earlier in the same session could be replayed once until the live sender's next message
arrives (a larger boot then resets the window and every older boot is rejected). Pass
``min_boot`` (e.g. a boot the receiver persisted) to close that gap; a new key per session
makes captures from other sessions worthless anyway.

Cost (Python 3.11, 2-vCPU VM, ~100 B payload): sign ~1.5 µs, verify ~2.2 µs per message.

Two keys
========

The *session key* (bare 64 hex digits in its file) is end to end: only the master and the
slave hold it. The *relay key* (``relay:`` + 64 hex digits) is held by the relay and the
operator; the sites derive it from the session key (:func:`derive_relay_key`, one-way HMAC),
so a relay key never reveals the session key. The relay key signs the control plane the
relay takes part in (grants, its queries and replies, its handshake, the hop tag).

Key loading (:func:`read_key_file`, :func:`load_key`, :func:`load_relay_key`,
:func:`load_operator_key`, :func:`write_key_file`, :func:`write_key_pair`) is the only I/O
here; everything else is pure (no clock, no zenoh).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import stat
import struct
from collections.abc import Mapping

from common.errors import AuthError, ConfigError

_log = logging.getLogger(__name__)

MAGIC = b"TRH1"
# the same fields and a second tag made with the relay key (sites sending through a relay)
MAGIC_HOP = b"TRH2"
DOMAIN = b"telerehab-mac-v1\x00"
KEY_BYTES = 32
TAG_BYTES = 32
ATTACHMENT_BYTES = 4 + 8 + 8 + TAG_BYTES  # 52
HOP_ATTACHMENT_BYTES = ATTACHMENT_BYTES + TAG_BYTES  # 84
DEFAULT_ENV_VAR = "TELEREHAB_KEY"
RELAY_ENV_VAR = "TELEREHAB_RELAY_KEY"
# a relay key file holds this prefix and 64 hex digits (a session key file: the digits only)
RELAY_PREFIX = "relay:"
_RELAY_DERIVATION = b"telerehab-relay-key-v1"
_KEY_ID_DOMAIN = b"telerehab-key-id-v1\x00"
_U64_MAX = (1 << 64) - 1

_HEADER = struct.Struct(">4sQQ")  # magic, boot, seq: the first 20 bytes
_IDS = struct.Struct(">QQ")  # boot, seq as they enter the MAC


# ---------------------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------------------


def generate_key() -> str:
    """Return a fresh 32-byte key as 64 lowercase hex digits (the key-file format)."""
    return secrets.token_hex(KEY_BYTES)


def parse_key(text: str, source: str) -> bytes:
    """Decode a hex key (surrounding whitespace ignored); `source` names it in errors."""
    cleaned = text.strip()
    if not cleaned:
        raise ConfigError(f"{source}: the key is empty (expected {2 * KEY_BYTES} hex digits)")
    try:
        key = bytes.fromhex(cleaned)
    except ValueError:
        raise ConfigError(
            f"{source}: the key is not hexadecimal (expected {2 * KEY_BYTES} hex digits, "
            "as written by `telerehab keygen`)"
        ) from None
    if len(key) != KEY_BYTES:
        raise ConfigError(
            f"{source}: the key is {len(key)} bytes, expected {KEY_BYTES} "
            f"({2 * KEY_BYTES} hex digits)"
        )
    return key


def derive_relay_key(session_key: bytes) -> bytes:
    """The relay key of a session key: HMAC-SHA256(session_key, "telerehab-relay-key-v1").
    One way: a relay key holder learns nothing about the session key."""
    return hmac.new(bytes(session_key), _RELAY_DERIVATION, hashlib.sha256).digest()


def key_id(key: bytes) -> str:
    """A short public name of a key (8 hex digits of a domain-separated SHA-256), to tell
    keys apart in ready lines, logs and metrics without revealing them."""
    return hashlib.sha256(_KEY_ID_DOMAIN + bytes(key)).hexdigest()[:8]


def _split_kind(text: str) -> tuple[str, str]:
    """("relay", hex) for a relay key text, ("session", hex) otherwise."""
    cleaned = text.strip()
    if cleaned.lower().startswith(RELAY_PREFIX):
        return "relay", cleaned[len(RELAY_PREFIX) :]
    return "session", cleaned


def _read_key_text(path: str) -> str:
    """The text of a key file; warn (do not refuse) when group or others can access it."""
    try:
        mode = os.stat(path).st_mode
        with open(path, encoding="ascii", errors="strict") as f:
            text = f.read(4096)
    except FileNotFoundError:
        raise ConfigError(f"key file {path!r} does not exist") from None
    except UnicodeDecodeError:
        raise ConfigError(f"key file {path!r}: the key is not hexadecimal text") from None
    except OSError as e:
        raise ConfigError(f"key file {path!r} cannot be read: {e.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        _log.warning(
            "key file %r has mode %o: group/others can access it; run `chmod 600 %s`",
            path,
            stat.S_IMODE(mode),
            path,
        )
    return text


def read_key_file(path: str) -> bytes:
    """Read a session key file (a relay key file here is a ConfigError naming it)."""
    kind, text = _split_kind(_read_key_text(path))
    if kind == "relay":
        raise ConfigError(
            f"key file {path!r} holds a relay key: the sites need the session key "
            "(the file `telerehab keygen --out` wrote)"
        )
    return parse_key(text, f"key file {path!r}")


def read_relay_key_file(path: str) -> bytes:
    """Read a relay key file (``relay:`` + hex); a session key here is a ConfigError: the
    relay must never hold it."""
    kind, text = _split_kind(_read_key_text(path))
    if kind != "relay":
        raise ConfigError(
            f"key file {path!r} holds a session key, which the relay must not have: give "
            "it the relay key (`telerehab keygen --relay-of SESSION_KEY_FILE`)"
        )
    return parse_key(text, f"key file {path!r}")


def load_key(
    path: str | None = None,
    env_var: str = DEFAULT_ENV_VAR,
    environ: Mapping[str, str] | None = None,
) -> bytes | None:
    """Return the session key from `path` if given, else from `env_var`, else None.

    A given but unreadable or malformed source is a ConfigError naming it; there is no
    silent fallback from a bad file to the environment.
    """
    if path is not None:
        return read_key_file(path)
    env = os.environ if environ is None else environ
    text = env.get(env_var)
    if text is None or not text.strip():
        return None
    if _split_kind(text)[0] == "relay":
        raise ConfigError(
            f"environment variable {env_var} holds a relay key: the sites need the session key"
        )
    return parse_key(text, f"environment variable {env_var}")


def load_relay_key(
    path: str | None = None,
    env_var: str = RELAY_ENV_VAR,
    environ: Mapping[str, str] | None = None,
) -> bytes | None:
    """The relay's key from `path` if given, else from `env_var` (both ``relay:`` + hex),
    else None. A session key is refused (the relay must not hold it)."""
    if path is not None:
        return read_relay_key_file(path)
    env = os.environ if environ is None else environ
    text = env.get(env_var)
    if text is None or not text.strip():
        return None
    kind, digits = _split_kind(text)
    if kind != "relay":
        raise ConfigError(
            f"environment variable {env_var} must hold a relay key ({RELAY_PREFIX}<64 hex "
            "digits>, as in the relay key file), not a session key"
        )
    return parse_key(digits, f"environment variable {env_var}")


def load_operator_key(
    path: str | None = None, environ: Mapping[str, str] | None = None
) -> bytes | None:
    """The relay key an operator signs `netem set`/`stats` with: from `path` (a relay key
    file, or a session key file it is derived from), else $TELEREHAB_RELAY_KEY, else derived
    from $TELEREHAB_KEY, else None."""
    if path is not None:
        kind, text = _split_kind(_read_key_text(path))
        key = parse_key(text, f"key file {path!r}")
        return key if kind == "relay" else derive_relay_key(key)
    relay = load_relay_key(None, RELAY_ENV_VAR, environ)
    if relay is not None:
        return relay
    session = load_key(None, DEFAULT_ENV_VAR, environ)
    return None if session is None else derive_relay_key(session)


def relay_key_text(relay_key: bytes) -> str:
    """The text of a relay key file (and of $TELEREHAB_RELAY_KEY)."""
    return RELAY_PREFIX + relay_key.hex()


def _create_private(path: str, text: str) -> None:
    """Write a new key file, mode 600; missing parent folders are made, mode 700."""
    try:
        parent = os.path.dirname(path)
        if parent:
            os.makedirs(parent, mode=0o700, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise ConfigError(f"key file {path!r} already exists; not overwriting it") from None
    except OSError as e:
        raise ConfigError(f"key file {path!r} cannot be created: {e.strerror}") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(text + "\n")


def write_key_pair(session_path: str, relay_path: str) -> tuple[str, str]:
    """Create a new session key file and its relay key file (mode 600, neither may exist);
    return their key ids."""
    for path in (session_path, relay_path):
        if os.path.lexists(path):
            raise ConfigError(f"key file {path!r} already exists; not overwriting it")
    key_hex = write_key_file(session_path)
    relay = derive_relay_key(bytes.fromhex(key_hex))
    _create_private(relay_path, relay_key_text(relay))
    return key_id(bytes.fromhex(key_hex)), key_id(relay)


def write_relay_key_file(path: str, session_key: bytes) -> str:
    """Create `path` (mode 600, must not exist) with the relay key of `session_key`; its id."""
    relay = derive_relay_key(session_key)
    _create_private(path, relay_key_text(relay))
    return key_id(relay)


def write_key_file(path: str, key_hex: str | None = None) -> str:
    """Create `path` (mode 600, must not exist) holding a new or given key; return the hex."""
    key_hex = generate_key() if key_hex is None else key_hex
    parse_key(key_hex, "key to write")
    _create_private(path, key_hex.strip())
    return key_hex


# ---------------------------------------------------------------------------------------
# MAC
# ---------------------------------------------------------------------------------------


def sender_key_expr(key_expr: str) -> str:
    """Map a received key expression to the one its sender published on (`.../rx` -> `.../tx`)."""
    if key_expr.endswith("/rx"):
        return key_expr[:-3] + "/tx"
    return key_expr


def _check_text(name: str, value: str) -> bytes:
    if "\x00" in value:
        raise ValueError(f"{name} must not contain NUL: {value!r}")
    return value.encode("utf-8")


class _MacContext:
    """HMAC states pre-keyed with the constant prefix (domain, session, key_expr)."""

    __slots__ = ("_base", "_by_key_expr", "_session")

    def __init__(self, key: bytes, session: str) -> None:
        if not isinstance(key, bytes | bytearray) or len(key) != KEY_BYTES:
            raise ConfigError(f"session key must be {KEY_BYTES} bytes")
        self._session = _check_text("session", session)
        self._base = hmac.new(bytes(key), DOMAIN + self._session + b"\x00", hashlib.sha256)
        self._by_key_expr: dict[str, hmac.HMAC] = {}

    def tag(self, key_expr: str, ids: bytes, payload: bytes | bytearray | memoryview) -> bytes:
        prefix = self._by_key_expr.get(key_expr)
        if prefix is None:
            if len(self._by_key_expr) >= 64:  # bounded: a peer cannot grow it without limit
                self._by_key_expr.clear()
            prefix = self._base.copy()
            prefix.update(_check_text("key_expr", key_expr) + b"\x00")
            self._by_key_expr[key_expr] = prefix
        h = prefix.copy()
        h.update(ids)
        h.update(payload)
        return h.digest()


class Signer:
    """Builds the attachment of each outgoing message of one session: 52 bytes (TRH1), or 84
    (TRH2) with a hop tag made with `hop_key` (the relay key) for a relay to check."""

    __slots__ = ("_hop", "_mac")

    def __init__(self, key: bytes, session: str, hop_key: bytes | None = None) -> None:
        self._mac = _MacContext(key, session)
        self._hop = _MacContext(hop_key, session) if hop_key is not None else None

    def attachment(
        self, key_expr: str, boot: int, seq: int, payload: bytes | bytearray | memoryview
    ) -> bytes:
        """Return MAGIC + boot + seq + tag (+ hop tag) for `payload` published on `key_expr`."""
        if not (0 <= boot <= _U64_MAX and 0 <= seq <= _U64_MAX):
            raise ValueError(f"boot and seq must be unsigned 64-bit, got {boot}, {seq}")
        ids = _IDS.pack(boot, seq)
        tag = self._mac.tag(key_expr, ids, payload)
        if self._hop is None:
            return MAGIC + ids + tag
        return MAGIC_HOP + ids + tag + self._hop.tag(key_expr, ids, payload)


class ReplayWindow:
    """The anti-replay window of one incoming stream (module docstring), by (boot, seq)."""

    __slots__ = ("_bitmap", "_boot", "_mask", "_top", "min_boot", "window")

    def __init__(self, window: int = 1024, *, min_boot: int = 0) -> None:
        if window < 1:
            raise ConfigError(f"replay window must be >= 1, got {window}")
        self.window = window
        self._mask = (1 << window) - 1
        # Boots below this are replays even before the first message (e.g. a boot persisted
        # by a restarted receiver, or the peer's boot learnt in the start handshake); 0
        # accepts any first boot.
        self.min_boot = min_boot
        self._boot: int | None = None
        self._top = 0  # highest seq accepted in the current boot
        self._bitmap = 0  # bit i set: seq (top - i) was accepted

    @property
    def boot(self) -> int | None:
        """The boot of the current window (None before the first accepted message)."""
        return self._boot

    @property
    def highest_seq(self) -> int | None:
        """The highest seq accepted in the current boot (None before the first)."""
        return None if self._boot is None else self._top

    def pin(self, boot: int) -> None:
        """From now on reject every boot below `boot` (it never lowers the minimum)."""
        self.min_boot = max(self.min_boot, boot)

    def accept(self, boot: int, seq: int) -> None:
        """Record (boot, seq) or raise AuthError('auth_replay')."""
        if boot < self.min_boot:
            raise AuthError("auth_replay", f"boot {boot} below the minimum {self.min_boot}")
        if self._boot is None or boot > self._boot:
            self._boot, self._top, self._bitmap = boot, seq, 1
            return
        if boot < self._boot:
            raise AuthError("auth_replay", f"boot {boot} older than current {self._boot}")
        if seq > self._top:
            self._bitmap = ((self._bitmap << (seq - self._top)) | 1) & self._mask
            self._top = seq
            return
        age = self._top - seq
        if age >= self.window:
            raise AuthError("auth_replay", f"seq {seq} is {age} behind {self._top}: too old")
        bit = 1 << age
        if self._bitmap & bit:
            raise AuthError("auth_replay", f"seq {seq} already seen")
        self._bitmap |= bit


def _split_attachment(
    attachment: bytes | bytearray | memoryview | None, need_hop: bool
) -> tuple[bytes, int, int]:
    """The attachment as bytes and its boot and seq, or AuthError (missing, malformed)."""
    if attachment is None or len(attachment) == 0:
        raise AuthError("auth_missing", "no attachment")
    n = len(attachment)
    if n not in (ATTACHMENT_BYTES, HOP_ATTACHMENT_BYTES):
        raise AuthError(
            "auth_malformed",
            f"attachment is {n} B, expected {ATTACHMENT_BYTES} or {HOP_ATTACHMENT_BYTES}",
        )
    att = bytes(attachment)
    magic, boot, seq = _HEADER.unpack_from(att)
    if magic != (MAGIC if n == ATTACHMENT_BYTES else MAGIC_HOP):
        raise AuthError("auth_malformed", f"bad magic {magic!r} for {n} B")
    if need_hop and n != HOP_ATTACHMENT_BYTES:
        raise AuthError("auth_missing", "no hop tag (a TRH1 attachment where TRH2 is due)")
    return att, boot, seq


def _check_tag(
    mac: _MacContext, key_expr: str, att: bytes, tag: bytes, payload: bytes | bytearray | memoryview
) -> None:
    try:
        expected = mac.tag(sender_key_expr(key_expr), att[4:20], payload)
    except ValueError:  # NUL in key_expr: nothing legitimate was signed for it
        raise AuthError("auth_bad_mac", "key expression contains NUL") from None
    if not hmac.compare_digest(expected, tag):
        boot, seq = _IDS.unpack_from(att, 4)
        raise AuthError("auth_bad_mac", f"tag mismatch (boot={boot}, seq={seq})")


class TagCheck:
    """The tag checks alone, no replay window: for requests whose freshness the caller
    judges itself (the relay's queries carry a timestamp and a nonce as boot and seq)."""

    __slots__ = ("_mac",)

    def __init__(self, key: bytes, session: str) -> None:
        self._mac = _MacContext(key, session)

    def check(
        self,
        key_expr: str,
        payload: bytes | bytearray | memoryview,
        attachment: bytes | bytearray | memoryview | None,
    ) -> tuple[int, int]:
        """(boot, seq) of an attachment whose TRH1 tag verifies, or AuthError."""
        att, boot, seq = _split_attachment(attachment, False)
        if len(att) != ATTACHMENT_BYTES:
            raise AuthError("auth_malformed", "a TRH2 attachment where TRH1 is due")
        _check_tag(self._mac, key_expr, att, att[20:52], payload)
        return boot, seq


class Verifier(ReplayWindow):
    """Checks attachments of one incoming stream and rejects replays with a seq window.

    With `hop_key` (a site receiving through a keyed relay) the attachment must be TRH2 and
    its hop tag must verify too; without, TRH1 and TRH2 are both accepted (the session-key
    tag is what counts).
    """

    __slots__ = ("_hop", "_mac")

    def __init__(
        self,
        key: bytes,
        session: str,
        window: int = 1024,
        *,
        min_boot: int = 0,
        hop_key: bytes | None = None,
    ) -> None:
        super().__init__(window, min_boot=min_boot)
        self._mac = _MacContext(key, session)
        self._hop = _MacContext(hop_key, session) if hop_key is not None else None

    def verify(
        self,
        key_expr: str,
        payload: bytes | bytearray | memoryview,
        attachment: bytes | bytearray | memoryview | None,
    ) -> tuple[int, int]:
        """Return (boot, seq) of an authentic, fresh message or raise AuthError.

        `key_expr` is the key the sample arrived on; `.../rx` is mapped to `.../tx`.
        The window is updated only after every tag checks out.
        """
        att, boot, seq = _split_attachment(attachment, self._hop is not None)
        _check_tag(self._mac, key_expr, att, att[20:52], payload)
        if self._hop is not None:
            _check_tag(self._hop, key_expr, att, att[52:84], payload)
        self.accept(boot, seq)
        return boot, seq

    @staticmethod
    def check_payload_ids(boot: int, seq: int, payload_boot: object, payload_seq: object) -> None:
        """Raise AuthError('auth_mismatch') unless the payload's boot/seq equal the MAC'd ones."""
        # type() check: True == 1 in Python, and a bool seq is not a valid seq.
        if (
            type(payload_boot) is not int
            or type(payload_seq) is not int
            or payload_boot != boot
            or payload_seq != seq
        ):
            raise AuthError(
                "auth_mismatch",
                f"payload boot/seq {payload_boot!r}/{payload_seq!r} != attachment {boot}/{seq}",
            )


class HopVerifier(ReplayWindow):
    """The relay's check of a site's TRH2 attachment: the hop tag (relay key) and the replay
    window. It cannot check the session-key tag; the receiving site does."""

    __slots__ = ("_hop",)

    def __init__(
        self, relay_key: bytes, session: str, window: int = 1024, *, min_boot: int = 0
    ) -> None:
        super().__init__(window, min_boot=min_boot)
        self._hop = _MacContext(relay_key, session)

    def verify(
        self,
        key_expr: str,
        payload: bytes | bytearray | memoryview,
        attachment: bytes | bytearray | memoryview | None,
    ) -> tuple[int, int]:
        """(boot, seq) of a message whose hop tag verifies and that is fresh, or AuthError."""
        att, boot, seq = _split_attachment(attachment, True)
        _check_tag(self._hop, key_expr, att, att[52:84], payload)
        self.accept(boot, seq)
        return boot, seq
