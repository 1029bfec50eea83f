"""The estimator's compiled passes (numba), made ready before a service's first update.

Each is compiled once per machine into ``__pycache__`` (a few seconds) and loaded from
there by later processes (a fraction of a second): ``warm_up`` does either up front, so no
update waits for it.
"""

from __future__ import annotations

from . import kernel_passes, lloyd_passes


def warm_up() -> None:
    """Compile or load every compiled pass for the argument types the estimator uses."""
    kernel_passes.warm_up()
    lloyd_passes.warm_up()
