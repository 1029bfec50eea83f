"""Several hosts on one machine: network namespaces linked to a hub by veth pairs (the
integration tests that need them: tests/integration/test_netns.py explains the setup)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import uuid


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


def netns_unavailable() -> str | None:
    """Why this machine cannot run the test, or None."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    probe = f"fsprobe{uuid.uuid4().hex[:6]}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"ip netns add is not permitted here: {made.stderr.strip()}"
    _ip("netns", "delete", probe, check=False)
    return None


class Hosts:
    """Network namespaces named uniquely for this run, linked to a hub by veth pairs."""

    def __init__(self, names: list[str]):
        tag = uuid.uuid4().hex[:6]
        self.ns = {name: f"fs{tag}{name}" for name in names}
        self.links: dict[str, tuple[str, str]] = {}  # spoke -> (hub end, spoke end)
        self.address: dict[str, str] = {}
        for ns in self.ns.values():
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")

    def link(self, hub: str, spoke: str, subnet: int) -> None:
        """A veth pair hub <-> spoke: 10.213.<subnet>.1 on the hub, .2 on the spoke."""
        tag = self.ns[spoke][2:8]
        hub_end, spoke_end = f"fs{tag}{spoke}h", f"fs{tag}{spoke}s"
        _ip("link", "add", hub_end, "netns", self.ns[hub], "type", "veth",
            "peer", "name", spoke_end, "netns", self.ns[spoke])  # fmt: skip
        for host, end, last in ((hub, hub_end, 1), (spoke, spoke_end, 2)):
            _ip("-n", self.ns[host], "addr", "add", f"10.213.{subnet}.{last}/24", "dev", end)
            _ip("-n", self.ns[host], "link", "set", end, "up")
        self.links[spoke] = (hub_end, spoke_end)
        self.address[hub + spoke] = f"10.213.{subnet}.1"

    def set_link(self, spoke: str, up: bool) -> None:
        hub_end, spoke_end = self.links[spoke]
        state = "up" if up else "down"
        _ip("-n", self.ns[spoke], "link", "set", spoke_end, state)
        hub = next(h for h in self.ns if h + spoke in self.address)
        _ip("-n", self.ns[hub], "link", "set", hub_end, state)

    def argv(self, host: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def delete(self) -> None:
        for ns in self.ns.values():  # deleting a namespace deletes the veth ends in it
            _ip("netns", "delete", ns, check=False)


def link_bytes(hosts: Hosts, spoke: str) -> int:
    """Bytes through the hub's end of ``spoke``'s link so far, both directions."""
    hub_end, _ = hosts.links[spoke]
    hub = next(h for h in hosts.ns if h + spoke in hosts.address)
    shown = _ip("-n", hosts.ns[hub], "-s", "-j", "link", "show", "dev", hub_end)
    stats = json.loads(shown.stdout)[0]["stats64"]
    return int(stats["rx"]["bytes"]) + int(stats["tx"]["bytes"])
