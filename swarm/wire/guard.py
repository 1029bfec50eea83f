"""A wildcard subscription that shuts a flooding sender out at the router.

Refusing a flood in the subscriber's callback is not enough: measured on loopback, a
Python callback that does nothing takes 100-150k samples a second, and a single client
puts more than that, so the link to the subscriber fills and the router drops the honest
senders' samples with the garbage. So ``GuardedSubscriber`` checks each sample against
per-key budgets (swarm.wire.budgets) and, once a key keeps flooding, trades its wildcard
subscription for one subscription per key it has heard within budget (or was told of,
``allow``), leaving the flooder's key out: the router then drops the flood before it
reaches this session. After a penalty (doubling for each new offence, up to a bound) the
key is let in again. ``SubscriptionPlan`` is the zenoh-free decision.

The per-key subscriptions are few on purpose: zenoh-python gives each subscriber with a
Python callback a thread of its own, and each declaration is a round trip through a router
that may be flooded. Following every key ever announced (1,000 fake presence tokens, once)
made the next shut-out declare 1,000 subscribers, and the fusion published nothing for
30 s (tests/integration/test_fusion_floods.py, the flood after a presence flood). So the
plan follows at most ``MAX_FOLLOWED``
keys while a flooder is out: the most recently heard within budget first, then the live
presence tokens' keys that have sent nothing yet.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from typing import Any

from swarm.wire.budgets import SourceBudgets

log = logging.getLogger(__name__)

__all__ = ["GuardedSubscriber", "SubscriptionPlan"]

BOX_AFTER = 100
"""Refusals of one key, with nothing of it admitted in between, that shut it out."""
PENALTY_S = 30.0
"""The first shut-out (s). Letting a flooder in again costs a second or so of late updates
while it is noticed again (measured: ~0.3 s p95), so it is not done often."""
MAX_PENALTY_S = 600.0
MAX_FOLLOWED = 64
"""Per-key subscriptions held while a key is shut out: more senders than this of one role
lose their data for the penalty (open mode only: a secure router stops floods itself)."""
MAX_HEARD = 1024
"""Keys remembered as heard (least recently heard forgotten first): bounds the memory an
attacker sending one valid-sized sample on each of many keys can take."""


class SubscriptionPlan:
    """Which subscriptions to hold: the wildcard while no key is shut out, else one per
    followed key that is not. Not thread-safe (GuardedSubscriber holds the lock)."""

    def __init__(
        self,
        wildcard: str,
        *,
        box_after: int = BOX_AFTER,
        penalty: float = PENALTY_S,
        max_penalty: float = MAX_PENALTY_S,
        max_followed: int = MAX_FOLLOWED,
        max_heard: int = MAX_HEARD,
    ):
        self.wildcard = wildcard
        self.box_after, self.penalty, self.max_penalty = box_after, penalty, max_penalty
        self.max_followed, self.max_heard = max_followed, max_heard
        self._heard: OrderedDict[str, None] = OrderedDict()  # least recently heard first
        self._announced: set[str] = set()  # keys of live presence tokens
        self.boxed: dict[str, float] = {}  # key -> shut out until (clock time)
        self._offences: Counter[str] = Counter()
        self._refused_run: Counter[str] = Counter()  # refusals since the last admission
        self._followed: frozenset[str] = frozenset()  # what wanted() last chose

    def heard(self, key: str) -> bool:
        """``key`` sent within budget; True if the plan changed."""
        self._refused_run.pop(key, None)
        self._heard[key] = None
        self._heard.move_to_end(key)
        if len(self._heard) > self.max_heard:
            self._heard.popitem(last=False)
        return self._unfollowed(key)

    def announced(self, key: str) -> bool:
        """A live presence token names ``key``'s sender; True if the plan changed."""
        self._announced.add(key)
        return self._unfollowed(key)

    def gone(self, key: str) -> bool:
        """``key``'s presence token left; True if the plan changed."""
        self._announced.discard(key)
        self._heard.pop(key, None)
        return key in self._followed

    def _unfollowed(self, key: str) -> bool:
        return bool(self.boxed) and key not in self.boxed and key not in self._followed

    def refused(self, key: str, now: float) -> float | None:
        """One refusal of ``key``; the penalty in seconds if that shuts it out now."""
        if key in self.boxed:
            return None
        self._refused_run[key] += 1
        if self._refused_run[key] < self.box_after:
            return None
        del self._refused_run[key]
        penalty = min(self.max_penalty, self.penalty * 2 ** self._offences[key])
        self._offences[key] += 1
        self.boxed[key] = now + penalty
        self._heard.pop(key, None)
        return penalty

    def expire(self, now: float) -> list[str]:
        """Let in again the keys whose penalty is over; the keys let in."""
        done = [key for key, until in self.boxed.items() if until <= now]
        for key in done:
            del self.boxed[key]
        return done

    def next_expiry(self) -> float | None:
        return min(self.boxed.values(), default=None)

    def wanted(self) -> frozenset[str]:
        if not self.boxed:
            self._followed = frozenset()
            return frozenset((self.wildcard,))
        recent = [key for key in reversed(self._heard) if key not in self.boxed]
        silent = sorted(self._announced - self.boxed.keys() - self._heard.keys())
        self._followed = frozenset((recent + silent)[: self.max_followed])
        return self._followed


class GuardedSubscriber:
    """``session.declare_subscriber(wildcard, callback)`` with per-key budgets.

    ``callback(sample)`` gets only samples within budget; a refused one goes to
    ``on_refused(reason, key)`` (count it: swarm.wire.rejects). Subscriptions are changed on
    a thread of its own, never in a zenoh callback. While switching, a sample may come
    twice (both subscriptions held for a moment, so none is lost): receivers drop
    duplicates anyway.
    """

    def __init__(
        self,
        session: Any,
        wildcard: str,
        callback: Callable[[Any], None],
        budgets: SourceBudgets,
        on_refused: Callable[[str, str], None],
        *,
        plan: SubscriptionPlan | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.session, self.wildcard = session, wildcard
        self._callback, self._budgets, self._on_refused = callback, budgets, on_refused
        self._plan = plan or SubscriptionPlan(wildcard)
        self._clock = clock
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._dirty = False
        self._closing = False
        self._subscribers: dict[str, Any] = {}
        self.shut_out = 0  # times a key was shut out
        self._declare(self._plan.wanted())
        self._thread = threading.Thread(target=self._loop, name=f"guard {wildcard}", daemon=True)
        self._thread.start()

    def allow(self, key: str) -> None:
        """``key`` belongs to a live sender (a presence token): subscribe to it even while
        the wildcard is traded away."""
        self._change(self._plan.announced, key)

    def forget(self, key: str) -> None:
        """``key``'s sender left (its presence token is gone): follow it no more."""
        self._change(self._plan.gone, key)

    def _change(self, update: Callable[[str], bool], key: str) -> None:
        with self._lock:
            if update(key):
                self._dirty = True
                self._wake.notify()

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        reason = self._budgets.admit(key, len(sample.payload))
        if reason is None:
            with self._lock:
                if self._plan.heard(key):
                    self._dirty = True
                    self._wake.notify()
            self._callback(sample)
            return
        self._on_refused(reason, key)
        with self._lock:
            penalty = self._plan.refused(key, self._clock())
            if penalty is None:
                return
            self.shut_out += 1
            self._dirty = True
            self._wake.notify()
        log.warning("%s floods (%s): shut out for %g s", key, reason, penalty)

    def _declare(self, keys: frozenset[str]) -> None:
        for key in sorted(keys - self._subscribers.keys()):
            try:
                self._subscribers[key] = self.session.declare_subscriber(key, self._on_sample)
            except Exception as exc:  # the session may be closing
                log.debug("subscribing to %s: %s", key, exc)

    def _undeclare(self, keys: set[str]) -> None:
        for key in sorted(keys):
            subscriber = self._subscribers.pop(key)
            try:
                subscriber.undeclare()
            except Exception as exc:  # the session may be closing
                log.debug("unsubscribing from %s: %s", key, exc)

    def _loop(self) -> None:
        while True:
            with self._lock:
                expiry = self._plan.next_expiry()
                timeout = None if expiry is None else max(0.0, expiry - self._clock())
                self._wake.wait_for(lambda: self._dirty or self._closing, timeout)
                if self._closing:
                    return
                self._dirty = False
                for key in self._plan.expire(self._clock()):
                    log.info("%s let in again", key)
                wanted = self._plan.wanted()
            # New subscriptions first, then the old ones go: nothing in between is lost.
            started = time.monotonic()
            self._declare(wanted)
            self._undeclare(set(self._subscribers) - wanted)
            if wanted != {self.wildcard}:
                log.info(
                    "%s: following %d keys one by one (%.2f s to subscribe)",
                    self.wildcard,
                    len(self._subscribers),
                    time.monotonic() - started,
                )

    def close(self) -> None:
        """Stop the thread and undeclare every subscription."""
        with self._lock:
            self._closing = True
            self._wake.notify()
        self._thread.join(timeout=10.0)
        self._undeclare(set(self._subscribers))

    def undeclare(self) -> None:  # so that swarm.wire.session.undeclare takes it
        self.close()
