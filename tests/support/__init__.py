"""Helpers shared by the test suite (the fixtures built on them are in tests/conftest.py).

Integration tests start the real processes (``python -m swarm.cli ...``) on loopback, each
test on its own free port, wait for a line of their output or for an event with a timeout
(never a fixed sleep), stop them with a signal and check the exit code.
"""

from support.network import (
    client_config,
    pick_free_port,
    pick_free_ports,
    pick_free_udp_port,
    tcp_endpoint,
)
from support.processes import (
    DEFAULT_TIMEOUT,
    REPO_ROOT,
    RunningProcess,
    run_scenario,
    swarm_command,
)

__all__ = [
    "DEFAULT_TIMEOUT",
    "REPO_ROOT",
    "RunningProcess",
    "client_config",
    "pick_free_port",
    "pick_free_ports",
    "pick_free_udp_port",
    "run_scenario",
    "swarm_command",
    "tcp_endpoint",
]
