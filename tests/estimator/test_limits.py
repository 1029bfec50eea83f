"""The fusion's limits against a hostile world (estimator.services.limits): who is waited
for, and the budgets from the flags. No zenoh."""

from __future__ import annotations

import argparse

import pytest

from estimator.services.limits import (
    MAX_UNHEARD,
    add_limit_arguments,
    limits_from_args,
    waited_for,
)
from swarm.wire.schemas import MAX_QUERY_POINTS


def test_silent_tokens_are_waited_for_only_before_the_reference_and_only_a_few():
    fakes = [f"observer/fake{i:04d}" for i in range(1000)]
    live = ["observer/o1", "observer/o2", *fakes]  # in the order they joined
    before = waited_for(live, {"observer/o1"}, tracking=False)
    assert "observer/o1" in before and "observer/o2" in before  # o2 may have missed t = 0
    assert len(before) == 1 + MAX_UNHEARD
    after = waited_for(live, {"observer/o1", "observer/o2", "glider/gone"}, tracking=True)
    assert after == {"observer/o1", "observer/o2"}


def parse(*argv):
    parser = argparse.ArgumentParser()
    add_limit_arguments(parser)
    return parser.parse_args(list(argv))


def test_the_largest_query_the_schema_allows_fits_the_points_budget():
    messages, queries = limits_from_args(parse())
    assert queries.admit("queries", MAX_QUERY_POINTS) is None
    assert queries.admit("queries", MAX_QUERY_POINTS) == "over_budget_points"
    assert messages.admit("fleet/observer/o1/observations", 500_000) is None


@pytest.mark.parametrize("flag", ["--max-messages", "--max-bytes", "--max-query-points"])
def test_a_limit_must_be_positive(flag):
    with pytest.raises(ValueError, match=flag):
        limits_from_args(parse(flag, "0"))
