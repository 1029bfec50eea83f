"""Adaptive observers in a scenario file: ``adaptive = true`` and the limits become the
observer's flags (which its own parser accepts), and what does not fit is refused by name."""

from __future__ import annotations

import argparse

import pytest

from robots import observer
from swarm.app import scenario as sc

BASE = {
    "scenario": {"name": "adaptive", "router": "tcp/127.0.0.1:7998"},
    "world": {"flow": "double_gyre", "particles": 50, "dt": 0.1, "rate": 10.0, "steps": 5},
    "estimator": {"n_sets": 3},
}


def scenario(*observers: dict) -> sc.Scenario:
    return sc.from_dict({**BASE, "observer": list(observers)})


def observer_argv(s: sc.Scenario, oid: str) -> list[str]:
    (plan,) = [p for p in sc.plan(s, python="PY") if p.name == f"observer/{oid}"]
    return [str(a) for a in plan.argv[4:]]


def test_adaptive_observers_get_the_flag_their_flow_and_their_limits():
    s = scenario(
        {"id": "a", "fov": [0, 0.5, 0, 0.3], "adaptive": True, "max_speed": 0.4,
         "max_turn_rate": 2.0, "endurance": 15.0},
        {"id": "b", "fov": [1, 1.5, 0, 0.3], "adaptive": True},
        {"id": "c", "fov": [1, 2, 0, 1]},
    )  # fmt: skip
    a, b, c = (observer_argv(s, oid) for oid in "abc")
    assert a[a.index("--flow") + 1] == "double_gyre" and "--adaptive" in a
    assert a[a.index("--max-speed") + 1] == "0.4" and a[a.index("--endurance") + 1] == "15.0"
    assert a[a.index("--max-turn-rate") + 1] == "2.0"
    assert "--adaptive" in b and "--max-speed" not in b  # the observer's defaults
    assert "--adaptive" not in c and "--flow" not in c  # unchanged for a still one
    parser = argparse.ArgumentParser()
    observer.add_arguments(parser)
    args = parser.parse_args(a)
    pilot, _ = observer.adaptive_from_args(args, observer.settings_from_args(args))
    assert (pilot.motion.max_speed, pilot.motion.endurance) == (0.4, 15.0)


@pytest.mark.parametrize(
    "table, field, fragment",
    [
        ({"max_speed": 0.4}, "observer[0].max_speed", "only an adaptive observer"),
        ({"adaptive": True, "endurance": 0}, "observer[0].endurance", "positive"),
        ({"adaptive": "yes"}, "observer[0].adaptive", "expected true or false"),
    ],
    ids=["limit-without-adaptive", "no-endurance", "not-a-bool"],
)
def test_what_does_not_fit_is_refused_by_name(table, field, fragment):
    with pytest.raises(sc.ScenarioError, match=fragment) as exc:
        scenario({"id": "a", "fov": [0, 0.5, 0, 0.3], **table})
    assert exc.value.field == field


def test_an_adaptive_observer_without_a_flow_is_refused():
    data = {
        "scenario": BASE["scenario"],
        "observer": [{"id": "a", "fov": [0, 1, 0, 1], "adaptive": True}],
    }
    with pytest.raises(sc.ScenarioError, match="needs a flow to fly in"):
        sc.from_dict(data)
