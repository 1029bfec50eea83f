"""What zenoh and pymavlink say when they refuse, as one line a person can act on.

zenoh's errors are Rust debug text with source paths (``... at /root/.cargo/...rs:447.``)
and pymavlink's are Python's (``invalid literal for int() with base 10``). These pure
functions turn them into one line that names the cause and the fix: no router, a port in
use, a ``--cfg`` value that is not JSON5, a MAVLink URL of no accepted form. swarm.cli
passes every log line and every uncaught one of these errors through here.
"""

from __future__ import annotations

import re
import socket
from collections.abc import Sequence

# " at /root/.cargo/git/checkouts/zenoh-.../orchestrator.rs:447." and the like.
_RUST_LOCATION = re.compile(r"\s*\bat \S+\.rs:\d+\.?")
_BOUND_TO = re.compile(r"bound to (\S+?):?\s*\[")

MAVLINK_URL_FORMS = (
    "udpin:HOST:PORT",
    "udpout:HOST:PORT",
    "udp:HOST:PORT",
    "udpbcast:HOST:PORT",
    "tcp:HOST:PORT",
    "tcpin:HOST:PORT",
    "a serial device (/dev/ttyUSB0 or /dev/ttyUSB0,57600, COM3)",
)
_NETWORK_SCHEMES = ("udpin", "udpout", "udpbcast", "udp", "tcpin", "tcp", "mcast")
_PATH_SCHEMES = ("uds", "unix")  # pymavlink's Unix-domain sockets: a path after the colon


class ActionableError(Exception):
    """An error whose message is one line with the fix; swarm.cli prints it as it is and
    exits with ``exit_code`` (1: the run failed, 2: what was asked for is wrong)."""

    exit_code = 1


def without_rust_locations(text: str) -> str:
    """``text`` without Rust source locations (line breaks kept)."""
    return _RUST_LOCATION.sub("", text)


def strip_rust(text: str) -> str:
    """``text`` on one line, without Rust source locations."""
    return " ".join(without_rust_locations(text).split())


def free_tcp_port(host: str = "127.0.0.1") -> int | None:
    """A TCP port the OS says is free now, to suggest in a message (None if it cannot)."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.bind((host, 0))
            return int(sock.getsockname()[1])
    except OSError:
        return None


def zenoh_open_message(
    reason: str, described: str, connect: Sequence[str], free_port: int | None = None
) -> str:
    """One line for a zenoh session that would not open (``reason`` is zenoh's text)."""
    text = strip_rust(reason)
    if "Address already in use" in text:
        bound = _BOUND_TO.search(text)
        where = bound.group(1) if bound else "the listen endpoint"
        port = free_port if free_port is not None else "PORT"
        return (
            f"{where} is already in use (another router or process listens there): pick a "
            f"free port, e.g. `--router tcp/127.0.0.1:{port}` for swarm up/demo, or "
            f"`-l tcp/127.0.0.1:{port}` for a single process"
        )
    if "Unable to connect to any of" in text:
        endpoints = ", ".join(connect) or "the configured endpoints"
        first = connect[0] if connect else "tcp/127.0.0.1:7447"
        return (
            f"no zenoh router answers at {endpoints}: start one with "
            f"`swarm router -l {first}`, or pass `-e ENDPOINT` of a running router"
        )
    return f"cannot open zenoh session ({described}): {text}"


def zenoh_setting_message(key: str, value: str, reason: str, flag: str = "--cfg") -> str:
    """One line for a config value zenoh refused (``reason`` is zenoh's text); ``flag`` is
    how the person gave it."""
    text = strip_rust(reason)
    given = f"{flag} {key}:{value}".strip()
    if "unknown key" in text:
        return f"{given}: zenoh has no config key {key!r}"
    if "Json5Err" in text:
        return (
            f"{given}: the value must be JSON5, where strings need quotes "
            f"(e.g. --cfg '{key}:\"{value}\"')"
        )
    return f"{given}: zenoh refused it: {text}"


def mavlink_url_problem(url: str) -> str | None:
    """What is wrong with a pymavlink URL's form, or None when it has an accepted one."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme in _NETWORK_SCHEMES:
        host, colon, port = rest.rpartition(":")
        if not colon or not host:
            return "expected HOST:PORT after the scheme"
        if not port.isdigit() or not 0 < int(port) < 65536:
            return f"the port must be a number from 1 to 65535, got {port!r}"
        return None
    if sep and scheme in _PATH_SCHEMES:
        return None if rest else "expected a socket path after the scheme"
    if url.startswith("/") or re.fullmatch(r"COM\d+(,\d+)?", url, re.IGNORECASE):
        _device, comma, baud = url.partition(",")
        if comma and not baud.isdigit():
            return f"the baud rate must be a number, got {baud!r}"
        return None
    if sep:
        return f"unknown scheme {scheme!r}"
    return "not a URL or a device path"


def mavlink_url_message(url: str, problem: str) -> str:
    """One line for a MAVLink URL that cannot be used, with the accepted forms."""
    return f"bad MAVLink URL {url!r} ({problem}): use {', '.join(MAVLINK_URL_FORMS)}"
