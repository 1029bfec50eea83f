"""MAVLink 2 signing: key files, signing what we send, and checking what we receive.

``load_key``/``write_key_file`` read and write key files (``passphrase: TEXT``, as
MAVProxy and Mission Planner derive a key, or ``key: HEX``); ``sign_outgoing`` makes a
pymavlink ``MAVLink`` object sign every frame with a timestamp that never falls behind the
clock; ``Verifier`` accepts only frames signed with the key, checking the signature before
the timestamp (pymavlink's own check does not) and refusing replays. docs/signing.md."""

from __future__ import annotations

import hashlib
import hmac
import itertools
import logging
import os
import secrets
import string
import time
from bisect import bisect_left, insort
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from swarm.wire.mavlink import Message, mavlink, message_name
from swarm.wire.rejects import RejectCounter

log = logging.getLogger(__name__)

KEY_LENGTH = 32
EPOCH = 1420070400
"""2015-01-01 00:00:00 UTC, the zero of signing timestamps."""
TICKS_PER_SECOND = 100_000
"""Signing timestamps count 10 us ticks."""
SIGNATURE_BLOCK = 13
"""Link id (1), timestamp (6), signature (6)."""
HEADER_V2 = 10
IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
MIN_PASSPHRASE = 8
PASSPHRASE_CHARACTERS = frozenset(string.printable) - frozenset(string.whitespace)

# Why a frame was refused (``Verifier.rejected`` counts them by these names).
UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad signature"
REPLAYED = "replayed"
STALE = "stale timestamp"
MALFORMED = "malformed"
REASONS = (UNSIGNED, BAD_SIGNATURE, REPLAYED, STALE, MALFORMED)


class SigningKeyError(ValueError):
    """A key file that cannot be used; the message names the file and what is wrong."""


# --------------------------------------------------------------------------------------
# Keys.


@dataclass(frozen=True)
class SigningKey:
    """A 32-byte MAVLink 2 secret key. ``source`` says where it came from (for messages);
    ``fingerprint`` identifies it without revealing it (compare two ends' fingerprints)."""

    secret: bytes = field(repr=False)
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes | bytearray) or len(self.secret) != KEY_LENGTH:
            size = len(self.secret) if isinstance(self.secret, bytes | bytearray) else "no"
            raise SigningKeyError(f"a signing key is {KEY_LENGTH} bytes, got {size}")
        object.__setattr__(self, "secret", bytes(self.secret))
        if not any(self.secret):
            raise SigningKeyError("an all-zero signing key means 'signing off' in MAVLink")

    @classmethod
    def from_passphrase(cls, passphrase: str, source: str = "") -> SigningKey:
        """SHA-256 of ``passphrase``: the key MAVProxy's ``signing key PASSPHRASE`` makes."""
        check_passphrase(passphrase)
        return cls(hashlib.sha256(passphrase.encode("ascii")).digest(), source)

    @property
    def fingerprint(self) -> str:
        """8 hex digits of a hash of the key: the same on both ends iff the keys are."""
        return hashlib.sha256(b"flowswarm signing key id:" + self.secret).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"SigningKey(fingerprint={self.fingerprint!r}, source={self.source!r})"


def check_passphrase(passphrase: str) -> None:
    """Raise SigningKeyError unless ``passphrase`` is usable (here and in MAVProxy)."""
    if not isinstance(passphrase, str) or len(passphrase) < MIN_PASSPHRASE:
        size = len(passphrase) if isinstance(passphrase, str) else 0
        raise SigningKeyError(
            f"the passphrase has {size} characters; use at least {MIN_PASSPHRASE} "
            "(swarm signing new makes a random one)"
        )
    bad = sorted(set(passphrase) - PASSPHRASE_CHARACTERS)
    if bad:
        raise SigningKeyError(
            f"the passphrase may hold only printable ASCII without spaces, not {''.join(bad)!r}"
        )


def parse_key_text(text: str, source: str = "<text>") -> SigningKey:
    """The key in the text of a key file (see the module docstring)."""
    found: list[tuple[int, str, str]] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, value = line.partition(":")
        name, value = name.strip().lower(), value.strip()
        if not sep or name not in ("passphrase", "key"):
            raise SigningKeyError(
                f"{source}:{number}: expected 'passphrase: TEXT' or 'key: 64 HEX DIGITS', "
                f"got {line[:40]!r}"
            )
        found.append((number, name, value))
    if not found:
        raise SigningKeyError(f"{source}: no key in the file ('passphrase: TEXT' expected)")
    if len(found) > 1:
        lines = ", ".join(str(number) for number, _, _ in found)
        raise SigningKeyError(f"{source}: one key per file, found {len(found)} (lines {lines})")
    number, name, value = found[0]
    try:
        if name == "passphrase":
            return SigningKey.from_passphrase(value, source)
        if len(value) != 2 * KEY_LENGTH or set(value.lower()) - set(string.hexdigits.lower()):
            raise SigningKeyError(
                f"the key must be {2 * KEY_LENGTH} hex digits, got {len(value)} characters"
            )
        return SigningKey(bytes.fromhex(value), source)
    except SigningKeyError as exc:
        raise SigningKeyError(f"{source}:{number}: {exc}") from None


def load_key(path: str | os.PathLike[str]) -> SigningKey:
    """The key in file ``path``; SigningKeyError says what is wrong with it.

    A file that others may read is used, with a warning.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
        mode = path.stat().st_mode
    except OSError as exc:
        raise SigningKeyError(
            f"cannot read signing key file {str(path)!r}: {exc.strerror}"
        ) from None
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise SigningKeyError(f"{path}: not a text key file (non-ASCII bytes)") from None
    key = parse_key_text(text, str(path))
    if mode & 0o077:
        log.warning("signing key file %s can be read by others (mode %o)", path, mode & 0o777)
    return key


def write_key_file(
    path: str | os.PathLike[str], passphrase: str | None = None, *, overwrite: bool = False
) -> SigningKey:
    """Write a key file (mode 0600) for ``passphrase``, or a random one (~190 bits)."""
    if passphrase is None:
        passphrase = secrets.token_urlsafe(24)
    key = SigningKey.from_passphrase(passphrase, str(path))
    text = f"# MAVLink 2 signing key. Keep this file private.\npassphrase: {passphrase}\n"
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise SigningKeyError(
            f"{path} exists already (swarm signing new --force replaces it)"
        ) from None
    except OSError as exc:
        raise SigningKeyError(
            f"cannot write signing key file {str(path)!r}: {exc.strerror}"
        ) from None
    with os.fdopen(fd, "w", encoding="ascii") as out:
        out.write(text)
    return key


def load_key_directory(directory: str | os.PathLike[str]) -> dict[str, SigningKey]:
    """Per-vehicle keys: every ``*.key`` file in ``directory``, by file stem (``1.key`` is
    boat 1's)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise SigningKeyError(f"{directory} is not a directory of key files")
    return {path.stem: load_key(path) for path in sorted(directory.glob("*.key"))}


# --------------------------------------------------------------------------------------
# Signing what we send.


def timestamp_now(clock: Callable[[], float] = time.time) -> int:
    """The signing timestamp of ``clock()`` (seconds since 1970): 10 us ticks since 2015."""
    return max(0, int((clock() - EPOCH) * TICKS_PER_SECOND))


class _ClockedSigning(mavlink.MAVLinkSigning):
    """pymavlink's signing state with a timestamp that never falls behind ``clock``."""

    def __init__(self, clock: Callable[[], float]):
        self._clock = clock
        self._timestamp = 0
        super().__init__()

    @property
    def timestamp(self) -> int:
        return max(self._timestamp, timestamp_now(self._clock))

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._timestamp = int(value)


def _not_checked_here(msgbuf: bytearray, system: int, component: int) -> bool:
    """Stands in for pymavlink's ``MAVLink.check_signature`` on a signing end. Its own
    records a stream's timestamp before verifying the signature (the record a forged
    far-future timestamp poisons) and logs every frame; this one says "not verified",
    so the frame goes on to the callback below, and ``get_signed()`` stays False."""
    return False


def _pass_up(mav: object, message_id: int) -> bool:
    """pymavlink's 'allow unsigned' callback, also asked about frames whose signature it
    did not accept: let every frame through; the Verifier of whoever reads them decides."""
    return True


_link_ids = itertools.count()


def next_link_id() -> int:
    """A link id for one more signed link of this process (0, 1, ..., 255, 255, ...)."""
    return min(next(_link_ids), 255)


def sign_outgoing(
    mav: mavlink.MAVLink,
    key: SigningKey,
    *,
    link_id: int | None = None,
    clock: Callable[[], float] = time.time,
) -> None:
    """Make ``mav`` (a pymavlink ``MAVLink``, e.g. ``connection.mav``) sign all it sends.

    Its own signature check is disabled (every frame is passed up): check received
    frames with a ``Verifier``.
    """
    if link_id is None:
        link_id = next_link_id()
    if not 0 <= link_id <= 255:
        raise ValueError(f"link_id must be in [0, 255], got {link_id}")
    signing = _ClockedSigning(clock)
    signing.secret_key = key.secret
    signing.sign_outgoing = True
    signing.link_id = link_id
    signing.allow_unsigned_callback = _pass_up
    mav.signing = signing
    mav.check_signature = _not_checked_here


# --------------------------------------------------------------------------------------
# Checking what we receive.


@dataclass
class _Stream:
    seen: list[int]  # the newest timestamps accepted, ascending, at most `window`
    floor: int  # nothing at or below this is accepted


def frame_bytes(frame: bytes | bytearray | Message) -> bytes:
    """The raw bytes of a frame, or of the frame a pymavlink message was decoded from."""
    if isinstance(frame, bytes | bytearray):
        return bytes(frame)
    return bytes(frame.get_msgbuf())


def signature_fields(frame: bytes) -> tuple[int, int, int, int, int] | None:
    """(link id, timestamp, system, component, message id) of a signed MAVLink 2 frame;
    None if it is not one."""
    if len(frame) < HEADER_V2 + 2 + SIGNATURE_BLOCK or frame[0] != mavlink.PROTOCOL_MARKER_V2:
        return None
    if not frame[2] & IFLAG_SIGNED:
        return None
    link_id = frame[-SIGNATURE_BLOCK]
    timestamp = int.from_bytes(frame[-12:-6], "little")
    message_id = frame[7] | frame[8] << 8 | frame[9] << 16
    return link_id, timestamp, frame[5], frame[6], message_id


class Verifier:
    """Accepts only frames signed with ``key``: ``check(frame)`` is None for an accepted
    frame, else the reason (one of REASONS). ``accepted`` and ``rejected`` (a Counter by
    reason) count them; with a ``logger``, rejections are logged (swarm.wire.rejects:
    the first of each reason, then at most one line per reason every 5 s).

    The signature is checked first; only a frame whose signature holds can move a
    stream's replay window. ``allow_unsigned`` is a set of message ids taken unsigned
    (none by default; MAVLink suggests RADIO_STATUS from a local radio).
    """

    def __init__(
        self,
        key: SigningKey,
        *,
        clock: Callable[[], float] = time.time,
        max_age: float = 60.0,
        window: int = 64,
        max_streams: int = 256,
        allow_unsigned: Iterable[int] = (),
        logger: logging.Logger | None = None,
    ):
        if not isinstance(key, SigningKey):
            raise TypeError(f"key must be a SigningKey, got {type(key).__name__}")
        if not max_age > 0:
            raise ValueError(f"max_age must be positive seconds, got {max_age}")
        for name, value in (("window", window), ("max_streams", max_streams)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.key = key
        self.clock = clock
        self.max_age = max_age
        self.window = window
        self.max_streams = max_streams
        self.allow_unsigned = frozenset(allow_unsigned)
        self.accepted = 0
        self._rejects = RejectCounter(logger, "rejected MAVLink frame")
        self._streams: OrderedDict[tuple[int, int, int], _Stream] = OrderedDict()

    @property
    def rejected(self) -> Counter[str]:
        """Frames refused so far, by reason."""
        return Counter(self._rejects.counts)

    @property
    def streams(self) -> Mapping[tuple[int, int, int], int]:
        """(link id, system, component) -> the newest timestamp accepted from it."""
        return {key: stream.seen[-1] for key, stream in self._streams.items()}

    def check(self, frame: bytes | bytearray | Message) -> str | None:
        """None if ``frame`` (bytes, or a decoded pymavlink message) is to be obeyed."""
        data = frame_bytes(frame)
        reason = self._reason(data)
        if reason is None:
            self.accepted += 1
            return None
        self._rejects(reason, describe(data))
        return reason

    def _reason(self, data: bytes) -> str | None:
        fields = signature_fields(data)
        if fields is None:
            signed_v2 = len(data) > 2 and data[0] == mavlink.PROTOCOL_MARKER_V2
            if signed_v2 and data[2] & IFLAG_SIGNED:
                return MALFORMED  # flagged as signed, but too short to hold a signature
            message_id = _message_id(data)
            if message_id is not None and message_id in self.allow_unsigned:
                return None
            return UNSIGNED
        link_id, timestamp, system, component, _ = fields
        expected = hashlib.sha256(self.key.secret + data[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, data[-6:]):
            return BAD_SIGNATURE
        stream_key = (link_id, system, component)
        stream = self._streams.get(stream_key)
        if stream is None:
            oldest = timestamp_now(self.clock) - int(self.max_age * TICKS_PER_SECOND)
            if timestamp < oldest:
                return STALE
            stream = _Stream([], timestamp - 1)
            self._streams[stream_key] = stream
            while len(self._streams) > self.max_streams:
                self._streams.popitem(last=False)
        elif timestamp <= stream.floor:
            return REPLAYED
        else:
            at = bisect_left(stream.seen, timestamp)
            if at < len(stream.seen) and stream.seen[at] == timestamp:
                return REPLAYED
        insort(stream.seen, timestamp)
        if len(stream.seen) > self.window:
            stream.floor = stream.seen.pop(0)
        self._streams.move_to_end(stream_key)
        return None


def _message_id(data: bytes) -> int | None:
    if len(data) >= HEADER_V2 and data[0] == mavlink.PROTOCOL_MARKER_V2:
        return data[7] | data[8] << 8 | data[9] << 16
    if len(data) >= 6 and data[0] == mavlink.PROTOCOL_MARKER_V1:
        return data[5]
    return None


def describe(data: bytes) -> str:
    """``HEARTBEAT from 255/190`` for a frame (for log lines)."""
    message_id = _message_id(data)
    if message_id is None:
        return f"{len(data)} bytes"
    name = message_name(message_id)
    if data[0] == mavlink.PROTOCOL_MARKER_V2 and len(data) >= HEADER_V2:
        return f"{name} from {data[5]}/{data[6]}"
    return f"{name} from {data[3]}/{data[4]}" if len(data) >= 6 else name
