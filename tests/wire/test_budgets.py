"""Per-source budgets and the subscription plan that shuts a flooding key out (no zenoh)."""

from __future__ import annotations

import pytest

from swarm.wire.budgets import OVERFLOW, Budget, SourceBudgets, TokenBucket
from swarm.wire.guard import SubscriptionPlan


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_a_bucket_admits_its_burst_then_its_rate():
    bucket = TokenBucket(Budget(rate=10, burst=3), now=0.0)
    assert [bucket.take(1, 0.0) for _ in range(4)] == [True, True, True, False]
    assert bucket.take(1, 0.1) and not bucket.take(1, 0.1)  # 0.1 s refills one
    assert not bucket.take(4, 100.0)  # more than the burst is never admitted
    assert bucket.take(3, 100.0)


@pytest.mark.parametrize("bad", [0, -1, float("nan"), float("inf"), "3"])
def test_a_budget_must_be_a_positive_number(bad):
    with pytest.raises(ValueError, match="budget rate"):
        Budget(rate=bad, burst=1)


def test_one_flooding_source_does_not_eat_the_budget_of_another():
    clock = Clock()
    budgets = SourceBudgets(Budget(100, 10), Budget(1000, 1000), clock=clock)
    refused = [budgets.admit("evil", 16) for _ in range(10_000)]
    assert refused.count(None) == 10
    assert set(refused) - {None} == {"over_budget_messages"}
    assert all(budgets.admit("good", 100) is None for _ in range(10))
    assert budgets.refused == {"evil": 9_990}


def test_bytes_are_budgeted_and_a_refused_size_does_not_cost_a_message():
    clock = Clock()
    budgets = SourceBudgets(Budget(1, 2), Budget(100, 100), clock=clock)
    assert budgets.admit("a", 101) == "over_budget_bytes"
    assert budgets.admit("a", 60) is None and budgets.admit("a", 40) is None
    assert budgets.admit("a", 1) == "over_budget_messages"


def test_newcomers_beyond_the_cap_share_one_bucket():
    budgets = SourceBudgets(Budget(1, 1), max_sources=3, clock=Clock())
    results = [budgets.admit(f"k{i}") for i in range(100)]
    assert results[:3] == [None] * 3  # three sources of their own
    assert results[3] is None and all(r is not None for r in results[4:])  # one shared
    assert budgets.sources == 4
    assert budgets.refused == {OVERFLOW: 96}


def test_a_key_that_keeps_flooding_is_shut_out_and_let_in_again_later():
    plan = SubscriptionPlan("a/*/x", box_after=5, penalty=2.0, max_penalty=5.0)
    assert plan.wanted() == {"a/*/x"}
    plan.heard("a/good/x")
    assert [plan.refused("a/evil/x", 0.0) for _ in range(5)] == [None] * 4 + [2.0]
    assert plan.wanted() == {"a/good/x"}  # the wildcard traded for the honest key
    assert plan.announced("a/late/x")  # a sensor's presence token mid-flood
    assert plan.wanted() == {"a/good/x", "a/late/x"}
    assert not plan.announced("a/late/x")  # already followed: nothing to change
    assert plan.expire(1.9) == [] and plan.expire(2.0) == ["a/evil/x"]
    assert plan.wanted() == {"a/*/x"}
    for _ in range(5):  # a second offence: twice the penalty, then the bound
        penalty = plan.refused("a/evil/x", 3.0)
    assert penalty == 4.0 and plan.next_expiry() == 7.0
    plan.expire(7.0)
    assert [plan.refused("a/evil/x", 8.0) for _ in range(5)][-1] == 5.0


def test_an_admission_between_refusals_keeps_a_key_in():
    plan = SubscriptionPlan("a/*/x", box_after=3)
    for _ in range(10):
        assert plan.refused("a/bursty/x", 0.0) is None
        plan.refused("a/bursty/x", 0.0)
        plan.heard("a/bursty/x")
    assert plan.wanted() == {"a/*/x"}


def test_while_a_flooder_is_out_only_a_bounded_set_of_keys_is_followed_recent_first():
    # 1,000 tokens once announced and gone must not make the next shut-out declare 1,000
    # subscribers (one thread each in zenoh-python): the soak's second garbage flood.
    plan = SubscriptionPlan("a/*/x", box_after=1, max_followed=8, max_heard=16)
    for k in range(1000):
        plan.announced(f"a/fake{k}/x")
    for k in range(1000):
        plan.gone(f"a/fake{k}/x")
    for name in ("old", "mid", "new"):
        plan.heard(f"a/{name}/x")
    plan.refused("a/evil/x", 0.0)
    assert plan.wanted() == {"a/old/x", "a/mid/x", "a/new/x"}
    for k in range(20):  # live tokens that sent nothing come after the heard keys
        plan.announced(f"a/quiet{k:02d}/x")
    wanted = plan.wanted()
    assert len(wanted) == 8 and {"a/old/x", "a/mid/x", "a/new/x"} <= wanted
    for k in range(16):  # more heard keys than remembered: the oldest are forgotten
        plan.heard(f"a/s{k:02d}/x")
    assert plan.wanted() == {f"a/s{k:02d}/x" for k in range(8, 16)}


def test_a_sender_that_left_is_followed_no_more():
    plan = SubscriptionPlan("a/*/x", box_after=1)
    plan.heard("a/good/x")
    plan.heard("a/leaving/x")
    plan.refused("a/evil/x", 0.0)
    assert plan.wanted() == {"a/good/x", "a/leaving/x"}
    assert plan.gone("a/leaving/x")  # the plan changed: drop its subscription
    assert plan.wanted() == {"a/good/x"}
    assert not plan.gone("a/never/x")
