"""The ground station's transports: where its MAVLink messages go and come from.

``Link`` is what planner.ground.GroundStation needs of a transport. ``MavutilLink`` is any
pymavlink URL (``udpin:127.0.0.1:14550``, ``udpout:...``, ``tcp:...``, a serial device),
``ZenohLink`` a boat's ``fleet/boat/<id>/mavlink/in|out`` keys. With a signing key both sign
what they send and pass up only frames signed with it (docs/ground.md).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import TYPE_CHECKING, Protocol

from swarm.wire import errors
from swarm.wire.links import Codec, connect
from swarm.wire.mavlink import Message, mavlink
from swarm.wire.session import undeclare
from swarm.wire.signing import SigningKey, Verifier

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

# The ids a link speaks as unless told otherwise: a ground station's.
GCS_SYSTEM = 255
GCS_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190


class LinkError(errors.ActionableError, RuntimeError):
    """A link that cannot be opened."""


class Link(Protocol):
    """Where messages go and come from.

    ``receive`` may return None before ``timeout`` (the caller asks again); ``ids`` are
    this end's MAVLink system and component. A link may also have ``rejections``, a
    mapping of reason -> count of frames it refused (signing).
    """

    ids: tuple[int, int]

    def send(self, msg: Message) -> None: ...

    def receive(self, timeout: float) -> Message | None: ...

    def close(self) -> None: ...


def _verifier(signing_key: SigningKey | None) -> Verifier | None:
    return None if signing_key is None else Verifier(signing_key, logger=log)


class MavutilLink:
    """A pymavlink connection URL as a Link, speaking as ``system``/``component``.

    With a ``signing_key`` it signs what it sends and passes up only frames signed with
    that key (the others are counted in ``rejections``).
    """

    def __init__(
        self,
        url: str,
        system: int = GCS_SYSTEM,
        component: int = GCS_COMPONENT,
        *,
        signing_key: SigningKey | None = None,
    ):
        self.url = url
        self.ids = (system, component)
        self.verifier = _verifier(signing_key)
        try:
            self.connection = connect(url, system, component, signing_key=signing_key)
        except ValueError as exc:  # a URL of no accepted form: the text lists the forms
            raise LinkError(str(exc)) from None
        except Exception as exc:  # OSError, serial errors: all mean "cannot open"
            raise LinkError(f"cannot open MAVLink link {url!r}: {exc}") from None

    @property
    def rejections(self) -> dict[str, int]:
        return {} if self.verifier is None else dict(self.verifier.rejected)

    def send(self, msg: Message) -> None:
        self.connection.mav.send(msg)

    def receive(self, timeout: float) -> Message | None:
        msg = self.connection.recv_msg()
        if msg is None and timeout > 0:
            self.connection.select(timeout)
            msg = self.connection.recv_msg()
        if msg is None or msg.get_type() == "BAD_DATA":
            return None
        if self.verifier is not None and self.verifier.check(msg) is not None:
            return None
        return msg

    def close(self) -> None:
        self.connection.close()


class ZenohLink:
    """A boat's MAVLink keys on zenoh as a Link: publishes on ``fleet/boat/<id>/mavlink/in``,
    hears ``.../out``. Frames are raw MAVLink 2 bytes, one or more per sample.

    With a ``signing_key`` (that boat's) it signs what it sends and passes up only frames
    signed with that key (the others are counted in ``rejections``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        boat_id: str,
        system: int = GCS_SYSTEM,
        component: int = GCS_COMPONENT,
        *,
        signing_key: SigningKey | None = None,
    ):
        from swarm.wire import keys

        self.ids = (system, component)
        self.codec = Codec(system, component, signing_key=signing_key)
        self._decoder = Codec(system, component)
        self.verifier = _verifier(signing_key)
        self._inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._pending: list[Message] = []
        self._lock = threading.Lock()
        self._publisher = session.declare_publisher(keys.boat_mavlink_in_key(boat_id))
        self._subscriber = session.declare_subscriber(
            keys.boat_mavlink_out_key(boat_id), self._on_sample
        )

    @property
    def rejections(self) -> dict[str, int]:
        return {} if self.verifier is None else dict(self.verifier.rejected)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._inbox.put(sample.payload.to_bytes())  # decoding happens off the callback

    def send(self, msg: Message) -> None:
        with self._lock:
            data = self.codec.encode(msg)
        self._publisher.put(data)

    def receive(self, timeout: float) -> Message | None:
        deadline = time.monotonic() + max(timeout, 0.0)
        while not self._pending:
            try:
                data = self._inbox.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                return None
            messages = self._decoder.decode_sample(data)
            if self.verifier is not None:
                messages = [m for m in messages if self.verifier.check(m) is None]
            self._pending.extend(messages)
        return self._pending.pop(0)

    def close(self) -> None:
        undeclare(self._subscriber, self._publisher)
