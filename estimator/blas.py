"""BLAS thread limits that do not look for the libraries on every call."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from functools import cache
from typing import Any

from threadpoolctl import ThreadpoolController


@cache
def _controller() -> ThreadpoolController:
    # Built once: threadpool_limits() walks every loaded library each time it is entered,
    # on every update. BLAS is loaded with numpy, before the first call.
    return ThreadpoolController()


def limited_blas(threads: int | None) -> AbstractContextManager[Any]:
    """``threadpool_limits(threads, user_api="blas")`` at a fraction of the cost; None
    leaves the libraries' own setting."""
    if threads is None:
        return nullcontext()
    return _controller().limit(limits=threads, user_api="blas")
