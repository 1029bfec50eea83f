"""`swarm up` killed with SIGKILL (no chance to stop anything) leaves no child running and
its router's port free: a real launcher, a real router and stand-in services (one of them
ignores SIGINT and SIGTERM), waits on output lines and exits with timeouts."""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from pathlib import Path

import pytest
from support import DEFAULT_TIMEOUT, RunningProcess, swarm_command, tcp_endpoint

pytestmark = pytest.mark.integration

TIMEOUT = 3 * DEFAULT_TIMEOUT

SERVICE = """
import signal, sys, time
signal.signal(signal.SIGINT, lambda *a: sys.exit(0))
print("stand-in ready", flush=True)
while True:
    time.sleep(1)
"""

DEAF = """
import signal, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("deaf ready", flush=True)
while True:
    time.sleep(1)
"""


def children_of(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
        except OSError:
            continue
        fields = dict(line.split(":\t", 1) for line in status.splitlines() if ":\t" in line)
        if fields.get("PPid", "").strip() == str(pid):
            found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:\t", 1)[1][0]
    except (OSError, IndexError):
        return False
    return state != "Z"  # a zombie is dead, only not reaped yet


def port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_sigkill_of_swarm_up_leaves_no_child_and_frees_the_port(tmp_path, free_port):
    lines = ["[scenario]", 'name = "sigkill"', f'router = "{tcp_endpoint(free_port)}"']
    lines += ["duration = 120.0"]
    for name, code, ready in (
        ("one", SERVICE, "stand-in ready"),
        ("two", SERVICE, "stand-in ready"),
        ("deaf", DEAF, "deaf ready"),
    ):
        lines += ["", "[[process]]", f'name = "{name}"', f'ready = "{ready}"']
        lines += [f"exec = {json.dumps(['{python}', '-c', code])}"]  # JSON arrays are TOML
    path = tmp_path / "s.toml"
    path.write_text("\n".join(lines) + "\n")

    launcher = RunningProcess(swarm_command("up", str(path)), name="swarm up")
    launcher.wait_for_line(r"all 4 processes ready", timeout=TIMEOUT)
    children = children_of(launcher.pid)
    assert len(children) == 4, launcher.output
    assert not port_free(free_port)

    os.kill(launcher.pid, signal.SIGKILL)
    launcher.wait(TIMEOUT)
    deadline = time.monotonic() + DEFAULT_TIMEOUT
    while time.monotonic() < deadline and any(alive(pid) for pid in children):
        time.sleep(0.05)
    left = [pid for pid in children if alive(pid)]
    for pid in left:  # leave nothing behind, whatever the verdict
        os.kill(pid, signal.SIGKILL)
    assert left == [], f"{len(left)} of {len(children)} children outlived the launcher"
    deadline = time.monotonic() + DEFAULT_TIMEOUT
    while time.monotonic() < deadline and not port_free(free_port):
        time.sleep(0.05)
    assert port_free(free_port), f"port {free_port} still held after the launcher died"
