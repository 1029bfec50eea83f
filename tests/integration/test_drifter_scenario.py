"""A robot kind added through the role table runs from a scenario and is fused: the drifter
buoys of a real `swarm up` (router, world, observer, fusion, two `swarm drifter`s)."""

from __future__ import annotations

import pytest
from support import pick_free_port, run_scenario, tcp_endpoint

pytestmark = pytest.mark.integration

SCENARIO = """
[scenario]
name = "drifters"
router = "{router}"
duration = 60.0
ready_timeout = 60.0
zenoh_args = ["--no-shm"]

[world]
flow = "double_gyre"
particles = 200
dt = 0.1
rate = 20.0
steps = 25
seed = 3

[estimator]
n_sets = 3

[[observer]]
id = "sky"
fov = [0.0, 2.0, 0.0, 1.0]

[[process]]
name = "drifter-1"
swarm = "drifter"
args = ["--id", "d1", "--flow", "double_gyre", "--start", "0.5", "0.5", "--noise", "0.001"]
ready = "drifter d1 ready"

[[process]]
name = "drifter-2"
swarm = "drifter"
args = ["--id", "d2", "--flow", "double_gyre", "--start", "1.5", "0.5", "--every", "2"]
ready = "drifter d2 ready"
"""


def test_drifters_run_from_a_scenario_and_the_fusion_tracks_them(tmp_path):
    scenario = tmp_path / "drifters.toml"
    scenario.write_text(SCENARIO.format(router=tcp_endpoint(pick_free_port())))
    summary = run_scenario(scenario, 120.0)
    by_name = {p["name"]: p for p in summary["processes"]}
    assert by_name["drifter-1"]["exit_code"] == 0 and by_name["drifter-2"]["exit_code"] == 0
    stats = summary["fusion"]["stats"]
    assert {"drifter/d1", "drifter/d2"} <= set(stats["sources"]["seen"])
    assert stats["tracked_particles"] == 200 + 2  # every world particle and both buoys
    assert stats["rejected"] == {}
