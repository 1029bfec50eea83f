"""A queryable whose queries are answered on a thread of its own.

A zenoh callback must not do long work (it stalls the session), so ``QueryWorker``'s
callback only queues the query; one worker thread answers them in order. When
``max_waiting`` queries wait already, or ``admit`` refuses it (a budget, checked before
anything is decoded or copied), a new one is refused at once with an error reply; at
close, the queries still waiting are refused too. Every query is finalised, so no
caller ever hangs until its timeout.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

_STOP = object()


def refuse(query: Any, why: bytes) -> None:
    """Answer ``query`` with an error and finalise it."""
    try:
        query.reply_err(why)
    except Exception as exc:  # the session may be closing
        log.debug("reply_err: %s", exc)
    finally:
        query.drop()


class QueryWorker:
    """Declares a queryable on ``key`` and answers each query with ``answer(query)``.

    ``answer`` runs on the worker thread; an exception in it is logged and the worker goes
    on. ``admit(query)`` (optional) runs in the zenoh callback: an error text refuses the
    query at once (counted ``over_budget``), None queues it. ``refused`` counts the queries
    refused because too many were waiting. ``nice`` > 0 runs the worker at that lower
    priority (on Linux, where a thread has its own), so long answers yield the CPU.
    """

    def __init__(
        self,
        session: Any,
        key: str,
        answer: Callable[[Any], None],
        *,
        max_waiting: int = 16,
        busy: bytes = b"busy: too many queries waiting",
        name: str | None = None,
        admit: Callable[[Any], bytes | None] | None = None,
        nice: int = 0,
    ):
        self.key = key
        self.refused = 0  # too many waiting
        self.over_budget = 0  # refused by ``admit``
        self._answer = answer
        self._admit = admit
        self._nice = nice
        self._busy = busy
        self._queries: queue.Queue[Any] = queue.Queue(maxsize=max_waiting)
        self._thread = threading.Thread(target=self._loop, name=name or f"queries {key}")
        self._thread.daemon = True
        self._thread.start()
        self._queryable = session.declare_queryable(key, self._on_query)

    def _on_query(self, query: Any) -> None:
        if self._admit is not None:
            why = self._admit(query)
            if why is not None:
                self.over_budget += 1
                refuse(query, why)
                return
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            self.refused += 1
            refuse(query, self._busy)

    def _loop(self) -> None:
        if self._nice:  # Linux: a thread's own priority, below the service's other work
            try:
                tid = threading.get_native_id()
                lower = min(19, os.getpriority(os.PRIO_PROCESS, tid) + self._nice)
                os.setpriority(os.PRIO_PROCESS, tid, lower)
            except (AttributeError, OSError) as exc:
                log.debug("query worker priority: %s", exc)
        while (query := self._queries.get()) is not _STOP:
            try:
                with query:
                    self._answer(query)
            except Exception:
                log.exception("answering a query on %s failed; going on", self.key)

    def close(self, why: bytes = b"stopping") -> None:
        """Undeclare the queryable, refuse the queries still waiting, stop the thread."""
        try:
            self._queryable.undeclare()
        except Exception as exc:  # the session may be closed already
            log.debug("queryable %s undeclare: %s", self.key, exc)
        while True:
            try:
                waiting = self._queries.get_nowait()
            except queue.Empty:
                break
            refuse(waiting, why)
        self._queries.put(_STOP)
        self._thread.join(timeout=30.0)
        if self._thread.is_alive():
            log.error("the query worker of %s did not stop", self.key)
