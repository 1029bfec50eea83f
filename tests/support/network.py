"""Ports and zenoh configurations for tests: every test on its own free loopback port,
multicast scouting off."""

from __future__ import annotations

import socket
from contextlib import ExitStack


def pick_free_ports(count: int = 1, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct TCP ports the OS says are free now on ``host``.

    All sockets stay bound until every port is picked, so the ports are distinct.
    Another process could still take one before the test binds it; that race is rare
    with ephemeral ports and shows up as a clear "address in use" error.
    """
    with ExitStack() as stack:
        ports = []
        for _ in range(count):
            sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
            sock.bind((host, 0))
            ports.append(sock.getsockname()[1])
        return ports


def pick_free_port(host: str = "127.0.0.1") -> int:
    return pick_free_ports(1, host)[0]


def pick_free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port the OS says is free now on ``host`` (for a MAVLink udpin/udpout URL)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


def client_config(*endpoints: str, **extra):
    """A client-mode zenoh.Config connecting to ``endpoints``: no scouting, no shm.

    ``extra`` maps zenoh keys (with '/' written as '__') to Python values.
    """
    from swarm.wire.config import make_config

    return make_config(
        "client",
        connect=endpoints,
        shared_memory=False,
        extra={key.replace("__", "/"): value for key, value in extra.items()},
    )
