"""The links of `swarm boat`: where its MAVLink bytes come from and go to.

Each port's ``receive()`` returns ``(message, sender)`` pairs, decoded and bounded (a flood
costs a bounded time per call and a bounded memory, whatever its size); ``hold(sender)``
hands the port's session to the sender of a message the vehicle admitted, and ``send``
goes to the session's holder only. ``UdpPort`` (udpin:/udpout:) parses datagram by
datagram, ``ZenohPort`` (``fleet/boat/<id>/mavlink/in|out``) caps samples, bounds its
inbox in bytes and decodes on a thread of its own, ``MavutilPort`` is any other pymavlink
URL (tcp:, serial). Why: docs/vehicle.md, "Hostile input".
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections import deque
from collections.abc import Hashable
from typing import TYPE_CHECKING

from swarm.wire import keys
from swarm.wire.links import MAX_SAMPLE_BYTES, Codec, connect
from swarm.wire.mailbox import PayloadQueue
from swarm.wire.mavlink import Message
from swarm.wire.rejects import RejectCounter
from swarm.wire.session import undeclare
from swarm.wire.signing import SigningKey

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

Received = list[tuple[Message, Hashable | None]]

MAX_DATAGRAMS = 32
"""Datagrams read per ``UdpPort.receive``: at most 32 x MAX_SAMPLE_BYTES of junk parsed per
loop of the boat (under 0.1 s at worst); the kernel drops what a flood sends beyond its
buffer."""
RECEIVE_BUFFER = 256 * 1024
"""SO_RCVBUF of a UDP port: what may wait in the kernel, so a flood's backlog drains in a
few loops once it stops."""
INBOX_SAMPLES, INBOX_BYTES = 1024, 1024 * 1024
"""The most zenoh samples, and bytes, that wait for the decoder; older ones are dropped."""
DECODED_LIMIT = 1024
"""The most decoded messages that wait for the boat's loop; older ones are dropped."""


def is_udp(url: str) -> bool:
    return url.startswith(("udpin:", "udpout:"))


class MavutilPort:
    """A pymavlink URL (tcp:, serial, ...), read without blocking; one peer, so no session."""

    def __init__(self, url: str, system: int, component: int, signing_key=None):
        self.name = url
        self.connection = connect(url, system, component, signing_key=signing_key)
        self.fd: int | None = getattr(self.connection, "fd", None)
        self.bad = 0
        self.dropped = 0

    def receive(self) -> Received:
        messages: Received = []
        for _ in range(1000):  # bounded: a flood cannot starve the simulation
            try:
                msg = self.connection.recv_msg()
            except Exception as exc:  # OSError, or pymavlink choking on bytes: never fatal
                log.warning("%s: receive failed: %s", self.name, exc)
                self.bad += 1
                break
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            messages.append((msg, None))
        return messages

    def hold(self, sender: Hashable | None) -> None:
        """A stream has one peer: nothing to hand over."""

    def send(self, msg: Message) -> None:
        try:
            self.connection.mav.send(msg)
        except OSError as exc:  # no route, peer gone: telemetry is best effort
            log.debug("%s: send failed: %s", self.name, exc)

    def close(self) -> None:
        self.connection.close()


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"a UDP link is udpin:HOST:PORT or udpout:HOST:PORT, got {text!r}")
    return socket.gethostbyname(host or "0.0.0.0"), int(port)


class UdpPort:
    """``udpin:HOST:PORT`` (listen; the session goes to whoever last sent an admitted
    message) or ``udpout:HOST:PORT`` (the configured ground station is the session, and
    only its datagrams are read). Each datagram is parsed on its own (``decode_sample``):
    every frame in it is taken, junk is dropped with it, nothing is carried over."""

    def __init__(self, url: str, system: int, component: int, signing_key=None):
        self.name = url
        kind, _, rest = url.partition(":")
        address = _address(rest)
        self.codec = Codec(system, component, signing_key=signing_key)
        self._decoder = Codec(system, component)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
        if kind == "udpin":
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind(address)
            self.configured: tuple[str, int] | None = None
        else:
            self.configured = address
        self._sock.setblocking(False)
        self.fd: int | None = self._sock.fileno()
        self.peer: tuple[str, int] | None = self.configured
        self.dropped = 0  # datagrams from strangers on a udpout link
        self.rejects = RejectCounter(log, f"{url}: dropped datagram")

    @property
    def bad(self) -> int:
        return self._decoder.bad_frames

    def receive(self) -> Received:
        messages: Received = []
        for _ in range(MAX_DATAGRAMS):
            try:
                data, sender = self._sock.recvfrom(MAX_SAMPLE_BYTES + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ECONNREFUSED after a send to a closed port
                log.debug("%s: receive failed: %s", self.name, exc)
                continue
            if self.configured is not None and sender != self.configured:
                self.dropped += 1
                self.rejects("stranger", f"{len(data)} bytes from {sender[0]}:{sender[1]}")
                continue
            messages.extend((msg, sender) for msg in self._decoder.decode_sample(data))
        return messages

    def hold(self, sender: Hashable | None) -> None:
        """``sender`` sent an admitted message: on udpin it now holds the session."""
        if self.configured is None and isinstance(sender, tuple) and sender != self.peer:
            log.info("%s: ground station at %s:%d", self.name, *sender)
            self.peer = sender

    def send(self, msg: Message) -> None:
        if self.peer is None:
            return  # nobody has spoken yet: a udpin end cannot send
        try:
            self._sock.sendto(self.codec.encode(msg), self.peer)
        except OSError as exc:  # no route, peer gone: telemetry is best effort
            log.debug("%s: send failed: %s", self.name, exc)

    def close(self) -> None:
        self._sock.close()


class ZenohPort:
    """The boat's MAVLink keys on zenoh. The subscriber callback refuses samples over
    MAX_SAMPLE_BYTES and queues the rest in an inbox bounded in count and bytes; a decoder
    thread turns them into messages and wakes the boat's loop through a pipe, so however
    much junk arrives the loop that sends the heartbeat never parses it."""

    name = "zenoh"

    def __init__(
        self,
        session: zenoh.Session,
        boat_id: str,
        system: int,
        component: int,
        signing_key: SigningKey | None = None,
    ):
        self.codec = Codec(system, component, signing_key=signing_key)
        self._decoder = Codec(system, component)
        self._inbox = PayloadQueue(INBOX_SAMPLES, INBOX_BYTES)
        self._decoded: deque[Message] = deque()
        self._decoded_dropped = 0
        self.oversized = 0
        self.rejects = RejectCounter(log, "zenoh: dropped MAVLink sample")
        self._wake_read, self._wake_write = os.pipe()
        os.set_blocking(self._wake_read, False)
        os.set_blocking(self._wake_write, False)
        self.fd: int | None = self._wake_read
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._decode, name="zenoh decoder", daemon=True)
        self._worker.start()
        self._publisher = session.declare_publisher(keys.boat_mavlink_out_key(boat_id))
        self._subscriber = session.declare_subscriber(
            keys.boat_mavlink_in_key(boat_id), self._on_sample
        )

    @property
    def bad(self) -> int:
        return self._decoder.bad_frames + self.oversized

    @property
    def dropped(self) -> int:
        return self._inbox.dropped + self._decoded_dropped

    def _on_sample(self, sample: zenoh.Sample) -> None:
        size = len(sample.payload)
        if size > MAX_SAMPLE_BYTES:  # refused unread: never copied, never queued
            self.oversized += 1
            self.rejects("oversized", f"{size} bytes > {MAX_SAMPLE_BYTES}")
            return
        before = self._inbox.dropped
        self._inbox.put(sample.payload.to_bytes())
        if self._inbox.dropped > before:  # the decoder is behind a flood: the oldest went
            self.rejects("inbox full", f"{self._inbox.dropped} samples dropped so far")

    def _decode(self) -> None:
        while not self._stop.is_set():
            data = self._inbox.take(0.2)
            if data is None:
                continue
            messages = self._decoder.decode_sample(data)
            if not messages:
                continue
            with self._lock:
                self._decoded.extend(messages)
                overflow = max(0, len(self._decoded) - DECODED_LIMIT)
                for _ in range(overflow):
                    self._decoded.popleft()
                self._decoded_dropped += overflow
            if overflow:
                self.rejects("loop behind", f"{overflow} decoded messages dropped")
            try:
                os.write(self._wake_write, b"x")
            except OSError:
                pass  # the pipe is full: the loop is awake anyway

    def receive(self) -> Received:
        try:
            while os.read(self._wake_read, 4096):
                pass
        except OSError:
            pass
        with self._lock:
            messages, self._decoded = list(self._decoded), deque()
        return [(msg, None) for msg in messages]

    def hold(self, sender: Hashable | None) -> None:
        """Zenoh's access control decides who may write the boat's key: no session here."""

    def send(self, msg: Message) -> None:
        with self._lock:
            data = self.codec.encode(msg)
        try:
            self._publisher.put(data)
        except Exception as exc:  # a closing session
            log.debug("zenoh: send failed: %s", exc)

    def close(self) -> None:
        undeclare(self._subscriber, self._publisher)
        self._stop.set()
        self._worker.join(1.0)
        os.close(self._wake_read)
        os.close(self._wake_write)


def open_port(url: str, system: int, component: int, signing_key=None) -> UdpPort | MavutilPort:
    """The port for a ``--mavlink`` URL: UdpPort for udpin:/udpout:, else MavutilPort."""
    if is_udp(url):
        return UdpPort(url, system, component, signing_key)
    return MavutilPort(url, system, component, signing_key)
