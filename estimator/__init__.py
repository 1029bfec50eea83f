"""Online coherent sets from tracked positions, and the fusion service built on them.

``from estimator import OnlineCoherentSets`` imports the estimator (and scikit-learn) on
first use only, so that reading a registry (``estimator.kernels.KERNELS``) stays cheap.
"""

from typing import Any

__all__ = ["OnlineCoherentSets"]


def __getattr__(name: str) -> Any:
    if name == "OnlineCoherentSets":
        from estimator.online import OnlineCoherentSets

        return OnlineCoherentSets
    raise AttributeError(f"module 'estimator' has no attribute {name!r}")
