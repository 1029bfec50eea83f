"""Helpers of the crash-and-restart tests (test_fusion_restart, test_presence_loss,
test_router_restart)."""

from __future__ import annotations

import json
from datetime import datetime

from support.processes import DEFAULT_TIMEOUT
from swarm.wire.presence import LIVENESS_SETTINGS

TIMEOUT = 3 * DEFAULT_TIMEOUT


def liveness_flags() -> list[str]:
    """``--cfg KEY:VALUE`` flags that give a process swarm.wire.presence.LIVENESS_SETTINGS."""
    flags = []
    for key, value in LIVENESS_SETTINGS.items():
        flags += ["--cfg", f"{key}:{json.dumps(value)}"]
    return flags


def logged_at(line: str) -> float:
    """The wall-clock time of a log line (its asctime prefix, to the millisecond)."""
    return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
