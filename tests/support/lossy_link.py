"""A Link that drops messages: the test transport of the lossy-link tests
(tests/planner/test_lossy_link.py, tests/integration/test_lossy_boat.py)."""

from __future__ import annotations

import numpy as np

from planner.links import Link
from swarm.wire.mavlink import Message


class LossyLink:
    """A test transport: ``link`` with messages dropped at random, to rehearse lossy radio
    links. Each message sent is dropped with probability ``send_loss``, each one
    received with ``receive_loss``, drawn from ``rng`` (a seeded numpy Generator);
    ``dropped_sent`` and ``dropped_received`` count them."""

    def __init__(
        self,
        link: Link,
        rng: np.random.Generator,
        *,
        send_loss: float = 0.0,
        receive_loss: float = 0.0,
    ):
        for name, value in (("send_loss", send_loss), ("receive_loss", receive_loss)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
        self.link, self.rng = link, rng
        self.send_loss, self.receive_loss = send_loss, receive_loss
        self.dropped_sent = self.dropped_received = 0
        self.sent = self.received = 0

    @property
    def ids(self) -> tuple[int, int]:
        return self.link.ids

    @property
    def rejections(self) -> dict[str, int]:
        return dict(getattr(self.link, "rejections", {}))

    def send(self, msg: Message) -> None:
        if self.rng.random() < self.send_loss:
            self.dropped_sent += 1
            return
        self.sent += 1
        self.link.send(msg)

    def receive(self, timeout: float) -> Message | None:
        msg = self.link.receive(timeout)
        if msg is None:
            return None
        if self.rng.random() < self.receive_loss:
            self.dropped_received += 1
            return None
        self.received += 1
        return msg

    def close(self) -> None:
        self.link.close()
