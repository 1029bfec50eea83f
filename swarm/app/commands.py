"""The ``swarm`` commands: name -> (module, one-line help), in the order of ``swarm --help``.

The tools are listed here; the fleet's processes come from the role table
(swarm.wire.roles), so a new robot kind's command appears with its role. Each module
defines ``add_arguments(parser)`` and ``run(args) -> int`` and is imported only when its
command runs: ``swarm ps`` does not pay for the estimator, ``swarm table1`` not for zenoh.
"""

from __future__ import annotations

from swarm.wire import roles

TOOLS: dict[str, tuple[str, str]] = {
    "demo": ("swarm.app.demo", "run the main demo end to end and write its figure"),
    "up": ("swarm.app.up", "run a scenario (deploy/*.toml): start, supervise and stop it"),
    "ps": ("swarm.app.ps", "list the live processes of the swarm (presence tokens)"),
    "echo": ("swarm.app.echo", "print every sample on a key, decoded, one line each"),
    "get": ("swarm.app.get", "ask a queryable (e.g. fleet/fusion/query), print the replies"),
    "record": ("swarm.app.record", "record every sample on chosen keys into an MCAP file"),
    "play": ("swarm.app.play", "publish an MCAP recording over zenoh again, in recorded time"),
    "view": ("swarm.app.view", "live operator view in a browser, offline (rerun web viewer)"),
    "certs": ("swarm.app.certs_cli", "TLS certificates and access rules of a secure deployment"),
    "signing": ("swarm.app.signing_keys", "MAVLink 2 signing key files: make one, check one"),
    "mission": ("planner.mission_cli", "upload/download/clear a vehicle's MAVLink mission"),
    "replay": ("robots.replay", "aerial observer replaying a recording in its own time"),
    "table1": ("estimator.table1", "reproduce Table I of the paper (double gyre, Bickley jet)"),
    "bench": ("swarm.app.bench", "benchmarks (estimator, ...): measured figures as JSON"),
    "navigate": ("swarm.app.navigate", "benchmark flow-aware missions against baselines (JSON)"),
    "crowd": (
        "estimator.crowd.cli",
        "coherent sets and regions of a recorded crowd (JSON, figure)",
    ),
}


def commands() -> dict[str, tuple[str, str]]:
    """Every command: the tools, then each role's process."""
    out = dict(TOOLS)
    for role in roles.command_roles():
        assert role.command is not None and role.module is not None, role
        if role.command in out:
            raise ValueError(f"command {role.command!r} is both a tool and a role's")
        out[role.command] = (role.module, role.summary)
    return out


COMMANDS = commands()
