"""The application layer: scenarios, the launcher, evaluation, benchmarks and tools.

Only the ``swarm`` command (swarm.cli) imports it; nothing in swarm.wire, robots,
estimator or planner does (tests/test_layering.py checks it).
"""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
"""The repository (or source tree) root: where deploy/ and the data the demos need are."""
DEPLOY = REPO_ROOT / "deploy"
