"""MAVLink 2 links: frames to and from bytes (``Codec``, for transports such as zenoh that
carry raw frames) and pymavlink connections (``connect``: UDP, TCP, serial).

Both sign what they send when given a ``swarm.wire.signing.SigningKey``; neither judges
what it receives (a ``swarm.wire.signing.Verifier`` does).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field

from swarm.wire import errors
from swarm.wire.mavlink import Message, mavlink, mavutil
from swarm.wire.signing import SigningKey, sign_outgoing


class _Collector:
    """A file-like sink for pymavlink's ``MAVLink.send``: keeps what was written."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.chunks.append(bytes(data))


@dataclass
class Codec:
    """MAVLink 2 frames to and from bytes, for one link (own sequence numbers, own parser).

    ``encode(msg)`` stamps the frame with this end's system and component ids; ``decode``
    returns every complete message in ``data`` (partial frames wait for the next call).
    Corrupt frames are skipped and counted in ``bad_frames`` (one per run of skipped
    bytes), never raised. The decoder resynchronises: a frame that fails its CRC costs
    one byte, not its declared length, and a partial frame is given up as soon as a
    complete, valid frame of a known message starts after it, so a stray start byte in
    one zenoh sample cannot swallow the good frames of the next ones.

    With a ``signing_key`` every encoded frame is signed (swarm.wire.signing.sign_outgoing).
    ``decode`` never judges signatures: check them with a ``swarm.wire.signing.Verifier``
    (each decoded message keeps its raw frame, ``get_msgbuf()``).
    """

    system: int
    component: int
    bad_frames: int = 0
    signing_key: SigningKey | None = field(default=None, repr=False)
    oversized: int = 0
    _sink: _Collector = field(default_factory=_Collector, repr=False)
    _pending: bytes = field(default=b"", repr=False)

    def __post_init__(self) -> None:
        self.mav = mavlink.MAVLink(self._sink, srcSystem=self.system, srcComponent=self.component)
        self.mav.robust_parsing = True
        if self.signing_key is not None:
            sign_outgoing(self.mav, self.signing_key)

    def encode(self, msg: Message) -> bytes:
        self._sink.chunks.clear()
        self.mav.send(msg)
        return b"".join(self._sink.chunks)

    def encode_all(self, messages: Sequence[Message]) -> bytes:
        return b"".join(self.encode(m) for m in messages)

    def decode_sample(self, data: bytes) -> list[Message]:
        """Decode one self-contained sample (a zenoh payload, a UDP datagram): frames never
        span samples, so nothing is carried over from the last one and every frame in it is
        taken. A sample over MAX_SAMPLE_BYTES is refused whole (counted in ``oversized``
        and as one bad frame); junk costs one header check per start byte, never a CRC
        (see ``_plausible_length``)."""
        if len(data) > MAX_SAMPLE_BYTES:
            self.oversized += 1
            self.bad_frames += 1
            return []
        buf = bytes(data)
        out: list[Message] = []
        at, skipped = 0, False
        while (start := _next_marker(buf, at)) >= 0:
            skipped = skipped or start > at
            length = _plausible_length(buf, start)
            msg = None if length is None else self._decode_frame(buf[start : start + length])
            if msg is None:
                skipped, at = True, start + 1
                continue
            if skipped:
                self.bad_frames += 1
                skipped = False
            out.append(msg)
            at = start + length  # type: ignore[operator]
        if skipped or at < len(buf):
            self.bad_frames += 1
        return out

    def decode(self, data: bytes) -> list[Message]:
        buf = self._pending + bytes(data)
        out: list[Message] = []
        at, skipped = 0, False
        while True:
            start = _next_marker(buf, at)
            if start < 0:
                skipped = skipped or at < len(buf)
                at = len(buf)
                break
            skipped = skipped or start > at
            length = _frame_length(buf, start)
            if length is None or len(buf) - start < length:
                later = self._next_good_frame(buf, start + 1)
                if later is None:
                    at = start  # a partial frame: wait for the rest
                    break
                skipped, at = True, later
                continue
            msg = self._decode_frame(buf[start : start + length])
            if msg is None:
                skipped, at = True, start + 1
                continue
            if skipped:
                self.bad_frames += 1
                skipped = False
            out.append(msg)
            at = start + length
        if skipped:
            self.bad_frames += 1
        self._pending = buf[at:]
        return out

    def _decode_frame(self, frame: bytes) -> Message | None:
        if frame[0] == mavlink.PROTOCOL_MARKER_V2 and frame[2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return None  # unknown incompatibility flags: not a frame we can read
        try:
            return self.mav.decode(bytearray(frame))
        except Exception:  # MAVError, or pymavlink choking on the bytes: never raised
            return None

    def _next_good_frame(self, buf: bytes, at: int) -> int | None:
        """Where the first complete frame of a known message with a good CRC starts."""
        while (start := _next_marker(buf, at)) >= 0:
            length = _frame_length(buf, start)
            if length is not None and len(buf) - start >= length:
                msg = self._decode_frame(buf[start : start + length])
                if msg is not None and not isinstance(msg, mavlink.MAVLink_unknown):
                    return start
            at = start + 1
        return None


_MARKERS = (mavlink.PROTOCOL_MARKER_V2, mavlink.PROTOCOL_MARKER_V1)

MAX_FRAME_BYTES = 10 + 255 + 2 + 13
"""The longest MAVLink 2 frame: header, payload, CRC, signature."""
MAX_SAMPLE_BYTES = 16 * MAX_FRAME_BYTES
"""The most one zenoh sample or UDP datagram may carry (16 frames of the longest kind; a
ground station sends one or a few): anything longer is junk, refused unread."""

# message id -> longest payload (MAVLink 2 trims trailing zeros; MAVLink 1 sends it whole)
_PAYLOAD_LIMIT = {msg_id: cls.unpacker.size for msg_id, cls in mavlink.mavlink_map.items()}


def _plausible_length(buf: bytes, start: int) -> int | None:
    """The length of the frame at ``start`` if its header could be one we read: flags we
    know, a known message id, a payload no longer than that message's, and the whole frame
    in ``buf``. None otherwise; junk fails here, before any CRC is computed."""
    if buf[start] == mavlink.PROTOCOL_MARKER_V2:
        if len(buf) - start < 10 or buf[start + 2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return None
        message_id = buf[start + 7] | buf[start + 8] << 8 | buf[start + 9] << 16
        signed = buf[start + 2] & mavlink.MAVLINK_IFLAG_SIGNED
        length = 10 + buf[start + 1] + 2 + (13 if signed else 0)
    else:
        if len(buf) - start < 6:
            return None
        message_id = buf[start + 5]
        length = 6 + buf[start + 1] + 2
    limit = _PAYLOAD_LIMIT.get(message_id)
    if limit is None or buf[start + 1] > limit or len(buf) - start < length:
        return None
    return length


def _next_marker(buf: bytes, at: int) -> int:
    """Index of the next MAVLink 1 or 2 start byte at or after ``at``; -1 if none."""
    if at < len(buf) and buf[at] in _MARKERS:
        return at  # the usual case: the next frame starts where the last one ended
    found = [i for i in (buf.find(m, at) for m in _MARKERS) if i >= 0]
    return min(found) if found else -1


def _frame_length(buf: bytes, start: int) -> int | None:
    """The length of the frame starting at ``start`` (None until its header is there)."""
    if buf[start] == mavlink.PROTOCOL_MARKER_V2:
        if len(buf) - start < 3:
            return None
        signed = buf[start + 2] & mavlink.MAVLINK_IFLAG_SIGNED
        return 10 + buf[start + 1] + 2 + (13 if signed else 0)
    if len(buf) - start < 2:
        return None
    return 6 + buf[start + 1] + 2


def mavlink_url(text: str) -> str:
    """argparse ``type`` of a pymavlink URL: one of no accepted form is a usage error that
    lists the forms."""
    problem = errors.mavlink_url_problem(text)
    if problem is not None:
        raise argparse.ArgumentTypeError(errors.mavlink_url_message(text, problem))
    return text


def connect(
    url: str,
    system: int,
    component: int,
    *,
    signing_key: SigningKey | None = None,
    **kwargs: object,
) -> mavutil.mavfile:
    """A pymavlink connection (``udpin:HOST:PORT``, ``udpout:...``, ``tcp:...``, a serial
    device, ...) speaking MAVLink 2 as ``system``/``component``.

    With a ``signing_key`` it signs all it sends; what it receives is passed up whatever
    its signature (check it with a ``swarm.wire.signing.Verifier``). A URL of no accepted
    form raises ValueError listing the forms (pymavlink's own is ``invalid literal for int()``).
    """
    problem = errors.mavlink_url_problem(url)
    if problem is not None:
        raise ValueError(errors.mavlink_url_message(url, problem))
    connection = mavutil.mavlink_connection(
        url, source_system=system, source_component=component, autoreconnect=True, **kwargs
    )
    if signing_key is not None:
        sign_outgoing(connection.mav, signing_key)
    return connection
